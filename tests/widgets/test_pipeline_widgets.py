"""Every step widget in a real napari viewer: docks, runs on sample data, gives layers of the right
shape, scale and units, cancels, and answers bad input with a message instead of an exception."""

import numpy as np
import pytest

from napari_vlfe.widgets._annotation import AnnotationWidget
from napari_vlfe.widgets._common import META
from napari_vlfe.widgets._imaging import CalibrationWidget, ReconstructionWidget
from napari_vlfe.widgets._masks import MaskWidget

from .conftest import PATIENCE_MS

pytestmark = pytest.mark.gui


def _newest(viewer, prefix):
    """The newest layer whose name starts with ``prefix`` (names carry their source: ``z-stack [raw]``)."""
    found = [layer for layer in viewer.layers if layer.name.startswith(prefix)]
    assert found, f"no layer {prefix}... among {[layer.name for layer in viewer.layers]}"
    return found[-1]


def _decoded(viewer):
    """The raw frame a calibration decoded: it carries the 4D light field."""
    return next(layer for layer in viewer.layers if "lightfield" in layer.metadata.get(META, {}))


def _dock(viewer, widget_class, **layers):
    """Dock a step widget and choose its input layers (combo name -> layer)."""
    widget = widget_class(viewer)
    viewer.window.add_dock_widget(widget)
    for combo, layer in layers.items():
        getattr(widget, combo).reset_choices()
        getattr(widget, combo).value = layer
    return widget


def _spheres_e_edge_n(viewer, truth):
    """E/N/O labels on the ground truth's grid: its bright spheres E, the first three rows N."""
    from napari_vlfe.widgets._annotation import make_class_layer

    grid = truth.metadata[META]["grid"]
    labels = make_class_layer(viewer, grid)
    data = np.zeros(grid.shape, np.uint8)
    data[truth.data > 0.5 * truth.data.max()] = 1
    data[:, :3] = 2
    labels.data = data
    return labels, grid, data


def _calibrate(viewer, qtbot, layer, wait_for):
    widget = _dock(viewer, CalibrationWidget, raw_layer=layer)
    widget._start()
    wait_for(qtbot, widget)
    return widget


def test_calibration_on_guv_file(viewer, qtbot, guv_dir, wait_for):
    widget = CalibrationWidget(viewer)
    viewer.window.add_dock_widget(widget)
    widget.raw_file.value = guv_dir / "Lightfield_GUVExperim1.tif"
    raw = widget.open_file()
    assert tuple(raw.scale) == pytest.approx((6.5 / 60, 6.5 / 60))
    assert np.asarray(raw.translate) == pytest.approx(-(np.array(raw.data.shape) - 1) / 2 * 6.5 / 60)  # centred
    widget._start()
    wait_for(qtbot, widget)
    lightfield = raw.metadata[META]["lightfield"]
    assert lightfield.data.shape == (15, 15, 28, 28)
    assert lightfield.lenslet_spacing_um == pytest.approx(100 / 60)
    assert "pitch 15.3" in widget.status.value or "pitch 15.4" in widget.status.value
    assert _newest(viewer, "lenslet centres").data.shape[1] == 2
    # the perspective views open in a viewer of their own, on the centre view
    views = widget.open_views()
    try:
        [layer] = views.layers
        assert layer.data.shape == (15, 15, 28, 28) and views.dims.point[:2] == (7, 7)
    finally:
        views.close()


def test_calibration_without_metadata_is_a_message(viewer, qtbot, wait_for):
    viewer.add_image(np.zeros((50, 50)), name="plain")
    widget = CalibrationWidget(viewer)
    viewer.window.add_dock_widget(widget)
    assert widget._start() is None
    assert "choose a layer" in widget.status.value or "carries no" in widget.status.value


def test_reconstruction_cancel_and_run(viewer, qtbot, microspheres, wait_for):
    _calibrate(viewer, qtbot, microspheres[0], wait_for)
    widget = _dock(viewer, ReconstructionWidget, lightfield_layer=_decoded(viewer))
    # a long run, cancelled: the viewer keeps processing events meanwhile and no layer appears
    widget.n_iter.value = 1000
    ticks = []
    from qtpy.QtCore import QTimer

    timer = QTimer()
    timer.timeout.connect(lambda: ticks.append(1))
    timer.start(10)
    widget._start()
    qtbot.wait(150)
    widget.cancel()
    wait_for(qtbot, widget)
    timer.stop()
    assert widget.status.value == "cancelled"
    assert len(ticks) >= 3  # the event loop ran while the worker computed
    assert not any(layer.name.startswith("z-stack") for layer in viewer.layers)
    widget.n_iter.value = 10
    widget._start()
    wait_for(qtbot, widget)
    zstack = _newest(viewer, "z-stack")
    grid = zstack.metadata[META]["grid"]
    assert zstack.data.shape == grid.shape
    assert tuple(zstack.scale) == pytest.approx(grid.spacing_um)
    assert [str(u) for u in zstack.units] == ["micrometer"] * 3


def test_reconstruction_in_wave_mode(viewer, qtbot, guv_dir, wait_for):
    """Step 2 in wave mode on the GUV frame: the mode's own defaults (supersample 3, its iterations),
    a z-stack of T s x S s voxels of d / 3 in um, and no focal stack (the mode makes none)."""
    from napari_vlfe.core.imaging.pipeline import DEFAULT_WAVE_ITERATIONS

    widget = CalibrationWidget(viewer)
    viewer.window.add_dock_widget(widget)
    widget.raw_file.value = guv_dir / "Lightfield_GUVExperim1.tif"
    widget.open_file()
    widget._start()
    wait_for(qtbot, widget)
    step = _dock(viewer, ReconstructionWidget, lightfield_layer=_decoded(viewer))
    step.mode.value = "wave"
    assert step.supersample.value == 3 and step.n_iter.value == DEFAULT_WAVE_ITERATIONS
    step.n_iter.value = 3
    step.z_min.value, step.z_max.value, step.dz.value = -2.0, 2.0, 1.0
    step._start()
    wait_for(qtbot, step)
    zstack = _newest(viewer, "z-stack")
    assert zstack.data.shape == (5, 84, 84)
    assert tuple(zstack.scale) == pytest.approx((1.0, 100 / 60 / 3, 100 / 60 / 3))
    assert not any(layer.name.startswith("focal stack") for layer in viewer.layers)
    assert "wave mode" in step.status.value
    step.mode.value = "fast"
    assert step.supersample.value == 1


def test_reconstruction_bad_depths(viewer, qtbot, microspheres, wait_for):
    _calibrate(viewer, qtbot, microspheres[0], wait_for)
    widget = _dock(viewer, ReconstructionWidget, lightfield_layer=_decoded(viewer))
    widget.z_min.value, widget.z_max.value, widget.dz.value = -500.0, 500.0, 5.0
    widget._start()
    wait_for(qtbot, widget)
    assert "outside the focusable range" in widget.status.value


def test_annotation_mask_and_illumination(viewer, qtbot, microspheres, wait_for):
    truth = microspheres[1]
    annotation = _dock(viewer, AnnotationWidget, volume_layer=truth)
    annotation._start()
    wait_for(qtbot, annotation)
    objects = _newest(viewer, "objects")
    assert objects.data.max() >= 4
    classes = _newest(viewer, "E/N/O labels")
    # a 2D brush paints the plane shown; the tab's 3D brush paints across planes
    assert classes.n_edit_dimensions == 2 and tuple(classes.scale) == pytest.approx(truth.scale)
    annotation.brush_3d.value = True
    assert classes.n_edit_dimensions == 3
    annotation.brush_3d.value = False
    assert classes.n_edit_dimensions == 2
    assert annotation.assign(1, "E") > 0 and annotation.assign(2, "N") > 0
    assert set(np.unique(classes.data)) == {0, 1, 2}
    # clicking an object through the layer's callback
    annotation.click_class.value = "N"
    centre = np.argwhere(objects.data == 3).mean(axis=0)
    world = objects.data_to_world(centre)
    viewer.dims.set_point(0, world[0])  # a click in 2D happens on the displayed plane

    class Event:
        position = tuple(world)
        view_direction = None
        dims_displayed = [1, 2]

    annotation.assign_on_click(objects, Event())
    assert np.all(classes.data[objects.data == 3] == 2)

    masks = _dock(viewer, MaskWidget, labels_layer=classes)
    masks.strategy.value = "S2"
    masks._start()
    wait_for(qtbot, masks)
    dmd = _newest(viewer, "DMD image S2")
    rays, mask = dmd.metadata[META]["rays"], dmd.metadata[META]["mask"]
    assert mask.shape == rays.shape and set(np.unique(mask)) <= {0.0, 1.0}
    assert dmd.ndim == 2 and set(np.unique(dmd.data)) <= {0.0, 1.0}  # a binary mask's mirrors: on or off
    window = masks.open_window()  # the opt-in 4D view, in a viewer of its own
    try:
        assert window.layers[0].data.shape == rays.shape and window.dims.axis_labels == ("v", "u", "t", "s")
    finally:
        window.close()
    illumination = _newest(viewer, "illumination S2")
    assert illumination.data.shape == truth.data.shape
    assert np.all(illumination.data[classes.data == 2] == 0)  # S2 leaves N dark
    assert "inf (N dark)" in masks.metrics.value
    assert masks._canvas is None  # the comparison plot is opt-in
    masks.compare.value = True
    masks._start()
    wait_for(qtbot, masks)
    assert masks._canvas is not None and masks._canvas.height() >= 240


def test_mask_without_labels_is_a_message(viewer, qtbot, wait_for):
    widget = MaskWidget(viewer)
    viewer.window.add_dock_widget(widget)
    assert widget._start() is None
    assert "choose a layer" in widget.status.value


def test_annotation_assign_needs_objects(viewer, microspheres):
    widget = AnnotationWidget(viewer)
    with pytest.raises(ValueError, match="auto-seed"):
        widget.assign(1, "E")


def test_simulation_widget_runs_the_chosen_effects(viewer, qtbot, microspheres, wait_for):
    from napari_vlfe.widgets._simulation import SimulationWidget

    labels, grid, data = _spheres_e_edge_n(viewer, microspheres[1])
    masks = _dock(viewer, MaskWidget, labels_layer=labels)
    masks._start()
    wait_for(qtbot, masks)
    widget = SimulationWidget(viewer)
    viewer.window.add_dock_widget(widget)
    for combo in (widget.labels_layer, widget.mask_layer):
        combo.reset_choices()
    widget.labels_layer.value = labels
    widget.mask_layer.value = _newest(viewer, "DMD image S2")
    widget.attenuation.value = True
    widget._start()
    wait_for(qtbot, widget)
    illumination = _newest(viewer, "simulated illumination")
    assert illumination.data.shape == grid.shape and tuple(illumination.scale) == pytest.approx(grid.spacing_um)
    assert _newest(viewer, "re-recorded light field").ndim == 2
    assert "attenuation" in widget.metrics.value and "diffraction" in widget.metrics.value
    assert "geometric" not in widget.metrics.value  # attenuation replaces the plain transport


def test_calibration_with_explicit_frames_and_bad_shapes(viewer, qtbot, guv_dir, tmp_path, wait_for):
    import tifffile

    widget = CalibrationWidget(viewer)
    viewer.window.add_dock_widget(widget)
    widget.raw_file.value = guv_dir / "Lightfield_GUVExperim1.tif"
    widget.open_file()
    assert "60x/1.2 NA" in widget.optics.value  # prefilled from the metadata
    widget.white_file.value = guv_dir / "Radiometry_GUVExperim1.tif"
    widget.dark_file.value = guv_dir / "DarkFrame_GUVExperim1.tif"
    widget.setup_file.value = guv_dir / "metadata.txt"
    widget._start()
    wait_for(qtbot, widget)
    assert _decoded(viewer).metadata[META]["lightfield"].data.shape[2:] == (28, 28)
    tifffile.imwrite(tmp_path / "small.tif", np.ones((50, 50), np.uint16))
    widget.white_file.value = tmp_path / "small.tif"
    assert widget._start() is None
    assert "the white frame is (50, 50)" in widget.status.value


def test_file_fields_name_the_field_and_refuse_folders(viewer, guv_dir, tmp_path):
    """A folder in a file field, a missing file or an empty required field: the message names the
    field the user filled, not the frame the reader was reading (issue 15)."""
    widget = CalibrationWidget(viewer)
    viewer.window.add_dock_widget(widget)
    assert widget.open_file() is None
    assert "raw frame: empty" in widget.status.value
    widget.raw_file.value = guv_dir / "Lightfield_GUVExperim1.tif"
    widget.open_file()
    widget.white_file.value = tmp_path
    assert widget._start() is None
    assert "white frame:" in widget.status.value and "is a folder" in widget.status.value
    widget.white_file.line_edit.value = ""  # cleared as a user clears it: the frame beside the raw again
    widget.dark_file.value = tmp_path / "missing.tif"
    assert widget._start() is None
    assert "dark frame:" in widget.status.value and "does not exist" in widget.status.value


def test_mask_without_e_voxels_says_so_before_computing(viewer, qtbot, microspheres, wait_for):
    annotation = _dock(viewer, AnnotationWidget, volume_layer=microspheres[1])
    annotation._start()
    wait_for(qtbot, annotation)
    annotation.assign(1, "N")
    masks = _dock(viewer, MaskWidget, labels_layer=_newest(viewer, "E/N/O labels"))
    assert masks._start() is None  # no worker started
    assert "no E (excite) voxels" in masks.status.value
    assert not any(layer.name.startswith("DMD image") for layer in viewer.layers)


def test_session_with_an_empty_folder_field_saves_nothing(viewer, tmp_path, monkeypatch):
    from napari_vlfe.widgets._session import SessionWidget

    monkeypatch.chdir(tmp_path)  # where an empty field used to save
    widget = SessionWidget(viewer)
    assert widget.save() is None
    assert "session folder: empty" in widget.status.value
    assert list(tmp_path.iterdir()) == []
    assert widget.open() is None
    assert "session folder: empty" in widget.status.value


def test_depth_fields_show_the_optics_defaults(viewer, qtbot, microspheres, wait_for):
    """Step 2 opened after step 1, or before it: the depth fields show the light field's default
    planes (over F, spaced by the depth of field), not 0 / 0 / 0; equal first and last depths (what
    an edit of the spacing alone gave from 0 / 0 / 0) are refused with a message (issue 15)."""
    early = ReconstructionWidget(viewer)  # before the light field exists
    viewer.window.add_dock_widget(early)
    _calibrate(viewer, qtbot, microspheres[0], wait_for)
    side = _decoded(viewer).metadata[META]["lightfield"].side
    depths = side.default_depths_um()
    late = ReconstructionWidget(viewer)  # after it
    viewer.window.add_dock_widget(late)
    for widget in (early, late):
        # shown to the fields' two decimals; the planes are the optics' own (rounding would drop one)
        assert widget.z_min.value == pytest.approx(depths[0], abs=0.005)
        assert widget.z_max.value == pytest.approx(depths[-1], abs=0.005)
        assert widget.dz.value == pytest.approx(side.depth_of_field_um(), abs=0.005)
        np.testing.assert_array_equal(widget.depths(), depths)
    late.dz.value = 2.0  # an edit of one field keeps the range
    assert late.depths()[0] == pytest.approx(late.z_min.value) and len(late.depths()) > 1
    late.z_min.value = late.z_max.value = 3.0
    assert late._start() is None
    assert "first and last depth are equal" in late.status.value


def test_dose_strategy_reads_the_features_table_and_lists_every_target(viewer, qtbot, microspheres, wait_for):
    """A user writes dose and budget into the labels layer's features table (as another tool
    would), picks 'dose', and sees every budget kept (checked here with B r afresh), the DMD image
    quantised down, and one row per E object in the target table."""
    import pandas as pd

    from napari_vlfe.core.illumination.dose import open_field_dose
    from napari_vlfe.core.illumination.transport import transport_matrix

    labels, grid, data = _spheres_e_edge_n(viewer, microspheres[1])
    labels.features = pd.DataFrame({"index": [1, 2], "dose": [0.05, np.nan], "budget": [np.nan, 0.01]})
    masks = _dock(viewer, MaskWidget, labels_layer=labels)
    assert masks.dose.native.isHidden()  # dose controls only for the dose strategy
    masks.strategy.value = "dose"
    assert not masks.dose.native.isHidden() and not masks.budget.native.isHidden() and masks.n_iter.native.isHidden()
    assert (masks.dose.value, masks.budget.value) == (0.05, 0.01)  # read from the features table
    masks.budget.value = 0.008
    assert float(labels.features.loc[labels.features["index"] == 2, "budget"].iloc[0]) == 0.008
    # an edit in the features table itself (napari's features table widget) counts at the next run
    features = labels.features.copy()
    features.loc[features["index"] == 2, "budget"] = 0.006
    labels.features = features
    masks._start()
    wait_for(qtbot, masks)
    dmd = _newest(viewer, "DMD image dose")
    meta = dmd.metadata[META]
    assert meta["rounding"] == "down"
    # the dose mask is planned on the pixels' beams (B_beam): its promise is checked there
    B = transport_matrix(data, grid, meta["rays"], masks.alpha.value, model="beam")
    v = B.matrix @ np.asarray(meta["mask"], np.float64).ravel() / open_field_dose(grid, meta["rays"])
    assert masks.budget.value == 0.006
    assert v[B.row_class == 2].max() <= 0.006 * (1 + 1e-6)
    assert "budgets kept" in masks.metrics.value
    from scipy import ndimage

    assert not masks.targets.isHidden() and masks.targets.rowCount() == ndimage.label(data == 1)[1]
    assert "dose mask:" in masks.status.value and masks.status.value.endswith("done")


def test_a_flood_of_progress_reports_shows_the_newest_without_nesting(viewer, qtbot, wait_for):
    """A step that reports 300 times at once: napari's progress bar handles pending events while it
    updates, so each queued report used to arrive inside the previous one's update (300 levels deep).
    The dock's bar must end on the newest report, its updates never nested."""
    import threading
    import traceback

    from napari_vlfe.widgets._common import StepWidget

    class Flood(StepWidget):
        run_label = "Flood"

        def __init__(self, viewer):
            super().__init__(viewer)
            self.finish_layout()

        def prepare(self):
            gate = threading.Event()
            self.gate = gate

            def job(progress):
                for k in range(300):
                    progress(k + 1, 300, f"report {k + 1}")
                gate.wait(30)  # the reports sit queued while the job lives
                return None

            return job, lambda result: None

    widget = Flood(viewer)
    viewer.window.add_dock_widget(widget)
    depths = []
    widget.progress_bar.changed.connect(lambda *_: depths.append(len(traceback.extract_stack())))
    widget._start()
    qtbot.waitUntil(lambda: widget.progress_line.value == "report 300", timeout=PATIENCE_MS)
    assert widget.progress_bar.value == 300
    widget.gate.set()
    wait_for(qtbot, widget)
    assert depths and max(depths) - min(depths) < 20, (min(depths), max(depths))


def test_a_2d_brush_stroke_paints_the_plane_shown_and_the_3d_brush_its_neighbours(viewer):
    """napari's own painting on the E/N/O layer: with the default brush, a stroke in the 2D view
    changes the plane shown only (it painted the planes above and below before); with the tab's
    3D brush, a ball across them."""
    from napari_vlfe.core.grid import VolumeGrid
    from napari_vlfe.widgets._annotation import make_class_layer

    grid = VolumeGrid.centred(np.linspace(-4.0, 4.0, 9), 30, 30, 1.0, 1.0)
    for brush_3d, planes in ((False, {4}), (True, {2, 3, 4, 5, 6})):  # a ball of diameter 5 planes
        layer = make_class_layer(viewer, grid, name=f"brush {brush_3d}", brush_3d=brush_3d)
        layer.brush_size = 5
        layer.paint((4, 15, 15), 1)
        assert set(np.flatnonzero(layer.data.any(axis=(1, 2)))) == planes, brush_3d


def test_calibration_with_a_saved_lenslet_grid_needs_no_white_frame(viewer, qtbot, guv_dir, tmp_path, wait_for):
    """Step 1 loads a grid saved by ``napari-vlfe calibrate``: a frame with no white frame beside it decodes."""
    import shutil

    from napari_vlfe.cli import main

    grid_path = tmp_path / "lenslet_grid.json"
    assert main(["calibrate", str(guv_dir / "Radiometry_GUVExperim1.tif"), "--out", str(grid_path)]) == 0
    frames = tmp_path / "frames"
    frames.mkdir()
    for name in ("Lightfield_GUVExperim1.tif", "metadata.txt"):
        shutil.copy(guv_dir / name, frames / name)
    widget = CalibrationWidget(viewer)
    viewer.window.add_dock_widget(widget)
    widget.raw_file.value = frames / "Lightfield_GUVExperim1.tif"
    raw = widget.open_file()
    widget._start()
    assert widget.worker is None and "saved lenslet grid" in widget.status.value  # no white frame: said, not run
    widget.grid_file.value = grid_path
    widget._start()
    wait_for(qtbot, widget)
    assert widget.status.value.startswith("saved grid lenslet_grid.json: pitch 15.3")
    lightfield = raw.metadata[META]["lightfield"]
    assert lightfield.data.shape == (15, 15, 28, 28) and np.isfinite(lightfield.data).all()


def test_a_picker_keeps_the_users_choice_and_never_falls_back_to_a_ground_truth(viewer):
    """Step 3's z-stack picker (issue 33): before a pick it follows the newest z-stack; a layer the
    user picked stays picked while others come and go; when the picked one goes, the newest z-stack
    takes its place, and with none left the picker is empty: never the ground truth, which it offers
    but does not choose (after any removal it fell back to its first choice, the ground truth)."""
    from napari_vlfe.widgets._annotation import AnnotationWidget

    volume = np.zeros((4, 8, 8), np.float32)
    truth = viewer.add_image(volume, name="ground truth", metadata={META: {"kind": "ground truth"}})
    first = viewer.add_image(volume, name="z-stack A")
    widget = AnnotationWidget(viewer)
    picker = widget.volume_layer
    assert picker.value is first and truth in list(picker.choices)
    second = viewer.add_image(volume, name="z-stack B")
    assert picker.value is second  # no pick yet: the default follows the work
    picker.native.setCurrentIndex(picker.native.findText("z-stack A"))  # the user's pick, in the box
    assert picker.value is first
    third = viewer.add_image(volume, name="z-stack C")
    viewer.add_points(np.zeros((1, 3)), name="points")  # a layer of another kind comes and goes
    viewer.layers.remove("points")
    viewer.layers.remove(second)
    assert picker.value is first
    viewer.layers.remove(first)  # the picked layer gone: the newest z-stack
    assert picker.value is third
    viewer.add_image(volume, name="z-stack D")
    assert picker.value.name == "z-stack D"  # its replacement was no pick of the user's: follows again
    viewer.layers.remove("z-stack D")
    viewer.layers.remove(third)
    assert picker.value is None and "ground truth" in viewer.layers  # empty, not the ground truth
    assert widget._start() is None and "choose" in widget.status.value


def test_the_comparison_plot_is_drawn_off_the_gui_thread_and_marks_infinite_contrast():
    """The plot is pixels made without Qt (a worker may draw it); S2's infinite contrast is a
    triangle on the top edge, not a point at an arbitrary 1e4."""
    from types import SimpleNamespace

    from napari_vlfe.widgets._masks import compare_plot

    curve = [("S1", 0.01, SimpleNamespace(contrast=3.0)), ("S2", 0.012, SimpleNamespace(contrast=float("inf"))),
             ("SART-10", 0.2, SimpleNamespace(contrast=40.0))]
    picture = compare_plot(curve, 300, 240)
    assert picture.shape == (240, 300, 4) and picture.dtype == np.uint8
    assert len(np.unique(picture.reshape(-1, 4), axis=0)) > 10  # drawn, not blank


def test_a_steps_output_layer_is_updated_in_place_even_when_its_shape_changes(viewer):
    """A step run again (more planes, another grid) hands its layer new data: the same layer takes it
    and its placement, so the user's layer settings stay and napari pays no removal (a full garbage
    collection); data with another number of axes, or of another kind, replaces the layer."""
    step = MaskWidget(viewer)
    first = step.add_or_update("illumination S2 [x]", np.zeros((3, 4, 5), np.float32), "image",
                               scale=(2.0, 1.0, 1.0), contrast_limits=(0.0, 1.0))
    first.opacity = 0.4  # the user's choice
    again = step.add_or_update("illumination S2 [x]", np.ones((6, 8, 5), np.float32), "image",
                               scale=(1.0, 0.5, 1.0), contrast_limits=(0.0, 2.0))
    assert again is first and again.data.shape == (6, 8, 5) and again.opacity == 0.4
    assert tuple(again.scale) == (1.0, 0.5, 1.0) and tuple(again.contrast_limits) == (0.0, 2.0)
    assert viewer.layers[-1].extent.data[1].tolist() == [5, 7, 4]  # napari re-sliced it: its new extent
    flat = step.add_or_update("illumination S2 [x]", np.ones((8, 5), np.float32), "image")
    assert flat is not first and flat.ndim == 2 and len(viewer.layers) == 1
    labels = step.add_or_update("illumination S2 [x]", np.ones((8, 5), np.uint8), "labels")
    assert labels.__class__.__name__ == "Labels" and len(viewer.layers) == 1
