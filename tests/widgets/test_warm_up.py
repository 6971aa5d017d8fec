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


def _in_a_fresh_process(tmp_path, scenario: str) -> dict:
    """Run a scenario in a new interpreter (nothing imported yet) and read the JSON it prints last."""
    script = tmp_path / "scenario.py"
    script.write_text(scenario)
    run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300,
                         env=dict(os.environ))
    assert run.returncode == 0, f"{run.stdout[-2000:]}\n{run.stderr[-4000:]}"
    return json.loads(run.stdout.strip().splitlines()[-1])


def test_warm_up_worker_finds_the_unit_registry_built(tmp_path):
    result = _in_a_fresh_process(tmp_path, SCENARIO)
    if result["lazy_before"] != "LazyRegistry":
        pytest.skip(f"napari built pint's registry before the dock opened ({result['lazy_before']})")
    assert result.get("done"), result
    assert result["type"] == "UnitRegistry" and result["pixel_defined"], result


OPENING = textwrap.dedent("""
    import json, sys
    import napari
    import napari_vlfe.widgets._workspace as ws

    HEAVY = ("pandas", "napari_vlfe.core.illumination.traversal", "napari_vlfe.core.imaging.deconvolution",
             "pymmcore_plus", "useq")
    viewer = napari.Viewer(show=False)
    workspace = ws.Workspace(viewer)
    out = {"heavy_at_open": [m for m in HEAVY if m in sys.modules], "built_at_open": sorted(workspace.steps.built())}
    workspace.tabs.tabButton(3).click()  # "4 Mask": built when shown
    out["built_after_click"] = sorted(workspace.steps.built())
    ws._warm_up_models()  # what the dock's worker runs
    before = set(sys.modules)
    steps = dict(workspace.steps)  # every step built
    out["imported_by_steps"] = sorted(m for m in set(sys.modules) - before
                                      if m.split(".")[0] in {"napari_vlfe", "pandas", "scipy", "numba", "skimage",
                                                             "pymmcore_plus", "useq", "pydantic"})
    out["steps"] = sorted(steps)
    viewer.close()
    print(json.dumps(out))
""")


def test_opening_the_dock_leaves_the_heavy_imports_to_the_warm_up_worker(tmp_path):
    """In a fresh process the dock opens with two steps built and none of the core's numerics
    imported on the GUI thread; a tab is built when shown; once the warm-up worker's imports have
    run, building every step imports nothing more (the worker's list covers the steps' imports)."""
    result = _in_a_fresh_process(tmp_path, OPENING)
    assert result["heavy_at_open"] == [], result
    assert result["built_at_open"] == ["calibration", "setup"], result
    assert result["built_after_click"] == ["calibration", "mask", "setup"], result
    assert result["imported_by_steps"] == [], result
    assert len(result["steps"]) == 9
