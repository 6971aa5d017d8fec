"""The workspace as a user meets it (issue 15): one dock of tabs opened from the Plugins menu, driven
only through its buttons, pickers and canvas clicks, in a shown 1600 x 1000 window under Xvfb; what
is asserted is what the user sees (layers lined up in world coordinates, slider labels, defaults,
no warning toasts, the canvas's share of the window)."""

import os
from pathlib import Path

import numpy as np
import pytest
from qtpy.QtCore import QPoint, Qt

from napari_vlfe.widgets._common import META
from napari_vlfe.widgets._workspace import TABS, Workspace, open_workspace

from .conftest import PATIENCE_MS

pytestmark = pytest.mark.gui

WINDOW = (1600, 1000)


@pytest.fixture
def shown_viewer(make_napari_viewer):
    viewer = make_napari_viewer(show=True)
    viewer.window._qt_window.resize(*WINDOW)
    return viewer


def _workspace(viewer, qtbot) -> Workspace:
    dock, workspace = viewer.window.add_plugin_dock_widget("napari-vlfe", "Workspace")
    qtbot.waitUntil(lambda: workspace._placed, timeout=PATIENCE_MS)
    qtbot.wait(100)
    return workspace


def _press(qtbot, step, button="run_button", timeout=PATIENCE_MS):
    """Click a step's button as a user does, and wait while it computes."""
    before = step.worker
    getattr(step, button).native.click()
    if step.worker is not before and step.busy:
        # a double click (issue 33): one worker per step; the button is disabled and a second start
        # past it (the step's own entry point) is refused while the first runs
        first = step.worker
        assert not getattr(step, button).enabled
        getattr(step, button).native.click()
        step._start()
        assert step.worker is first
    if button == "run_button" and step.worker is not None:
        qtbot.waitUntil(lambda: not step.cancel_button.enabled, timeout=timeout)
        qtbot.wait(50)


def _newest(viewer, prefix):
    found = [layer for layer in viewer.layers if layer.name.startswith(prefix)]
    assert found, f"no layer named {prefix}... in {[layer.name for layer in viewer.layers]}"
    return found[-1]


def _canvas_fraction(viewer) -> float:
    canvas = viewer.window._qt_viewer.canvas.native
    window = viewer.window._qt_window
    assert (window.width(), window.height()) == WINDOW  # the screen holds the whole window
    return canvas.width() * canvas.height() / (window.width() * window.height())


def _click_world(viewer, qtbot, world_yx):
    """A left click on the canvas where the 2D view shows the world point (y, x)."""
    canvas = viewer.window._qt_viewer.canvas.native
    centre = np.asarray(viewer.scene.camera.center[-2:], float)
    zoom = viewer.scene.camera.zoom
    y, x = (np.asarray(world_yx, float) - centre) * zoom + np.array([canvas.height(), canvas.width()]) / 2
    qtbot.mouseClick(canvas, Qt.MouseButton.LeftButton, pos=QPoint(int(round(x)), int(round(y))))
    qtbot.wait(50)


def _warnings(records, start=0):
    from napari.utils.notifications import NotificationSeverity

    return [str(n.message) for n in records[start:] if n.severity in (NotificationSeverity.WARNING,
                                                                     NotificationSeverity.ERROR)]


def _centroid_world(layer, weights) -> np.ndarray:
    """Intensity centroid of a layer's (y, x) in world um, from its own data-to-world map."""
    weights = np.clip(np.asarray(weights, float), 0, None)
    rows, cols = np.indices(weights.shape)
    total = weights.sum()
    centre = np.array([(rows * weights).sum(), (cols * weights).sum()]) / total
    return np.asarray(layer.data_to_world(centre))[-2:]


def _screenshot(viewer, name, tmp_path):
    folder = os.environ.get("NAPARI_VLFE_SCREENSHOTS")
    target = Path(folder) / name if folder else tmp_path / name
    target.parent.mkdir(parents=True, exist_ok=True)
    viewer.screenshot(str(target), canvas_only=False, size=None)
    return target


def _clipped_fields(workspace, qtbot, key: str) -> list[str]:
    """The fields of a tab whose value a user cannot read at the dock's width: a field (spin box,
    combo box, path, check box) that sticks out of the tab's visible area, or whose text box is
    narrower than the text it holds (a spin box's value, a check box's text; a path field at least
    its minimum, a combo box at least eight characters: those elide by design)."""
    from magicgui.widgets import CheckBox, ComboBox, FileEdit, FloatSpinBox, LineEdit, SpinBox
    from qtpy.QtCore import QPoint

    from napari_vlfe.widgets._workspace import PATH_FIELD_MIN_PX

    workspace.show_step(key)
    qtbot.wait(50)
    index = [k for k, *_ in TABS].index(key)
    viewport = workspace.tabs.widget(index).viewport()
    clipped = []
    for widget in workspace.steps[key]:
        if not isinstance(widget, (CheckBox, ComboBox, FileEdit, FloatSpinBox, LineEdit, SpinBox)) or not widget.visible:
            continue
        native = widget.line_edit.native if isinstance(widget, FileEdit) else widget.native
        left = native.mapTo(viewport, QPoint(0, 0)).x()
        if left < 0 or left + native.width() > viewport.width() + 1:
            clipped.append(f"{key}.{widget.label}: {left}..{left + native.width()} px of {viewport.width()}")
            continue
        metrics = native.fontMetrics()
        if isinstance(widget, (FloatSpinBox, SpinBox)):
            text = native.lineEdit().text()
            need, have = metrics.horizontalAdvance(text), native.lineEdit().width()
        elif isinstance(widget, CheckBox):
            need, have = metrics.horizontalAdvance(native.text()) + 20, native.width()
        elif isinstance(widget, FileEdit):
            need, have = PATH_FIELD_MIN_PX, native.width()
        elif isinstance(widget, ComboBox):
            need, have = metrics.horizontalAdvance("x" * 8), native.width()
        else:
            need, have = metrics.horizontalAdvance("x" * 8), native.width()
        if have < need:
            clipped.append(f"{key}.{widget.label}: {have} px for {need} px")
    return clipped


def _tabs_in_reach(workspace) -> list[str]:
    """Tab buttons whose title does not fit in them, or that lie outside the dock."""
    bad = []
    for index in range(workspace.tabs.count()):
        button = workspace.tabs.tabButton(index)
        right = button.mapTo(workspace, button.rect().topRight()).x()
        if (not button.isVisible() or right > workspace.width()
                or button.fontMetrics().horizontalAdvance(button.text()) > button.width()):
            bad.append(button.text())
    return bad


def _end_to_end(viewer, qtbot, tmp_path, open_sample, in_focus: bool):
    from napari.utils.notifications import notification_manager

    start = len(notification_manager.records)
    workspace = _workspace(viewer, qtbot)
    assert _canvas_fraction(viewer) >= 0.6
    raw = open_sample(workspace)
    calibration = workspace.show_step("calibration")
    assert calibration.raw_layer.value is raw  # the frame just opened is the default
    assert "NA" in calibration.optics.value  # the optics line is filled at once, not after re-picking
    setup = workspace.steps["setup"]
    side = raw.metadata[META]["setup"].imaging
    assert setup.magnification.value == side.objective.magnification  # the loaded set-up, not generic values
    assert setup.pitch_um.value == side.microlens_array.pitch_um
    _press(qtbot, calibration)
    assert calibration.status.value.endswith("done") and "pitch" in calibration.status.value
    # every value readable after a run (the progress text used to widen the form's labels)
    assert _clipped_fields(workspace, qtbot, "calibration") == []

    reconstruction = workspace.show_step("reconstruction")
    assert reconstruction.lightfield_layer.value is raw
    depths = reconstruction.depths()
    assert depths is not None and len(depths) > 2  # the optics' planes, not 0 / 0 / 0
    _press(qtbot, reconstruction)
    assert reconstruction.status.value.endswith("done")
    assert _clipped_fields(workspace, qtbot, "reconstruction") == []
    zstack = _newest(viewer, "z-stack")
    assert viewer.dims.axis_labels == ("z", "y", "x")
    z_low, z_high = np.asarray(zstack.extent.world)[:, 0]
    assert z_low <= viewer.dims.point[0] <= z_high  # the new volume is in the current slice

    # one world: the raw frame, the lenslet centres and the z-stack line up within one lenslet
    d = raw.metadata[META]["lightfield"].lenslet_spacing_um
    grid = zstack.metadata[META]["grid"]
    centres = _newest(viewer, "lenslet centres").data
    lattice = np.stack(np.meshgrid(grid.y_um, grid.x_um, indexing="ij"), -1).reshape(-1, 2)
    nearest = np.min(np.linalg.norm(centres[:, None, :] - lattice[None, ::max(1, len(lattice) // 4000)], axis=-1),
                     axis=1)
    assert np.median(nearest) < d
    # the light's centroid: in the raw frame (flat-fielded, through the raw layer's own map) and in
    # the z-stack (summed over depth, through its scale and translate); in focus only (the GUV's
    # ring): light of spheres far from focus near the edge leaves the frame, not the z-stack
    meta = raw.metadata[META]
    dark = 0.0 if meta.get("dark") is None else np.asarray(meta["dark"], float)
    white = np.asarray(meta["white"], float) - dark
    flat = np.where(white > 0.2 * white.max(), (np.asarray(raw.data, float) - dark) / np.maximum(white, 1e-9), 0)
    raw_centre = _centroid_world(raw, flat - np.median(flat[flat > 0]))
    volume = np.asarray(zstack.data, float).sum(axis=0)
    volume_centre = _centroid_world(zstack, volume - np.median(volume))
    assert not in_focus or np.linalg.norm(raw_centre - volume_centre) < d, (raw_centre, volume_centre)

    annotation = workspace.show_step("annotation")
    assert annotation.volume_layer.value is zstack  # never the focal stack or a ground truth
    _press(qtbot, annotation)
    objects = annotation.objects_layer.value
    assert objects is not None and objects.data.max() >= 1
    classes = annotation.classes_layer()
    # a click on the canvas over object 1 makes it E
    viewer.layers.selection.active = objects
    voxel = np.argwhere(objects.data == 1)
    plane = int(np.bincount(voxel[:, 0]).argmax())
    viewer.dims.set_point(0, zstack.data_to_world((plane, 0, 0))[0])
    in_plane = voxel[voxel[:, 0] == plane]
    target = in_plane[np.argmin(np.linalg.norm(in_plane - in_plane.mean(axis=0), axis=1))]
    _click_world(viewer, qtbot, objects.data_to_world(target)[1:])
    assert np.all(classes.data[objects.data == 1] == 1), annotation.status.value
    # N: what a user paints with napari's brush on the E/N/O layer (label 2), inside the object
    viewer.layers.selection.active = classes
    classes.selected_label = 2
    inside = np.asarray(zstack.world_to_data(objects.data_to_world(target)))
    centre = np.array([plane, *(np.array(classes.data.shape[1:]) // 2)])
    classes.brush_size = 3
    classes.paint(centre if in_focus else inside, 2)
    assert np.count_nonzero(classes.data == 2) > 0
    mask_step = workspace.show_step("mask")
    assert mask_step.labels_layer.value is classes
    _press(qtbot, mask_step)
    assert mask_step.status.value.endswith("done"), mask_step.status.value
    assert _clipped_fields(workspace, qtbot, "mask") == [] and _clipped_fields(workspace, qtbot, "annotation") == []
    mask_step = workspace.show_step("mask")
    dmd = _newest(viewer, "DMD image")
    assert dmd.ndim == 2 and dmd.metadata[META]["mask"].ndim == 4  # the DMD image, the 4D mask behind it
    assert mask_step._canvas is None  # the comparison plot is opt-in
    assert all(layer.ndim in (2, 3) for layer in viewer.layers)  # nothing 4D in the volume's sliders
    assert [str(u) for u in zstack.units] == ["micrometer"] * 3
    illumination = _newest(viewer, "illumination")
    assert np.all(np.asarray(illumination.data)[classes.data == 2] == 0)  # S2 keeps N dark
    assert _warnings(notification_manager.records, start) == []
    assert _canvas_fraction(viewer) >= 0.6
    return workspace, raw, zstack, classes


@pytest.mark.slow
def test_guv_end_to_end_as_a_user(shown_viewer, qtbot, tmp_path, guv_dir):
    viewer = shown_viewer

    def open_guv(workspace):
        calibration = workspace.show_step("calibration")
        calibration.raw_file.value = guv_dir / "Lightfield_GUVExperim1.tif"
        calibration.open_button.native.click()
        return viewer.layers["Lightfield_GUVExperim1"]

    workspace, raw, zstack, classes = _end_to_end(viewer, qtbot, tmp_path, open_guv, in_focus=True)
    for layer in viewer.layers:  # the screenshot: the ring with its labels and the predicted light
        layer.visible = layer is raw or layer is classes or layer.name.startswith("illumination")
    viewer.layers.selection.active = classes
    viewer.fit_to_view(layers=[zstack])
    shot = _screenshot(viewer, "workspace_guv.png", tmp_path)
    assert shot.stat().st_size > 10_000
    dmd = _newest(viewer, "DMD image")
    for layer in viewer.layers:
        layer.visible = layer is dmd
    viewer.layers.selection.active = dmd
    viewer.fit_to_view(layers=[zstack])
    viewer.scene.camera.zoom *= 0.6  # the lit mirrors reach past the camera's field (oblique rays)
    _screenshot(viewer, "workspace_dmd.png", tmp_path)


@pytest.mark.slow
def test_microspheres_end_to_end_as_a_user(shown_viewer, qtbot, tmp_path):
    viewer = shown_viewer

    def open_microspheres(workspace):
        viewer.open_sample("napari-vlfe", "microspheres")
        return viewer.layers["microspheres raw light field"]

    workspace, raw, zstack, classes = _end_to_end(viewer, qtbot, tmp_path, open_microspheres, in_focus=False)
    viewer.open_sample("napari-vlfe", "microspheres_truth")  # as a user compares: File > Open Sample
    truth = viewer.layers["microspheres ground truth"]
    # the frame lies over the spheres that made it: the ground truth's centroid (an outside reference)
    d = raw.metadata[META]["lightfield"].lenslet_spacing_um
    summed = np.asarray(truth.data, float).sum(axis=0)
    z_centre = _centroid_world(zstack, np.asarray(zstack.data, float).sum(axis=0))
    truth_centre = _centroid_world(truth, summed)
    assert np.linalg.norm(z_centre - truth_centre) < d, (z_centre, truth_centre)
    assert workspace.steps["annotation"].volume_layer.value is zstack  # not the ground truth beside it


def test_one_dock_with_every_step_and_menu_entries_that_focus_a_tab(shown_viewer, qtbot):
    from qtpy.QtWidgets import QDockWidget, QScrollArea

    from napari_vlfe.widgets._workspace import open_annotation, open_reconstruction

    viewer = shown_viewer
    workspace = _workspace(viewer, qtbot)
    assert [workspace.tabs.tabText(i) for i in range(workspace.tabs.count())] == [t for _, t, *_ in TABS]
    assert all(isinstance(workspace.tabs.widget(i), QScrollArea) for i in range(workspace.tabs.count()))
    open_annotation(viewer)
    assert workspace.tabs.currentIndex() == 2
    open_reconstruction(viewer)
    assert workspace.tabs.currentIndex() == 1
    assert open_workspace(viewer) is workspace  # the same one dock
    docks = [d for d in viewer.window._qt_window.findChildren(QDockWidget) if "napari-vlfe" in d.windowTitle()]
    assert len(docks) == 1
    assert _canvas_fraction(viewer) >= 0.6
    assert _tabs_in_reach(workspace) == []  # every tab one click away: no scroll arrows
    clipped = [field for key, *_ in TABS for field in _clipped_fields(workspace, qtbot, key)]
    assert clipped == [], clipped


def test_every_control_has_a_tooltip_with_its_unit_or_range(shown_viewer, qtbot):
    from magicgui.widgets import FloatSpinBox, SpinBox

    workspace = _workspace(shown_viewer, qtbot)
    missing, no_range = [], []
    for key, step in workspace.steps.items():
        for widget in step:
            if type(widget).__name__ == "Container":
                continue
            if not (widget.tooltip or "").strip():
                missing.append(f"{key}.{type(widget).__name__} {widget.label or widget.name}")
            if isinstance(widget, (FloatSpinBox, SpinBox)) and "Range" not in widget.tooltip:
                no_range.append(f"{key}.{widget.label}")
    assert missing == [] and no_range == []


@pytest.mark.slow
def test_setup_tab_edits_reach_step_one(shown_viewer, qtbot, guv_dir):
    viewer = shown_viewer
    workspace = _workspace(viewer, qtbot)
    calibration = workspace.show_step("calibration")
    calibration.raw_file.value = guv_dir / "Lightfield_GUVExperim1.tif"
    calibration.open_button.native.click()
    setup = workspace.steps["setup"]
    assert setup.numerical_aperture.value == pytest.approx(1.2)
    setup.numerical_aperture.value = 1.0
    setup.apply_button.native.click()
    raw = calibration.raw_layer.value
    assert raw.metadata[META]["setup"].imaging.objective.numerical_aperture == pytest.approx(1.0)
    assert "60x/1 NA" in calibration.optics.value
    assert setup.status.value == f"used for {raw.name}"  # step 1 said where the set-up went
    # the illumination side the frame had is kept
    assert raw.metadata[META]["setup"].illumination is not None



def test_setup_tab_threads_bound_every_steps_core_call(shown_viewer, qtbot, guv_dir, monkeypatch):
    """Set-up's threads (1 here) reach the steps: the calibration runs with one numba and BLAS thread."""
    import numba
    from threadpoolctl import threadpool_info

    import napari_vlfe.core.imaging.calibration as calibration_module

    seen = {}
    original = calibration_module.calibrate_lenslet_grid

    def recording(*args, **kwargs):
        seen["numba"] = numba.get_num_threads()
        seen["blas"] = {p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"}
        return original(*args, **kwargs)

    monkeypatch.setattr(calibration_module, "calibrate_lenslet_grid", recording)
    workspace = _workspace(shown_viewer, qtbot)
    setup = workspace.steps["setup"]
    assert setup.threads.value == 0 and "not busy" in setup.threads.tooltip
    setup.threads.value = 1
    calibration = workspace.show_step("calibration")
    calibration.raw_file.value = guv_dir / "Lightfield_GUVExperim1.tif"
    calibration.open_button.native.click()
    _press(qtbot, calibration)
    assert seen == {"numba": 1, "blas": {1}}
    setup.threads.value = 0  # back to the default: no fixed number
    assert all(step.threads is None for step in workspace.steps.values() if hasattr(step, "threads")
               and step is not setup)

def test_pickers_offer_a_users_own_layers(shown_viewer, qtbot):
    """A Labels layer from another tool, of the z-stack's shape, is offered as objects; a plain 3D
    Labels layer with 1 / 2 as E/N labels; a focal stack is offered to step 3 but not chosen."""
    viewer = shown_viewer
    workspace = _workspace(viewer, qtbot)
    image = viewer.add_image(np.random.default_rng(0).random((4, 20, 20)), scale=(2.0, 1.5, 1.5), name="my stack")
    cellpose = viewer.add_labels(np.zeros((4, 20, 20), np.uint16), scale=(2.0, 1.5, 1.5), name="cellpose masks")
    annotation = workspace.steps["annotation"]
    assert annotation.volume_layer.value is image
    assert cellpose in [c for c in annotation.objects_layer.choices]
    mask_step = workspace.steps["mask"]
    assert cellpose in mask_step.labels_layer.choices
    grid = annotation._grid()
    assert grid.spacing_um == (2.0, 1.5, 1.5)
    focal = viewer.add_image(np.ones((4, 20, 20)), name="focal", metadata={META: {"kind": "focal stack"}})
    assert focal in annotation.volume_layer.choices and annotation.volume_layer.value is image


def test_a_plain_tiff_opens_with_napari_and_no_dialog(shown_viewer, tmp_path, guv_dir):
    import shutil

    import tifffile
    from napari.plugins import _npe2

    viewer = shown_viewer
    tifffile.imwrite(tmp_path / "plain.tif", np.arange(64, dtype=np.uint16).reshape(8, 8))
    assert "napari-vlfe" not in _npe2.get_readers(str(tmp_path / "plain.tif"))
    # plugin=None is what a drop or File > Open does: with two compatible readers and no preference
    # it raises MultipleReaderError, which the window answers with the "choose a reader" dialog
    [layer] = viewer.open(str(tmp_path / "plain.tif"), plugin=None)
    assert layer.data.shape == (8, 8)
    # a raw frame opens through the metadata beside it, napari-vlfe the only reader of that name
    folder = tmp_path / "guv"
    folder.mkdir()
    for name in ("Lightfield_GUVExperim1.tif", "Radiometry_GUVExperim1.tif", "DarkFrame_GUVExperim1.tif",
                 "metadata.txt"):
        shutil.copy(guv_dir / name, folder / name)
    assert list(_npe2.get_readers(str(folder / "metadata.txt"))) == ["napari-vlfe"]
    layers = viewer.open(str(folder / "metadata.txt"), plugin=None)
    assert [layer.name for layer in layers] == ["Lightfield_GUVExperim1"]
    assert layers[0].metadata[META]["white"] is not None


def test_painting_in_3d_changes_the_labels(shown_viewer, qtbot, microspheres):
    """A paint click in the 3D view paints (issue 15: every 3D click raised a broadcast error while a
    4D layer sat beside the labels; the workspace adds none). napari paints in 3D on the first
    labelled voxel along the ray: a user turns E voxels into N by clicking them in 3D."""
    from napari_vlfe.widgets._annotation import make_class_layer

    viewer = shown_viewer
    truth = microspheres[1]
    grid = truth.metadata[META]["grid"]
    labels = make_class_layer(viewer, grid)
    block = np.zeros(grid.shape, np.uint8)
    block[6:12, 8:16, 8:16] = 1
    labels.data = block.copy()
    assert all(layer.ndim <= 3 for layer in viewer.layers)
    viewer.dims.ndisplay = 3
    viewer.fit_to_view(layers=[labels])
    viewer.layers.selection.active = labels
    labels.mode = "paint"
    labels.selected_label = 2
    labels.brush_size = 10
    qtbot.wait(200)
    canvas = viewer.window._qt_viewer.canvas.native
    centre = QPoint(canvas.width() // 2, canvas.height() // 2)
    qtbot.mouseMove(canvas, centre)
    qtbot.mouseClick(canvas, Qt.MouseButton.LeftButton, pos=centre)
    qtbot.wait(100)
    painted = labels.data == 2
    assert painted[block == 1].sum() > 10  # E voxels the click's ray met are N now
    # the brush (a sphere of brush_size around the first labelled voxel on the ray) stays near the block
    near = np.argwhere(painted)
    assert near[:, 1].min() >= 8 - 5 and near[:, 1].max() <= 15 + 5 and near[:, 2].min() >= 8 - 5


def _warm_up_with_factories_spied(viewer, qtbot, monkeypatch, fail: bool):
    """Open the dock with napari's factory for layer controls recorded, or with its factory for
    canvas visuals failing as in a napari where it takes another form (napari's own layer additions
    use their own bindings of both); returns (the layers the factory was given, the layers
    inserted into the list)."""
    import napari._qt.layer_controls.qt_layer_controls_container as containers
    import napari._vispy.utils.visual as visuals

    given = []
    if fail:
        def failing(layer, **kwargs):
            given.append(layer)
            raise TypeError("create_vispy_layer() takes another form in this napari")

        monkeypatch.setattr(visuals, "create_vispy_layer", failing)
    else:
        original = containers.create_qt_layer_controls

        def recording(layer):
            given.append(layer)
            return original(layer)

        monkeypatch.setattr(containers, "create_qt_layer_controls", recording)
    inserted = []
    viewer.layers.events.inserted.connect(lambda e: inserted.append((e.value.name, e.value.units)))
    workspace = _workspace(viewer, qtbot)
    qtbot.waitUntil(lambda: workspace.warmed_up, timeout=PATIENCE_MS)
    qtbot.wait(100)
    return given, inserted


@pytest.mark.slow
def test_warm_up_pays_first_use_without_touching_the_layer_list(shown_viewer, qtbot, monkeypatch):
    """Opening the dock hands a layer of every kind the steps add (objects as int32 labels, E/N/O
    with the class colours) to napari's own factories for layer controls and canvas visuals, and
    never to the layer list: no layer comes and goes (a removal is napari's full garbage collection),
    no units warning; the kinds the user's own layers already are are skipped."""
    from napari.layers import Image, Labels, Points
    from napari.utils.colormaps import DirectLabelColormap
    from napari.utils.notifications import notification_manager

    own = shown_viewer.add_image(np.zeros((4, 4), np.float32), name="user frame", units="pixel")
    start = len(notification_manager.records)
    given, inserted = _warm_up_with_factories_spied(shown_viewer, qtbot, monkeypatch, fail=False)
    assert list(shown_viewer.layers) == [own]
    assert inserted == []
    kinds = sorted((type(layer).__name__, layer.ndim, str(getattr(layer.data, "dtype", "")),
                    isinstance(layer.colormap, DirectLabelColormap) if isinstance(layer, Labels) else None)
                   for layer in given)
    # the user's 2D float image paid for that kind already
    assert kinds == sorted([("Points", 2, "float64", None), ("Image", 3, "float32", None),
                            ("Labels", 3, "int32", False), ("Labels", 3, "uint8", True)])
    assert all(isinstance(layer, (Image, Labels, Points)) for layer in given)
    assert all(str(u) == "pixel" for layer in given for u in layer.units)
    assert _warnings(notification_manager.records, start) == []


@pytest.mark.slow
def test_warm_up_falls_back_to_adding_and_removing_where_napari_lacks_its_factories(shown_viewer, qtbot,
                                                                                     monkeypatch):
    """Where napari's factories take another form, each kind is added and removed instead: nothing
    stays in the layer list, and a user's own layers in pixels are met in pixels."""
    from napari.utils.notifications import notification_manager

    own = shown_viewer.add_image(np.zeros((4, 4), np.float32), name="user frame", units="pixel")
    start = len(notification_manager.records)
    given, inserted = _warm_up_with_factories_spied(shown_viewer, qtbot, monkeypatch, fail=True)
    assert len(given) == 4
    assert list(shown_viewer.layers) == [own]
    assert sorted(n for n, _ in inserted) == sorted(["napari-vlfe warm-up points", "napari-vlfe warm-up image",
                                                     "napari-vlfe warm-up labels", "napari-vlfe warm-up classes"])
    assert all(str(u) == "pixel" for _, units in inserted for u in units)
    assert _warnings(notification_manager.records, start) == []
