"""The workspace's warm-up never races the GUI thread for pint's unit registry.

pint builds its application registry lazily, and the lazy object turns into a ``UnitRegistry``
before its definitions are loaded; a worker thread that triggers that build while the GUI thread
adds a layer with units made CI fail with ``UndefinedUnitError: 'pixel'``. The scenario runs in a
fresh process, where the registry is still lazy, and records what the warm-up worker finds.
"""

import json
import os
import subprocess
import sys
import textwrap

import pytest

pytestmark = [pytest.mark.gui]

SCENARIO = textwrap.dedent("""
    import json, time
    import napari, pint
    from qtpy.QtWidgets import QApplication
    import napari_vlfe.widgets._workspace as ws

    viewer = napari.Viewer(show=False)
    lazy_before = type(pint.get_application_registry().get()).__name__
    seen = {}
    original = ws._warm_up_models

    def recording():
        registry = pint.get_application_registry().get()
        seen["type"] = type(registry).__name__
        # a complete registry: defined units are there without building anything more
        seen["pixel_defined"] = "pixel" in registry._units
        original()
        seen["done"] = True

    ws._warm_up_models = recording
    workspace = ws.Workspace(viewer)
    viewer.window.add_dock_widget(workspace, name="napari-vlfe")
    workspace._start_warm_up()
    app = QApplication.instance()
    end = time.monotonic() + 120
    while "done" not in seen and time.monotonic() < end:
        app.processEvents()
        time.sleep(0.01)
    viewer.close()
    print(json.dumps({"lazy_before": lazy_before, **seen}))
""")


def test_warm_up_worker_finds_the_unit_registry_built(tmp_path):
    script = tmp_path / "scenario.py"
    script.write_text(SCENARIO)
    run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300,
                         env=dict(os.environ))
    assert run.returncode == 0, f"{run.stdout[-2000:]}\n{run.stderr[-4000:]}"
    result = json.loads(run.stdout.strip().splitlines()[-1])
    if result["lazy_before"] != "LazyRegistry":
        pytest.skip(f"napari built pint's registry before the dock opened ({result['lazy_before']})")
    assert result.get("done"), result
    assert result["type"] == "UnitRegistry" and result["pixel_defined"], result
