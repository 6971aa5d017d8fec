"""The DLPC900 as a Micro-Manager SLM and the simulated light-field camera, in a real UniMMCore.

What the SLM is held to is the virtual controller's own decoding of the USB traffic (its
pattern LUT and image memory, whose codec tests/device/test_protocol.py holds to TI's DLPU018 and
its golden streams), never the adapter's idea of what it sent; grey levels against the bit-plane
arithmetic written out here."""

import numpy as np
import pytest

from napari_vlfe.device.mm import CAMERA_LABEL, DLPC900SLM, SLM_LABEL, simulated_core
from napari_vlfe.device.virtual import VirtualBackend

pytestmark = pytest.mark.xdist_group("loop")


@pytest.fixture
def core(loop_world):
    core, slm, camera = simulated_core(loop_world)
    yield core, slm, camera
    core.unloadAllDevices()


def test_unimmcore_holds_both_devices(core):
    mmc, slm, camera = core
    assert mmc.getSLMDevice() == SLM_LABEL and mmc.getCameraDevice() == CAMERA_LABEL
    assert (mmc.getSLMHeight(), mmc.getSLMWidth()) == (1080, 1920)  # the DLP6500 behind the virtual DLPC900
    assert mmc.getSLMBytesPerPixel(SLM_LABEL) == 1
    assert (mmc.getImageHeight(), mmc.getImageWidth()) == camera.sensor_shape()
    assert mmc.getSLMSequenceMaxLength(SLM_LABEL) == 400  # DLPU018: 400 binary patterns on the fly


def test_binary_image_is_one_pattern_on_the_mirrors(core):
    mmc, slm, _ = core
    rng = np.random.default_rng(1)
    image = np.where(rng.random((1080, 1920)) > 0.8, 255, 0).astype(np.uint8)
    mmc.setSLMExposure(SLM_LABEL, 12.5)
    mmc.setSLMImage(image)
    mmc.displaySLMImage()
    device = slm.driver.backend.device
    entries = device.lut_entries()
    assert device.running and len(entries) == 1
    assert entries[0].exposure_us == 12_500 and entries[0].bit_depth == 1
    np.testing.assert_array_equal(device.displayed_sequence()[0], image > 0)
    np.testing.assert_array_equal(mmc.getSLMImage(SLM_LABEL), image)
    assert int(mmc.getProperty(SLM_LABEL, "bit_planes")) == 1


def test_grey_image_as_binary_weighted_bit_planes(core):
    mmc, slm, _ = core
    image = np.tile(np.arange(256, dtype=np.uint8), (1080, 8))[:, :1920]
    mmc.setSLMExposure(SLM_LABEL, 10.0)
    mmc.setSLMImage(image)
    mmc.displaySLMImage()
    device = slm.driver.backend.device
    entries = device.lut_entries()
    # 10 ms over 2^k - 1 levels: k = 6 is the most whose least plane lasts >= 105 us (10000 / 63 = 158.7);
    # by hand, C(k) = round(10000 (2^k - 1) / 63) = 0, 159, 476, 1111, 2381, 4921, 10000: planes C(k+1) - C(k)
    assert len(entries) == 6
    assert [e.exposure_us for e in entries] == [159, 317, 635, 1270, 2540, 5079]
    assert sum(e.exposure_us for e in entries) == 10_000  # a fully-on mirror gets the whole exposure
    levels = (image.astype(np.int64) * 63) // 255  # 63 levels, rounded down
    for b, plane in enumerate(device.displayed_sequence()):
        np.testing.assert_array_equal(plane, ((levels >> b) & 1).astype(bool))
    # what an exposure sees: the exposure-weighted mean of the planes, level / 63 to within the integer
    # microseconds (3 us of 10 ms: ceil(6 / 2) runs of set bits, each off by at most 1 us), never
    # above the grey asked by more than that
    assert levels.max() == 63 and np.count_nonzero(np.bincount(levels.ravel())) == 64
    seen = slm.showing()
    np.testing.assert_allclose(seen, levels / 63.0, atol=3e-4)
    assert np.all(seen <= image / 255.0 + 3e-4)


def test_short_exposure_takes_fewer_planes(core):
    mmc, slm, _ = core
    image = np.full((1080, 1920), 100, np.uint8)
    mmc.setSLMExposure(SLM_LABEL, 5.0)  # 5000 / 63 = 79 us < 105; 5000 / 31 = 161: five planes
    mmc.setSLMImage(image)
    mmc.displaySLMImage()
    entries = slm.driver.backend.device.lut_entries()
    # C(k) = round(5000 (2^k - 1) / 31) = 0, 161, 484, 1129, 2419, 5000
    assert [e.exposure_us for e in entries] == [161, 323, 645, 1290, 2581]
    with pytest.raises(ValueError, match="SLM exposure"):
        mmc.setSLMExposure(SLM_LABEL, 0.05)


def test_triggered_sequence_steps_with_the_camera(core):
    mmc, slm, camera = core
    frames = [np.zeros((1080, 1920), np.uint8) for _ in range(3)]
    for k, frame in enumerate(frames):
        frame[:, 600 * k:600 * k + 300] = 255
    mmc.setSLMExposure(SLM_LABEL, 10.0)
    mmc.loadSLMSequence(SLM_LABEL, frames)
    mmc.startSLMSequence(SLM_LABEL)
    device = slm.driver.backend.device
    assert all(e.wait_for_trigger for e in device.lut_entries())
    for k in range(4):  # each camera frame's exposure-out steps the LUT; it wraps round
        np.testing.assert_array_equal(slm.showing(), frames[k % 3] / 255.0)
        mmc.snapImage()
    mmc.stopSLMSequence(SLM_LABEL)
    assert slm.showing() is None
    with pytest.raises(ValueError, match="binary"):
        mmc.loadSLMSequence(SLM_LABEL, [np.full((1080, 1920), 7, np.uint8)])


def test_slm_rejects_an_image_of_the_wrong_shape(core):
    mmc, _, _ = core
    with pytest.raises(ValueError):
        mmc.setSLMImage(np.zeros((768, 1024), np.uint8))


def test_camera_sees_only_noise_while_the_dmd_is_dark(core, loop_world):
    mmc, slm, camera = core
    mmc.setExposure(10.0)
    mmc.snapImage()
    dark = mmc.getImage().astype(np.float64)
    # read noise of 2 e- clipped at zero: mean about 2 / sqrt(2 pi) = 0.8, nothing like a lit frame
    assert dark.mean() < 2.0
    mmc.setSLMImage(np.full((1080, 1920), 255, np.uint8))
    mmc.displaySLMImage()
    mmc.snapImage()
    lit = mmc.getImage().astype(np.float64)
    assert lit.mean() > 100 * max(dark.mean(), 1e-3)
    assert mmc.getImage().dtype == np.uint16


def test_mirror_frames_are_linear_in_the_light(core, loop_world):
    """With the mirror in, the camera records the DMD's light field reflected: half the lenslet
    block's mirrors give half the light of all of them (Poisson noise aside)."""
    mmc, slm, camera = core
    mmc.setProperty(CAMERA_LABEL, "sample", "mirror")
    index = loop_world.geometry.pixel_rays()
    full = np.where(index >= 0, 255, 0).astype(np.uint8)
    half = full.copy()
    half[:, :960] = 0
    sums = []
    for image in (full, half):
        mmc.setSLMImage(image)
        mmc.displaySLMImage()
        mmc.snapImage()
        sums.append(mmc.getImage().astype(np.float64).sum())
    on = [np.count_nonzero(full), np.count_nonzero(half)]
    assert sums[1] / sums[0] == pytest.approx(on[1] / on[0], rel=0.05)


def test_slm_without_a_controller_says_so():
    from napari_vlfe.device.driver import DeviceNotFound
    from napari_vlfe.device.virtual import VirtualDLPC900

    device = VirtualDLPC900()
    device.plugged = False
    slm = DLPC900SLM(backend=VirtualBackend(device))
    with pytest.raises(DeviceNotFound, match="found on USB"):
        slm.initialize()


def _shown_on(device) -> np.ndarray:
    """What the virtual controller's mirrors show, from its own decoding of the USB traffic."""
    return device.showing()


@pytest.mark.parametrize("as_image", ["bool array", "SLMImage of bool", "0/1 uint8"])
def test_pymmcore_plus_mda_shows_each_events_slm_image(core, tmp_path, as_image):
    """pymmcore-plus's own runner (``core.mda.run``) over slm_image events: every frame is taken
    with that event's mask on the mirrors. A bool mask (which pymmcore-plus turns into 0/1 for an
    SLM it does not know) lights its mirrors as a binary mask; the frames land in pymmcore-plus's
    OME-TIFF writer with the sample-plane pixel size in um."""
    import tifffile
    import useq

    core_, slm, camera = core
    device = slm.driver.backend.device
    height, width = slm.shape()
    masks = [np.zeros((height, width), bool) for _ in range(2)]
    masks[0][400:500, 800:900] = True
    masks[1][600:700, 1000:1100] = True
    shown = []
    core_.mda.events.frameReady.connect(lambda image, event, meta: shown.append(_shown_on(device).copy()))

    def wrap(mask):
        if as_image == "bool array":
            return mask
        if as_image == "SLMImage of bool":
            return useq.SLMImage(data=mask)
        return mask.astype(np.uint8)

    events = [useq.MDAEvent(index={"t": k}, slm_image=wrap(m), exposure=10.0) for k, m in enumerate(masks)]
    core_.mda.run(events, output=str(tmp_path / "run.ome.tif"))
    assert len(shown) == 2
    for mask, mirrors in zip(masks, shown):
        np.testing.assert_array_equal(mirrors > 0.5, mask)  # the mask's mirrors fully on, no others
    with tifffile.TiffFile(tmp_path / "run.ome.tif") as tif:
        assert tif.series[0].shape[0] == 2
        pixels = tif.ome_metadata.split("PhysicalSizeX=\"")[1].split("\"")[0]
    imaging = camera.microscope.imaging
    assert float(pixels) == pytest.approx(imaging.device.pixel_pitch_um / imaging.objective.magnification)
    assert core_.getPixelSizeUm() == pytest.approx(float(pixels))


def test_pymmcore_plus_mda_time_lapse_to_ome_zarr(core, tmp_path):
    """A plain time plan (no SLM events, so pymmcore-plus may sequence them) and its OME-Zarr writer."""
    import useq

    core_, _, _ = core
    frames = []
    core_.mda.events.frameReady.connect(lambda image, event, meta: frames.append(event.index["t"]))
    core_.mda.run(useq.MDASequence(time_plan={"interval": 0, "loops": 3}), output=str(tmp_path / "run.ome.zarr"))
    assert frames == [0, 1, 2] and (tmp_path / "run.ome.zarr").is_dir()


def test_an_image_shown_again_comes_from_the_pattern_memory(core):
    """Two grey images alternated in a real UniMMCore: each is uploaded once, then shown from the
    controller's memory with its LUT only; the mirrors still show the right one each time."""
    mmc, slm, _ = core
    device = slm.driver.backend.device
    blocks = np.random.default_rng(4).integers(0, 256, (135, 240)).astype(np.uint8)
    images = [np.tile(np.arange(256, dtype=np.uint8), (1080, 8))[:, :1920], np.kron(blocks, np.ones((8, 8), np.uint8))]
    mmc.setSLMExposure(SLM_LABEL, 10.0)
    reports = []
    for k in range(4):
        mmc.setSLMImage(images[k % 2])
        mmc.displaySLMImage()
        reports.append(int(mmc.getProperty(SLM_LABEL, "usb_reports")))
        levels = (images[k % 2].astype(np.int64) * 63) // 255
        np.testing.assert_allclose(slm.showing(), levels / 63.0, atol=3e-4)
    assert int(mmc.getProperty(SLM_LABEL, "reused_uploads")) == 2
    assert reports[2] < reports[0] / 10 and reports[3] < reports[1] / 10
    assert sum(command == 0x1A2B for command, _, _ in device.log[-20:]) == 0


def test_slm_by_serial_number_and_idle_at_shutdown():
    from napari_vlfe.device.virtual import VirtualDLPC900

    first, second = VirtualDLPC900(serial_number="A-1"), VirtualDLPC900(serial_number="B-2")
    slm = DLPC900SLM(backend=VirtualBackend(first, second), serial_number="B-2")
    slm.initialize()
    slm.set_image(np.full((1080, 1920), 255, np.uint8))
    slm.display_image()
    assert second.running and first.messages_received == 0
    slm.shutdown()
    assert second.idle and not second.running and not second.claimed


def test_slm_trigger_delays_are_core_properties_with_the_guides_limits(core):
    mmc, slm, _ = core
    device = slm.driver.backend.device
    mmc.setProperty(SLM_LABEL, "trigger_in_delay_us", 300)
    mmc.setProperty(SLM_LABEL, "trigger_out_delay_us", -20)
    assert device.trigger_in1[0] == 300 and device.trigger_out1 == (0, -20, -20)
    assert (mmc.getPropertyLowerLimit(SLM_LABEL, "trigger_in_delay_us"),
            mmc.getPropertyUpperLimit(SLM_LABEL, "trigger_in_delay_us")) == (105, 65535)
    with pytest.raises(Exception, match="limit|range|105"):
        mmc.setProperty(SLM_LABEL, "trigger_in_delay_us", 50)
    assert device.trigger_in1[0] == 300
