"""The closed-loop tab in a real napari window, and pymmcore-widgets docked against the same kind of core."""

import numpy as np
import pytest

from .conftest import PATIENCE_MS

pytestmark = [pytest.mark.gui, pytest.mark.xdist_group("loop")]


@pytest.mark.slow
def test_loop_tab_calibrates_runs_and_saves(make_napari_viewer, qtbot, wait_for, tmp_path):
    from pynwb import NWBHDF5IO

    from napari_vlfe.widgets._workspace import open_workspace

    viewer = make_napari_viewer(show=True)
    workspace = open_workspace(viewer, "loop")
    dock = workspace.steps["loop"]
    dock.run_button.clicked.emit()  # before T: a message, no worker
    assert "calibrate T first" in dock.status.value
    dock.calibrate_button.clicked.emit()
    # one calibration at a time (issue 33: two clicks ran two workers on one core, and reported the
    # mixed-up result of both): while it runs, the buttons are disabled and a second start is refused
    assert not dock.calibrate_button.enabled and not dock.run_button.enabled and not dock.save_button.enabled
    first = dock.worker
    dock.calibrate_button.clicked.emit()
    dock.run_button.clicked.emit()
    assert dock.worker is first
    wait_for(qtbot, dock, timeout=PATIENCE_MS)
    assert dock.calibrate_button.enabled and dock.run_button.enabled
    assert dock.calibration is not None and dock.calibration_info.value.startswith("T: 45 patterns")
    assert "camera-bound" in dock.calibration_info.tooltip
    # the loop's window opens once T is measured, its two layers waiting for a run (napari's cost of
    # a new viewer and its first layers paid before the run, not with the result), made one part
    # per turn of the event loop and shown once its layers are there
    names = ["loop: z-stack under the masks", "loop: E/N/O followed"]
    qtbot.waitUntil(lambda: dock.loop_viewer is not None and dock.loop_viewer.window._qt_window.isVisible(),
                    timeout=PATIENCE_MS)
    waiting = dock.loop_viewer
    assert [layer.name for layer in waiting.layers] == names
    assert dock._window_parts == []
    placeholders = [waiting.layers[name] for name in names]
    dock.iterations.value = 3
    dock.strategy.value = "S1"
    dock.run_button.clicked.emit()
    wait_for(qtbot, dock, timeout=PATIENCE_MS)
    assert dock.status.value.startswith("3 patterns; E/N measured") and "ms compute" in dock.status.value
    # the loop's layers come from the simulated devices' world: in a viewer of their own, never over
    # the user's sample, with their axes named and in their units
    assert not any(layer.name.startswith("loop:") for layer in viewer.layers)
    window = dock.loop_viewer
    zstacks = window.layers["loop: z-stack under the masks"]
    labels = window.layers["loop: E/N/O followed"]
    assert window is waiting and zstacks is placeholders[0] and labels is placeholders[1]  # filled in
    finite = dock.last.zstack_masked[np.isfinite(dock.last.zstack_masked)]
    np.testing.assert_allclose(zstacks.contrast_limits, (finite.min(), finite.max()), rtol=1e-6)
    assert tuple(window.dims.axis_labels) == ("t", "z", "y", "x") == tuple(zstacks.axis_labels)
    assert str(zstacks.units[0]) == "second"
    grid = dock.last.grid
    assert zstacks.data.shape == (3, *grid.shape) and labels.data.shape == zstacks.data.shape
    np.testing.assert_allclose(zstacks.scale[1:], grid.spacing_um)
    np.testing.assert_allclose(labels.translate[1:], grid.origin_um)
    assert tuple(str(u) for u in zstacks.units[1:]) == ("micrometer",) * 3
    # the labels line up with the volume in the window's world coordinates: same extent on every axis
    np.testing.assert_allclose(zstacks.extent.world, labels.extent.world)
    dock.session_folder.value = tmp_path / "session"
    dock.save_button.clicked.emit()  # in a worker: the window stays responsive while it writes
    assert not dock.save_button.enabled
    wait_for(qtbot, dock, timeout=PATIENCE_MS)
    assert dock.status.value.startswith("saved") and dock.save_button.enabled
    assert (tmp_path / "session" / "loop.json").is_file()
    with NWBHDF5IO(str(tmp_path / "session.nwb"), "r") as io:
        assert len(io.read().intervals["photostimulation"]) == 3
    screenshot = viewer.screenshot(canvas_only=False)
    assert screenshot.shape[0] > 100
    # the loop's own viewer closed (napari's fixture counts the viewers left open); hidden first:
    # closing a shown second viewer with 4D image + labels segfaults Mesa's llvmpipe here (a bare
    # napari script does the same, without the plugin)
    window.window._qt_window.hide()
    qtbot.wait(100)
    window.close()


def test_a_run_clicked_while_the_loop_window_is_being_made_finishes_it_first(make_napari_viewer, qtbot):
    """The loop's window is made one part per turn of the event loop after T is measured; a run that
    starts before the last part finishes the rest at once: one window, shown, both layers, and the
    turns still queued do nothing more."""
    import napari

    from napari_vlfe.widgets._workspace import open_workspace

    viewer = make_napari_viewer(show=True)
    dock = open_workspace(viewer, "loop").steps["loop"]
    before = len(napari.Viewer._instances) if hasattr(napari.Viewer, "_instances") else None
    dock._loop_window_in_turns()
    assert dock.loop_viewer is None and len(dock._window_parts) == 5  # nothing made yet in this turn
    window = dock._loop_window()  # what a run does first
    assert dock._window_parts == [] and window is dock.loop_viewer
    assert window.window._qt_window.isVisible()
    assert [layer.name for layer in window.layers] == ["loop: z-stack under the masks", "loop: E/N/O followed"]
    qtbot.wait(200)  # the queued turns run: nothing more is made
    assert dock.loop_viewer is window and len(window.layers) == 2
    if before is not None:
        assert len(napari.Viewer._instances) == before + 1
    window.window._qt_window.hide()
    qtbot.wait(100)
    window.close()


def test_pymmcore_widgets_dock_against_the_simulated_core(make_napari_viewer, qtbot, loop_world):
    """pymmcore-widgets (the widgets napari-micromanager is built from) drive the simulated camera
    and DMD's core from a napari dock: exposure set, a frame snapped and previewed."""
    from pymmcore_widgets import ExposureWidget, ImagePreview, SnapButton
    from qtpy.QtWidgets import QVBoxLayout, QWidget

    from napari_vlfe.device.mm import simulated_core

    core, slm, camera = simulated_core(loop_world)
    viewer = make_napari_viewer(show=True)
    panel = QWidget()
    layout = QVBoxLayout(panel)
    exposure, snap, preview = ExposureWidget(mmcore=core), SnapButton(mmcore=core), ImagePreview(mmcore=core)
    for widget in (exposure, snap, preview):
        layout.addWidget(widget)
    viewer.window.add_dock_widget(panel, name="Micro-Manager (pymmcore-widgets)")
    core.setSLMImage(np.full((1080, 1920), 255, np.uint8))
    core.displaySLMImage()
    exposure.spinBox.setValue(20.0)
    qtbot.waitUntil(lambda: core.getExposure() == 20.0, timeout=PATIENCE_MS)
    assert camera.get_exposure() == 20.0
    with qtbot.waitSignal(core.events.imageSnapped, timeout=PATIENCE_MS):
        snap.click()
    qtbot.waitUntil(lambda: camera.sample_frames == 1, timeout=PATIENCE_MS)
    image = core.getImage()
    assert image.shape == camera.sensor_shape() and image.max() > 0
    core.unloadAllDevices()


def test_napari_micromanager_window_drives_the_simulated_core(make_napari_viewer, qtbot, loop_world, monkeypatch):
    """napari-micromanager's own main window, given the UniMMCore holding the DLPC900 SLM and the
    simulated light-field camera: a snap through the core reaches napari as its "preview" layer, the
    camera's frame under the pattern the SLM shows, and the window leaves the devices to their owner."""
    from napari_micromanager.main_window import MainWindow

    from napari_vlfe.device.mm import simulated_core

    # napari's test fixture stands a bare QWidget in for the console, which napari-micromanager would
    # push its names into; without napari-console installed (as here) a real viewer has no console
    monkeypatch.setattr("napari._qt.qt_viewer.QtViewer._get_console", lambda self: None)
    core, slm, camera = simulated_core(loop_world)
    viewer = make_napari_viewer(show=True)
    window = MainWindow(viewer, mmcore=core)
    viewer.window.add_dock_widget(window, name="Micro-Manager", area="top")
    assert window.core is core
    dark = np.zeros((1080, 1920), np.uint8)
    core.setSLMImage(dark)
    core.displaySLMImage()
    core.snap()
    qtbot.waitUntil(lambda: "preview" in viewer.layers, timeout=PATIENCE_MS)
    under_dark = np.asarray(viewer.layers["preview"].data, float)
    assert under_dark.shape == camera.sensor_shape()
    core.setSLMImage(np.full((1080, 1920), 255, np.uint8))
    core.displaySLMImage()
    core.snap()
    qtbot.waitUntil(lambda: np.asarray(viewer.layers["preview"].data, float).mean() > under_dark.mean() + 1,
                    timeout=PATIENCE_MS)
    window._cleanup()
    assert core.getSLMDevice() and core.getCameraDevice()  # not unloaded: the window does not own the core
    core.unloadAllDevices()
