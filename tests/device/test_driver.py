"""The real driver over real pyusb calls, against the byte-level virtual DLPC900."""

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


@pytest.fixture
def device():
    return VirtualDLPC900()


@pytest.fixture
def driver(device):
    backend = VirtualBackend(device)
    drv = DLPC900Driver(backend=backend, timeout_ms=10, retries=2).connect()
    yield drv
    drv.close()


def _frames(n, seed=0):
    rng = np.random.default_rng(seed)
    return np.kron(rng.random((n, 27, 48)) > 0.5, np.ones((40, 40))).astype(bool)  # (n, 1080, 1920)


def test_connect_detaches_claims_and_releases(device):
    backend = VirtualBackend(device)
    drv = DLPC900Driver(backend=backend).connect()
    assert not backend.kernel_driver_active and backend.claimed
    assert drv.firmware_version() == "6.6.0"
    drv.close()
    assert backend.kernel_driver_active and not backend.claimed  # the kernel HID driver is given back


def test_found_through_usb_core_find(device):
    found = usb.core.find(idVendor=0x0451, idProduct=0xC900, backend=VirtualBackend(device))
    assert found is not None and found.idProduct == 0xC900


def test_nothing_found_is_a_clear_error(device):
    device.unplug()
    with pytest.raises(DeviceNotFound, match="no DLPC900"):
        DLPC900Driver(backend=VirtualBackend(device)).connect()


def test_sequence_on_the_mirrors_equals_the_masks(driver, device):
    frames = _frames(30)
    report = driver.upload_sequence(frames, exposure_us=500, dark_time_us=100)
    assert report.n_images == 2 and report.n_patterns == 30
    assert not driver.main_status()["running"]  # left stopped after an upload
    driver.start()
    assert driver.main_status()["running"]
    shown = device.displayed_sequence()
    assert len(shown) == 30 and all(np.array_equal(a, b) for a, b in zip(shown, frames))
    assert all(device.lut[k].exposure_us == 500 and device.lut[k].dark_time_us == 100 for k in range(30))


def test_exposure_must_be_integer_microseconds(driver):
    with pytest.raises(TypeError, match="microseconds"):
        driver.upload_sequence(_frames(1), exposure_us=0.5)


def test_device_rejects_too_short_exposure(driver, device):
    with pytest.raises(DeviceError, match="invalid command parameter") as info:
        driver.upload_sequence(_frames(2), exposure_us=50)
    assert info.value.code == 6
    assert not device.running


def test_pattern_memory_full(driver):
    with pytest.raises(ValueError, match="400"):
        driver.upload_sequence(np.zeros((401, 1080, 1920), bool), exposure_us=500)


def test_dropped_and_late_replies_are_retried_and_skipped(driver, device):
    device.drop_replies = 1
    assert driver.hardware_status() == 1  # the first try times out, the retry is answered
    device.late_replies = 1
    driver.stop()
    assert driver.main_status()["running"] is False  # the stale reply of stop() was skipped by sequence


def test_timeout_after_bounded_retries(driver, device):
    device.drop_replies = 10
    with pytest.raises(TimeoutError, match="after 3 tries"):
        driver.hardware_status()


def test_unplug_mid_upload_then_reconnect(device, tmp_path):
    backend = VirtualBackend(device)
    drv = DLPC900Driver(backend=backend, timeout_ms=10).connect()
    frames = _frames(3)
    device.unplug_after_reports = device.reports_received + 30
    with pytest.raises(DeviceDisconnected, match="disconnected"):
        drv.upload_sequence(frames, exposure_us=500, keep_dir=tmp_path / "frames")
    assert not drv.connected
    assert len(list((tmp_path / "frames").glob("frame_*.png"))) == 3  # the masks are kept on disk
    device.replug()
    drv.connect()
    drv.upload_sequence(frames, exposure_us=500)
    drv.start()
    assert len(device.displayed_sequence()) == 3
    drv.close()


def test_mode_change_needs_a_stop_first(driver, device):
    driver.upload_sequence(_frames(1), exposure_us=500)
    driver.start()
    driver.set_display_mode("pattern on the fly")  # the driver stops first; the firmware would refuse
    assert not device.running
    with pytest.raises(ValueError, match="mode"):
        driver.set_display_mode("cinema")


def test_wrong_frame_shape(driver):
    with pytest.raises(ValueError, match="1080, 1920"):
        driver.upload_sequence(np.zeros((2, 768, 1024), bool), exposure_us=500)
