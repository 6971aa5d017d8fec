import numpy as np
import pytest

from napari_vlfe.core.optics.presets import paper_60x_setup
from napari_vlfe.core.optics.rays import RayBundle
from napari_vlfe.widgets._common import META
from napari_vlfe.widgets._device import DeviceDock
from napari_vlfe.widgets._session import SessionWidget

pytestmark = pytest.mark.gui


@pytest.fixture
def mask_layer(viewer):
    from napari_vlfe._layers import mask_layer as dmd_layer

    rays = RayBundle.from_side(paper_60x_setup().illumination)
    mask = np.zeros(rays.shape, np.float32)
    mask[:, :, 10:20, 10:30] = 1
    data, kwargs, _ = dmd_layer(mask, rays, "mask S2")
    return viewer.add_image(data, **kwargs)


def test_the_mask_is_shown_as_the_dmd_image_where_its_lenslets_sit(viewer, mask_layer):
    """The mask layer is the DMD image in sample um (issue 15): with every ray of lenslets t in
    [10, 20), s in [10, 30) on, the lit mirrors are those behind these lenslets, which the sample
    plane has at ((t - (T - 1) / 2) d, (s - (S - 1) / 2) d), the lenslet's square +- d / 2."""
    rays = mask_layer.metadata[META]["rays"]
    d = rays.lenslet_spacing_um
    assert mask_layer.ndim == 2 and [str(u) for u in mask_layer.units] == ["micrometer"] * 2
    lit = np.argwhere(mask_layer.data > 0.5)
    world = np.array([mask_layer.data_to_world(p) for p in lit[:: max(1, len(lit) // 2000)]])
    pixel_um = float(mask_layer.scale[0])
    y_low, y_high = (10 - 0.5 - (rays.n_t - 1) / 2) * d, (19 + 0.5 - (rays.n_t - 1) / 2) * d
    x_low, x_high = (10 - 0.5 - (rays.n_s - 1) / 2) * d, (29 + 0.5 - (rays.n_s - 1) / 2) * d
    assert world[:, 0].min() >= y_low - pixel_um and world[:, 0].max() <= y_high + pixel_um
    assert world[:, 1].min() >= x_low - pixel_um and world[:, 1].max() <= x_high + pixel_um
    # the lit area is the 10 x 20 lenslets' squares, to a pixel row around the block
    area = len(lit) * pixel_um**2
    assert area == pytest.approx(200 * d**2, rel=2 * pixel_um / d + 0.02)


def test_dock_connects_uploads_and_runs_a_simulated_dmd(viewer, qtbot, wait_for, mask_layer):
    dock = DeviceDock(viewer)
    viewer.window.add_dock_widget(dock, name="DMD")
    assert dock.connect()
    assert "firmware 6.6.0" in dock.info.value
    dock.mask_layer.reset_choices()
    dock.mask_layer.value = mask_layer
    dock.exposure_us.value = 2000
    assert not dock.start_button.enabled  # nothing uploaded yet: Start would fail (error 5)
    dock._start()
    wait_for(qtbot, dock)
    assert "uploaded 1 pattern" in dock.report.value and dock.start_button.enabled
    assert dock.status.value == "uploading to the DMD: done"  # not left at "uploading ..."
    dock.refresh_status()  # the 1 s status poll keeps the upload report
    assert dock.live.value == "stopped" and "uploaded 1 pattern" in dock.report.value
    assert dock._command("start")
    assert dock.live.value == "running"
    shown = dock.virtual_device.displayed_sequence()
    assert len(shown) == 1
    # what the mirrors show, against the MLA2 geometry worked out here: the mask lights every direction
    # of lenslets t 10-19, s 10-29, so exactly the pixels whose centres lie in that block of lenslet
    # cells (pitch m/p, the lenslet array centred on the 1920 x 1080 DMD) are on
    rays = mask_layer.metadata[META]["rays"]
    pitch = rays.side.lenslet_pitch_px
    x = (np.arange(1920) - 959.5) / pitch + (rays.n_s - 1) / 2  # lenslet coordinate of each pixel column
    y = (np.arange(1080) - 539.5) / pitch + (rays.n_t - 1) / 2
    expected = ((y >= 9.5) & (y < 19.5))[:, None] & ((x >= 9.5) & (x < 29.5))[None, :]
    assert np.array_equal(shown[0], expected)
    assert dock._command("stop") and dock.live.value == "stopped"
    dock.disconnect()
    assert dock.info.value == "not connected"


def test_dock_reports_device_errors_without_raising(viewer, qtbot, wait_for, mask_layer):
    dock = DeviceDock(viewer)
    viewer.window.add_dock_widget(dock)
    assert dock._start() is None and "connect the DMD first" in dock.status.value
    dock.connect()
    dock.mask_layer.reset_choices()
    dock.mask_layer.value = mask_layer
    dock.virtual_device.unplug_after_reports = dock.virtual_device.reports_received + 5
    dock._start()
    wait_for(qtbot, dock)
    assert "disconnected" in dock.status.value and not dock.start_button.enabled
    dock.virtual_device.replug()
    assert dock.connect()  # usable again after reconnecting
    assert not dock.start_button.enabled  # the half upload is not offered for starting
    # a device error reads by command name and the guide's meaning, not a bare number
    from napari_vlfe.device import DeviceError

    dock.driver.sequence_state = "unknown"  # what a fresh connection to a controller knows
    with pytest.raises(DeviceError, match=r"pattern start/stop \(0x1a24\) failed: error \d+ \("):
        dock.driver.start()  # nothing in the controller's LUT: it refuses
    dock.disconnect()


def test_dock_upload_can_be_cancelled(viewer, qtbot, wait_for, mask_layer):
    dock = DeviceDock(viewer)
    viewer.window.add_dock_widget(dock)
    dock.connect()
    dock.mask_layer.reset_choices()
    grey = np.random.default_rng(0).random(mask_layer.metadata[META]["mask"].shape).astype(np.float32)
    mask_layer.metadata[META]["mask"] = grey
    dock.mask_layer.value = mask_layer
    job, _ = dock.prepare()  # 6 bit planes of a grey mask
    from napari_vlfe.core.progress import Cancelled

    def report(done, total, message):
        raise Cancelled()

    with pytest.raises(Cancelled):
        job(report)  # what the worker's progress callback does once Cancel is pressed
    assert not dock.virtual_device.running  # the upload stopped the device on its way out
    dock.disconnect()


def test_dock_grey_mask_on_one_trigger_kept_on_the_controller_and_idle_on_close(viewer, qtbot, wait_for, mask_layer):
    """Through the dock's own fields and buttons: a grey mask on an external trigger waits for one
    trigger (its first bit plane) and has one dark gap (after its last); uploaded again it is found
    in the pattern memory (LUT only); "Show stored" with an order re-orders it without an upload;
    Disconnect leaves the mirrors idling."""
    dock = DeviceDock(viewer)
    viewer.window.add_dock_widget(dock)
    dock.serial_number.value = "VDLPC900-0001"  # the virtual controller's USB serial number
    assert dock.connect()
    grey = np.random.default_rng(2).random(mask_layer.metadata[META]["mask"].shape).astype(np.float32)
    mask_layer.metadata[META]["mask"] = grey
    dock.mask_layer.reset_choices()
    dock.mask_layer.value = mask_layer
    dock.trigger.value = "external (wait for trigger)"
    dock.dark_us.value = 700
    dock.trigger_delay_us.value = 250
    dock.keep_as.value = "grey S2"
    dock._start()
    wait_for(qtbot, dock)
    device = dock.virtual_device
    lut = device.lut_entries()
    assert len(lut) == 6 and [e.wait_for_trigger for e in lut] == [True] + [False] * 5
    assert [e.dark_time_us for e in lut] == [0] * 5 + [700]
    assert sum(e.exposure_us for e in lut) == 10_000  # the planes add up to the exposure asked
    assert device.trigger_in1[0] == 250 and "uploaded 6 pattern" in dock.report.value
    assert dock.stored.choices == ("grey S2",)
    loads = sum(command == 0x1A2B for command, _, _ in device.log)
    dock._start()
    wait_for(qtbot, dock)
    assert "already on the controller" in dock.report.value
    assert sum(command == 0x1A2B for command, _, _ in device.log) == loads  # no image data sent again
    dock.order.value = "5, 4, 3, 2, 1, 0"
    assert dock.show_stored() is not None and "nothing uploaded" in dock.report.value
    assert [e.bit_position for e in device.lut_entries()] == [5, 4, 3, 2, 1, 0]
    assert sum(command == 0x1A2B for command, _, _ in device.log) == loads
    assert dock.start_button.enabled and dock._command("start") and device.running
    dock.disconnect()
    assert device.idle and not device.running


@pytest.mark.slow
def test_session_save_and_reopen(viewer, qtbot, wait_for, tmp_path, mask_layer, microspheres):
    """Save and Open run in workers (their buttons disabled meanwhile); the reopened session keeps
    the source's names, the raw frame on its lenslet calibration (step 1 decodes it again without a
    white frame) and each mask's rounding on the mirrors (a dose mask's "down" keeps its budgets)."""
    from napari_vlfe.widgets._annotation import make_class_layer

    grid = microspheres[1].metadata[META]["grid"]
    raw = microspheres[0]
    volume = np.random.default_rng(1).random(grid.shape).astype(np.float32)
    viewer.add_image(volume, name="z-stack [x]", **grid.napari_kwargs(),
                     metadata={META: {"grid": grid, "kind": "z-stack", "source": "x"}})
    labels = make_class_layer(viewer, grid, source="x")
    data = np.array(labels.data)
    data[2:4, 5:8, 5:8] = 1
    labels.data = data
    mask_layer.metadata = {**mask_layer.metadata, META: {**mask_layer.metadata[META], "rounding": "down"}}
    widget = SessionWidget(viewer)
    widget.folder.value = tmp_path / "session"
    assert widget.save() is not None
    assert not widget.run_button.enabled and not widget.open_button.enabled
    assert widget.save() is None  # one worker at a time
    wait_for(qtbot, widget)
    assert widget.status.value.startswith("saved") and widget.run_button.enabled
    reopened = SessionWidget(viewer)
    reopened.folder.value = tmp_path / "session"
    viewer.layers.clear()
    assert reopened.open() is not None
    wait_for(qtbot, reopened)
    names = {layer.name for layer in reopened.opened}
    assert names == {"x", "z-stack [x]", "E/N/O labels [x]", "mask S2"}, names
    assert np.array_equal(viewer.layers["E/N/O labels [x]"].data, data)
    assert np.array_equal(viewer.layers["z-stack [x]"].data, volume)  # the labels' volume comes back too
    assert tuple(viewer.layers["z-stack [x]"].scale) == pytest.approx(grid.spacing_um)
    assert np.array_equal(viewer.layers["x"].data, raw.data)
    assert viewer.layers["mask S2"].data.shape == mask_layer.data.shape  # the DMD image again
    assert viewer.layers["mask S2"].metadata[META]["mask"].shape == mask_layer.metadata[META]["mask"].shape
    assert viewer.layers["mask S2"].metadata[META]["rounding"] == "down"
    # napari can open the folder through the plugin's reader too
    opened = viewer.open(str(tmp_path / "session"), plugin="napari-vlfe")
    assert len(opened) == 4
    assert len(viewer.open(str(tmp_path / "session" / "session.json"), plugin=None)) == 4  # File > Open


def test_sample_data_and_writers(viewer, tmp_path, mask_layer):
    viewer.open_sample("napari-vlfe", "guv")
    assert viewer.layers[-1].data.shape == (436, 436)
    viewer.open_sample("napari-vlfe", "microspheres")
    # the frame alone: its ground truth is a sample of its own, made from the same spheres
    assert [layer.name for layer in viewer.layers][-1] == "microspheres raw light field"
    assert "microspheres ground truth" not in viewer.layers
    viewer.open_sample("napari-vlfe", "microspheres_truth")
    truth = viewer.layers["microspheres ground truth"]
    assert truth.ndim == 3 and truth.visible and [str(u) for u in truth.units] == ["micrometer"] * 3
    # the sample is made once per process; each opening gets arrays of its own, writable
    raw = viewer.layers["microspheres raw light field"]
    raw.data[0, 0] += 7
    viewer.open_sample("napari-vlfe", "microspheres")
    again = [layer for layer in viewer.layers if layer.name.startswith("microspheres raw light field")][-1]
    assert again is not raw and again.data.flags.writeable
    assert int(again.data[0, 0]) == int(raw.data[0, 0]) - 7
    from napari_vlfe._writer import write_dmd_frames, write_volume
    from napari_vlfe.core.io.volume_io import read_ome_tiff

    [path] = write_volume(str(tmp_path / "truth.ome.tif"), truth.data, {"name": truth.name, "metadata": truth.metadata})
    volume = read_ome_tiff(path)
    assert volume.grid.spacing_um == pytest.approx(truth.metadata[META]["grid"].spacing_um)
    frames = write_dmd_frames(str(tmp_path / "dmd.png"), mask_layer.data, {"metadata": mask_layer.metadata})
    assert len(frames) == 1 and frames[0].endswith("dmd_000.png")
    with pytest.raises(ValueError, match="not an illumination mask"):
        write_dmd_frames(str(tmp_path / "x.png"), mask_layer.data, {"metadata": {}})
