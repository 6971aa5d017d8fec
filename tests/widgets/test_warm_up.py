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


CLOSED_EARLY = textwrap.dedent("""
    import json
    import napari
    import napari_vlfe.widgets._workspace as ws

    viewer = napari.Viewer(show=False)
    workspace = ws.Workspace(viewer)
    viewer.window.add_dock_widget(workspace, name="napari-vlfe")
    workspace._start_warm_up()
    running = not workspace._warm_up_done.is_set()
    viewer.close()
    print(json.dumps({"running_at_close": running}))
    # the interpreter exits now, the worker still importing: PyQt's objects are torn down after
    # the exit handlers
""")


def test_closing_napari_while_the_warm_up_imports_exits_cleanly(tmp_path):
    """napari closed (and Python exiting) while the warm-up worker still imports: the exit waits for
    it, instead of the worker emitting into signals PyQt has deleted, which aborts the process."""
    result = _in_a_fresh_process(tmp_path, CLOSED_EARLY)  # a non-zero exit fails here
    assert result["running_at_close"] is True


TWO_DOCKS = textwrap.dedent("""
    import gc, json, time
    import napari
    from qtpy.QtWidgets import QApplication
    import napari_vlfe.widgets._workspace as ws

    app = QApplication.instance() or QApplication([])
    explicit = []  # full collections asked for by name (napari asks at each layer removal)
    collect = gc.collect

    def counting(*args):
        explicit.append(args)
        return collect(*args)

    gc.collect = counting
    out = []
    for _ in range(2):
        viewer = napari.Viewer(show=True)
        workspace = ws.Workspace(viewer)
        viewer.window.add_dock_widget(workspace, name="napari-vlfe")  # shown: the warm-up starts
        end = time.monotonic() + 200
        while not workspace.warmed_up and time.monotonic() < end:
            app.processEvents()
            time.sleep(0.005)
        out.append({"imported": workspace._warm_up_imported, "collections": len(explicit),
                    "layers": len(viewer.layers), "warmed_up": workspace.warmed_up})
        explicit.clear()
        viewer.window._qt_window.hide()
    print(json.dumps(out))
""")



def test_the_first_dock_pays_the_collection_its_imports_bring_on_and_a_second_does_not(tmp_path):
    """The steps' imports (hundreds of modules) make enough objects to bring on one of Python's full
    collections (0.2-0.4 s beside napari): the warm-up runs it in a turn of its own, after its
    other parts, not inside the user's first step. A second dock in the same process imports
    nothing and collects nothing; neither leaves a layer behind."""
    first, second = _in_a_fresh_process(tmp_path, TWO_DOCKS)
    assert first["warmed_up"] and second["warmed_up"]
    assert first["imported"] >= 50 and first["collections"] == 1, first
    assert second["imported"] == 0 and second["collections"] == 0, second
    assert first["layers"] == second["layers"] == 0
