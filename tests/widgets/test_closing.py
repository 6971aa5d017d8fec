"""Workers never outlive their widget: a user closes napari while steps compute.

The scenario runs in a process of its own, as a user's napari session does (no pytest-qt exception
hook that would turn an abort into a report): calibrate T (tab 7), a reconstruction (tab 2) and a
SART mask (tab 4) are started, the viewer is closed while all three compute, and the events still
queued are then delivered to widgets that no longer exist. Before the fix, a late progress report
set a deleted QProgressBar's maximum and Qt aborted the process ("Fatal Python error: Aborted").
"""

import json
import os
import subprocess
import sys
import textwrap

import pytest

from .conftest import PATIENCE_MS

pytestmark = [pytest.mark.gui, pytest.mark.slow]

SCENARIO = textwrap.dedent("""
    import gc, json, sys, time
    import numpy as np
    import napari
    from qtpy.QtWidgets import QApplication
    from napari_vlfe._layers import class_labels_kwargs
    from napari_vlfe.core.grid import VolumeGrid
    from napari_vlfe.widgets._workspace import Workspace

    guv = sys.argv[1]
    viewer = napari.Viewer(show=False)
    workspace = Workspace(viewer)
    viewer.window.add_dock_widget(workspace, name="napari-vlfe")
    app = QApplication.instance()

    def pump(seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            app.processEvents()
            time.sleep(0.01)

    steps = workspace.steps
    calibration = steps["calibration"]
    calibration.raw_file.value = guv
    calibration.open_file()
    calibration._start()
    while calibration._running:
        pump(0.1)
    reconstruction = steps["reconstruction"]
    reconstruction.light_field_ready()
    reconstruction.n_iter.value = 1000  # far longer than the test waits
    reconstruction._start()
    grid = VolumeGrid.centred(np.linspace(-10, 10, 9), 40, 40, 2.0, 2.0)
    labels = np.zeros(grid.shape, np.uint8)
    labels[5, 15:25, 15:25] = 1
    labels[2, 10:30, 10:30] = 2
    viewer.add_labels(labels, **class_labels_kwargs(grid))
    mask = steps["mask"]
    mask.strategy.value = "SART"
    mask.n_iter.value = 5000
    mask._start()
    loop = steps["loop"]
    loop.calibrate()  # the simulated microscope's 45 Gray-code patterns through the SLM
    pump(1.0)
    busy = [key for key, step in steps.items() if getattr(step, "_running", None)]
    start = time.perf_counter()
    viewer.close()
    close_s = time.perf_counter() - start
    left = [key for key, step in steps.items() if any(not d.is_set() for d in getattr(step, "_running", []))]
    closed = [key for key in busy if steps[key].closed]
    # what was queued for the widgets arrives now, and the widgets themselves go
    pump(1.0)
    del workspace, steps, calibration, reconstruction, mask, loop
    gc.collect()
    pump(0.5)
    print(json.dumps({"busy": busy, "closed": closed, "left_running": left, "close_s": close_s}))
""")


def test_closing_the_viewer_mid_step_cancels_joins_and_survives(guv_dir, tmp_path):
    script = tmp_path / "scenario.py"
    script.write_text(SCENARIO)
    run = subprocess.run([sys.executable, str(script), str(guv_dir / "Lightfield_GUVExperim1.tif")],
                         capture_output=True, text=True, timeout=600, env=dict(os.environ))
    assert run.returncode == 0, f"the process died ({run.returncode}):\n{run.stdout[-2000:]}\n{run.stderr[-4000:]}"
    result = json.loads(run.stdout.strip().splitlines()[-1])
    # the three steps were computing when the viewer closed; each was shut down, its core call
    # cancelled at its next report and its thread joined before the window went
    assert set(result["busy"]) == {"reconstruction", "mask", "loop"}, result
    assert result["closed"] == result["busy"] and result["left_running"] == [], result


def test_closing_the_dock_mid_step_cancels_and_joins(make_napari_viewer, qtbot):
    """The workspace's dock closed (napari takes the widget out of it): the running SART mask is
    cancelled and its thread joined before the dock goes; nothing it queued reaches the widgets."""
    import numpy as np

    from napari_vlfe._layers import class_labels_kwargs
    from napari_vlfe.core.grid import VolumeGrid
    from napari_vlfe.widgets._workspace import Workspace

    viewer = make_napari_viewer()
    workspace = Workspace(viewer)
    viewer.window.add_dock_widget(workspace, name="napari-vlfe")
    grid = VolumeGrid.centred(np.linspace(-10, 10, 9), 40, 40, 2.0, 2.0)
    labels = np.zeros(grid.shape, np.uint8)
    labels[5, 15:25, 15:25] = 1
    labels[2, 10:30, 10:30] = 2
    viewer.add_labels(labels, **class_labels_kwargs(grid))
    mask = workspace.steps["mask"]
    mask.strategy.value = "SART"
    mask.n_iter.value = 5000
    mask._start()
    qtbot.waitUntil(lambda: mask.progress_bar.value > 0, timeout=PATIENCE_MS)  # SART is iterating
    viewer.window.remove_dock_widget(workspace)
    assert mask.closed and all(done.is_set() for done in mask._running)
    qtbot.wait(200)  # the queued "errored" (cancelled) and "finished" signals arrive
    assert mask.status.value != "cancelled"  # dropped: the step was closed, not cancelled by the user
    assert not any(layer.name.startswith("illumination") for layer in viewer.layers)
