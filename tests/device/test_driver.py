"""The real driver over real pyusb calls, against the virtual DLPC900 built from TI's guide (DLPU018)."""

import numpy as np
import pytest
import usb.core

from napari_vlfe.device import (
    DeviceDisconnected,
    DeviceError,
    DeviceNotFound,
    DLPC900Driver,
    VirtualBackend,
    VirtualDLPC900,
)
from napari_vlfe.device import protocol as p


@pytest.fixture
def device():
    return VirtualDLPC900()


@pytest.fixture
def driver(device):
    backend = VirtualBackend(device)
    drv = DLPC900Driver(backend=backend, timeout_ms=10, retries=2).connect()
    yield drv
    drv.close()


def _frames(n, seed=0, shape=(1080, 1920)):
    rng = np.random.default_rng(seed)
    blocks = (shape[0] // 40, shape[1] // 40)
    return np.kron(rng.random((n,) + blocks) > 0.5, np.ones((40, 40))).astype(bool)


def _commands(device):
    return [command for command, _, _ in device.log]


def test_connect_detaches_claims_reads_the_dmd_and_releases(device):
    backend = VirtualBackend(device)
    with DLPC900Driver(backend=backend) as drv:
        assert backend.claimed and not backend.kernel_driver_active
        assert drv.dmd.name == "DLP6500" and drv.dmd_shape == (1080, 1920)
        assert drv.firmware_version() == "6.6.0"
        assert drv.hardware_status()["internal initialization success"]
    assert not backend.claimed and backend.kernel_driver_active and backend.open_handles == 0


def test_found_through_usb_core_find(device):
    found = usb.core.find(idVendor=0x0451, idProduct=0xC900, backend=VirtualBackend(device))
    assert found is not None and found.idVendor == 0x0451


def test_nothing_found_is_a_clear_error(device):
    device.unplug()
    with pytest.raises(DeviceNotFound, match="0451"):
        DLPC900Driver(backend=VirtualBackend(device)).connect()


def test_upload_follows_the_documented_order(driver, device):
    frames = _frames(30)
    device.log.clear()
    driver.upload_sequence(frames, exposure_us=500, dark_time_us=100)
    c = p.DLPC900
    commands = _commands(device)
    # DLPU018 "Image On-The-Fly" example: mode, LUT definitions, LUT configuration, images (last first), start
    assert commands[:2] == [c.pattern_start_stop, c.display_mode]
    assert commands[2:32] == [c.pattern_entry] * 30 and commands[32] == c.lut_config
    inits = [k for k, cmd in enumerate(commands) if cmd == c.image_load_init]
    assert len(inits) == 2 and inits[0] == 33 and all(cmd != c.pattern_entry for cmd in commands[33:])
    assert not driver.main_status()["running"]  # left stopped after an upload
    driver.start()
    assert driver.main_status()["running"] and driver.main_status()["raw"] == 0x02  # bit 1, DLPU018 2.1.3
    shown = device.displayed_sequence()
    assert len(shown) == 30 and all(np.array_equal(a, b) for a, b in zip(shown, frames))
    assert device.lut_config == p.LutConfiguration(30, 0)  # repeat forever
    assert all(e.dark_time_us == 100 and e.exposure_us == 500 for e in device.lut_entries())


def test_per_pattern_exposures_reach_the_lut(driver, device):
    exposures = [105 * 2**k for k in range(6)]
    driver.upload_sequence(_frames(6), exposure_us=exposures, repeats=2)
    assert [e.exposure_us for e in device.lut_entries()] == exposures
    assert device.lut_config == p.LutConfiguration(6, 12)  # twice through: 12 patterns displayed


def test_everything_is_checked_before_any_usb_traffic(driver, device):
    sent = driver.reports_sent
    cases = [
        (dict(exposure_us=0.5), TypeError, "whole number of microseconds"),
        (dict(exposure_us=50), ValueError, r"exposure_us of pattern 0 must be in \[105"),
        (dict(exposure_us=1 << 24), ValueError, "exposure_us of pattern 0"),
        (dict(exposure_us=[500, 500]), ValueError, "one per pattern"),
        (dict(exposure_us=500, dark_time_us=1 << 24), ValueError, "dark_time_us"),
        (dict(exposure_us=500, repeats=0), ValueError, "repeats"),
    ]
    for kwargs, error, match in cases:
        with pytest.raises(error, match=match):
            driver.upload_sequence(_frames(1), **kwargs)
    with pytest.raises(ValueError, match="between 1 and 400"):
        driver.upload_sequence(np.zeros((401, 1080, 1920), bool), exposure_us=500)
    with pytest.raises(ValueError, match=r"\(N, 1080, 1920\)"):
        driver.upload_sequence(np.zeros((2, 768, 1024), bool), exposure_us=500)
    with pytest.raises(ValueError, match="delay_us"):
        driver.set_trigger_in(delay_us=50)
    with pytest.raises(ValueError, match="delay_us"):
        driver.set_trigger_in(delay_us=70_000)
    assert driver.reports_sent == sent  # not one report went out


def test_trigger_in_delay_default_is_the_reset_value(driver, device):
    assert device.trigger_in1 == (105, 0)  # DLPU018 2.4.3.1: reset value d105
    driver.set_trigger_in(delay_us=250, falling_edge=True)
    assert device.trigger_in1 == (250, 1)


def test_device_rejects_what_the_guide_says_it_rejects(driver, device):
    c = p.DLPC900
    entry = p.PatternEntry(index=0, exposure_us=500, dark_time_us=0, image_index=0, bit_position=0)
    with pytest.raises(DeviceError, match="error 5"):  # LUT definitions need a pattern display mode first
        driver.transact(c.pattern_entry, entry.encode())
    driver.set_display_mode("pattern on the fly")
    short = p.PatternEntry(index=0, exposure_us=50, dark_time_us=0, image_index=0, bit_position=0)
    with pytest.raises(DeviceError, match="error 14.*exposure time"):
        driver.transact(c.pattern_entry, short.encode())
    with pytest.raises(DeviceError, match="error 7"):  # configuration of entries never defined
        driver.transact(c.lut_config, p.LutConfiguration(3).encode())
    with pytest.raises(DeviceError, match="error 7"):  # image data without an image-load init
        driver.transact(c.image_load, b"\x02\x00ab")
    with pytest.raises(DeviceError, match="error 3"):
        driver.transact(0x7777)
    assert driver.error_code() == 3  # the code of the last executed command (2.1.6)


@pytest.mark.parametrize("kind", ["drop", "late"])
def test_a_lost_reply_at_any_chunk_restarts_that_image_and_never_duplicates_data(kind):
    frames = _frames(3)
    n_chunks = -(-len(p.splash_image(p.pack_patterns(frames))) // p.MAX_IMAGE_CHUNK)
    # messages before the first chunk: firmware type (connect), stop, mode, 3 definitions, configuration, init
    first_chunk = 1 + 2 + 3 + 1 + 1
    for position in range(n_chunks):
        device = VirtualDLPC900()
        getattr(device, f"{kind}_reply_at").add(first_chunk + position)
        drv = DLPC900Driver(backend=VirtualBackend(device), timeout_ms=5, retries=2).connect()
        drv.upload_sequence(frames, exposure_us=500)
        drv.start()
        assert drv.image_load_restarts == 1, position
        shown = device.displayed_sequence()
        assert len(shown) == 3 and all(np.array_equal(a, b) for a, b in zip(shown, frames)), position
        drv.close()


def test_upload_fails_cleanly_when_replies_stay_lost(device, tmp_path):
    drv = DLPC900Driver(backend=VirtualBackend(device), timeout_ms=5, retries=1).connect()
    original = device._reply

    def lose_image_data(message, data=b"", failed=False):
        if message.command == p.DLPC900.image_load:
            return None
        return original(message, data, failed)

    device._reply = lose_image_data
    with pytest.raises(TimeoutError):
        drv.upload_sequence(_frames(2), exposure_us=500, keep_dir=tmp_path / "frames")
    assert drv.image_load_restarts == 1  # bounded: one restart, then the error
    assert not device.running  # stopped after the failure
    assert len(list((tmp_path / "frames").glob("*.png"))) == 2  # the frames stay on disk
    drv.close()


def test_timeout_after_bounded_retries(driver, device):
    device.drop_replies = 10
    with pytest.raises(TimeoutError, match="3 tries"):
        driver.stop()


def test_stale_replies_are_skipped_by_sequence(driver, device):
    device.late_replies = 1
    driver.stop()  # its reply arrives late: the retry's reply is read, the stale one skipped next
    assert driver.main_status()["running"] is False


def test_unplug_mid_upload_then_reconnect(device, tmp_path):
    backend = VirtualBackend(device)
    drv = DLPC900Driver(backend=backend, timeout_ms=10).connect()
    frames = _frames(2)
    device.unplug_after_reports = device.reports_received + 40
    with pytest.raises(DeviceDisconnected):
        drv.upload_sequence(frames, exposure_us=500, keep_dir=tmp_path / "frames")
    assert not drv.connected and len(list((tmp_path / "frames").glob("*.png"))) == 2
    device.replug()
    drv.connect()
    drv.upload_sequence(frames, exposure_us=500)
    drv.start()
    assert len(device.displayed_sequence()) == 2
    drv.close()


def test_mode_change_needs_a_stop_first(driver, device):
    driver.upload_sequence(_frames(1), exposure_us=500)
    driver.start()
    with pytest.raises(DeviceError, match="error 5"):
        driver.transact(p.DLPC900.display_mode, bytes([0]))
    driver.set_display_mode("video")  # the driver stops first, as DLPU018 2.4.1 asks
    assert device.mode == 0 and not device.running


def test_dlp9000_dual_controller_at_2560_x_1600():
    device = VirtualDLPC900(dmd=p.DMD_MODELS[2])
    with DLPC900Driver(backend=VirtualBackend(device), timeout_ms=10) as drv:
        assert drv.dmd.name == "DLP9000" and drv.dmd_shape == (1600, 2560)
        assert drv.hardware_status()["secondary controller present"]
        frames = _frames(3, shape=(1600, 2560))
        frames[:, :, 1280:] = ~frames[:, :, 1280:]  # the halves differ
        device.log.clear()
        drv.upload_sequence(frames, exposure_us=500)
        drv.start()
        commands = _commands(device)
        assert commands.count(p.DLPC900.image_load_init) == 1 and commands.count(p.DLPC900.image_load_init_secondary) == 1
        shown = device.displayed_sequence()
        assert all(np.array_equal(a, b) for a, b in zip(shown, frames))
        with pytest.raises(ValueError, match=r"\(N, 1600, 2560\)"):
            drv.upload_sequence(_frames(1), exposure_us=500)


def test_dlp6500_refuses_the_secondary_controller(driver):
    with pytest.raises(DeviceError, match="error 4"):
        driver.set_display_mode("pattern on the fly")
        driver.transact(p.DLPC900.image_load_init_secondary, b"\x00\x00\x40\x00\x00\x00")


def test_pre_stored_pattern_mode(device):
    stored = p.pack_patterns(_frames(2))
    device.flash_images = {0: stored}
    with DLPC900Driver(backend=VirtualBackend(device), timeout_ms=10) as drv:
        drv.run_prestored([(0, 1), (0, 0)], exposure_us=[1000, 2000])
        assert drv.main_status()["running"] and device.mode == p.DISPLAY_MODES["pre-stored"]
        shown = device.displayed_sequence()
        assert np.array_equal(shown[0], _frames(2)[1]) and np.array_equal(shown[1], _frames(2)[0])
        with pytest.raises(DeviceError, match="error 11"):  # an image that is not in flash
            drv.run_prestored([(3, 0)], exposure_us=1000)


def test_start_is_refused_after_a_failed_upload_until_a_complete_one(device):
    """30 patterns (two 24-bit images) uploaded and shown; then 30 new ones whose upload times out
    in the first image's data (the LUT is already rewritten): the controller would play a mix of
    old images, new ones and half-written ones. start() refuses, sends nothing, and works again
    after a complete upload, which then shows exactly the new frames."""
    drv = DLPC900Driver(backend=VirtualBackend(device), timeout_ms=5, retries=1).connect()
    old, new = _frames(30, seed=1), _frames(30, seed=2)
    drv.upload_sequence(old, exposure_us=500)
    drv.start()
    assert drv.sequence_state == "complete" and device.running
    original = device._reply
    lost = {"on": True}

    def lose_image_data(message, data=b"", failed=False):
        if lost["on"] and message.command == p.DLPC900.image_load:
            return None
        return original(message, data, failed)

    device._reply = lose_image_data
    with pytest.raises(TimeoutError):
        drv.upload_sequence(new, exposure_us=500)
    assert drv.sequence_state == "partial" and not device.running
    # what the device would play now: neither the old sequence nor the new one
    mixed = device.displayed_sequence()
    assert not all(np.array_equal(a, b) for a, b in zip(mixed, new))
    sent = device.messages_received
    with pytest.raises(DeviceError, match="did not complete"):
        drv.start()
    assert device.messages_received == sent and not device.running  # nothing reached the controller
    lost["on"] = False
    drv.upload_sequence(new, exposure_us=500)
    drv.start()
    shown = device.displayed_sequence()
    assert device.running and len(shown) == 30 and all(np.array_equal(a, b) for a, b in zip(shown, new))
    drv.close()


def test_start_is_refused_after_a_failed_prestored_lut(device):
    drv = DLPC900Driver(backend=VirtualBackend(device), timeout_ms=5, retries=0).connect()
    device.flash_images[0] = p.pack_patterns(_frames(1))
    device.drop_reply_at.add(device.messages_received + 3)  # stop, mode, then the first LUT entry
    with pytest.raises(TimeoutError):
        drv.run_prestored([(0, 0), (0, 0)], exposure_us=500)
    with pytest.raises(DeviceError, match="did not complete"):
        drv.start()
    drv.run_prestored([(0, 0)], exposure_us=500)
    assert device.running and drv.sequence_state == "complete"
    drv.close()
