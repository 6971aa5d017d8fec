"""The real driver over real pyusb calls, against the virtual DLPC900 built from TI's guide (DLPU018)."""

import numpy as np
import pytest
import usb.core

from napari_vlfe.device import (
    DeviceDisconnected,
    DeviceError,
    DeviceNotFound,
    DeviceStalled,
    DLPC900Driver,
    PatternMemoryFull,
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


# -- issue 32: limits per bit depth, errors of the link, a library of sequences, several controllers ---

# TI's DLP SDK, LCr6500::Pattern::Exposure::MININUM (preloaded patterns, external trigger), bit depths 2-8;
# 1 bit: DLPU018's block-load minimum. Written here from the sources, not read from the project.
SDK_MINIMUM_US = {1: 105, 2: 320, 3: 420, 4: 840, 5: 1230, 6: 1506, 7: 2016, 8: 4065}


@pytest.mark.parametrize("bits", range(1, 9))
def test_each_bit_depth_has_its_minimum_exposure_refused_before_traffic(driver, device, bits):
    device.flash_images = {0: p.pack_patterns(_frames(8))}
    minimum = SDK_MINIMUM_US[bits]
    sent = driver.reports_sent
    source = "DLPU018 block-load minimum" if bits == 1 else "TI DLP SDK"
    with pytest.raises(ValueError, match=rf"\[{minimum}, .*{bits}-bit patterns on the DLP6500 \({source}"):
        driver.run_prestored([(0, 0)], exposure_us=minimum - 1, bit_depths=bits)
    assert driver.reports_sent == sent  # refused before the first USB write
    driver.run_prestored([(0, 0)], exposure_us=minimum, bit_depths=bits)
    assert device.running and device.lut_entries()[0].bit_depth == bits
    # the controller's side refuses the same on its own (error 14), whatever the host checked
    driver.stop()
    entry = p.PatternEntry(index=0, exposure_us=minimum - 1, dark_time_us=0, image_index=0, bit_position=0,
                           bit_depth=bits)
    with pytest.raises(DeviceError, match="error 14"):
        driver.transact(p.DLPC900.pattern_entry, entry.encode())


def test_trigger_and_idle_settings_with_their_limits(driver, device):
    sent = driver.reports_sent
    for kwargs in (dict(rising_delay_us=-21), dict(falling_delay_us=20_001), dict(rising_delay_us=0.5)):
        with pytest.raises(ValueError, match=r"\[-20, 20000\]"):
            driver.set_trigger_out(1, **kwargs)
    with pytest.raises(ValueError, match="TRIG_OUT_1"):
        driver.set_trigger_out(3)
    assert driver.reports_sent == sent
    driver.set_trigger_out(1, inverted=True, rising_delay_us=-20, falling_delay_us=20_000)
    driver.set_trigger_out(2, rising_delay_us=15)
    driver.set_trigger_in2(falling_edge_starts=True)
    assert device.trigger_out1 == (1, -20, 20_000) and device.trigger_out2[:2] == (0, 15)
    assert device.trigger_in2 == 1
    driver.set_idle(True)
    assert device.idle and not device.running
    driver.set_idle(False)
    assert not device.idle


def test_two_stored_sequences_switch_without_reuploading(driver, device):
    """A: three binary masks; B: two grey masks of four bit planes each, one external trigger per mask.
    Switching between them, and re-ordering A, sends LUT definitions only: no image load message,
    a handful of reports against thousands for the upload."""
    from napari_vlfe.device.frames import bitplane_exposures_us, grey_sequence_timing

    a = _frames(3, seed=11)
    rng = np.random.default_rng(5)
    greys = [np.kron(rng.integers(0, 16, (27, 48)), np.ones((40, 40), np.int64)) for _ in range(2)]
    planes = np.concatenate([np.stack([(g >> b) & 1 for b in range(4)]).astype(bool) for g in greys])
    exposures, darks, waits = [], [], []
    for _ in greys:
        e, d, w = grey_sequence_timing(bitplane_exposures_us(15 * 300, 4), 500, True)
        exposures += e
        darks += d
        waits += w
    upload_a = driver.upload_sequence(a, exposure_us=1000, name="A")
    upload_b = driver.upload_sequence(planes, exposure_us=exposures, dark_time_us=darks, wait_for_trigger=waits,
                                      name="B")
    assert sorted(driver.library) == ["A", "B"] and set(driver.library["A"].images).isdisjoint(driver.library["B"].images)
    c = p.DLPC900
    device.log.clear()
    sent = driver.select_sequence("A")
    driver.start()
    assert all(np.array_equal(x, y) for x, y in zip(device.displayed_sequence(), a))
    assert sent == 1 + 1 + 3 + 1 and sent < upload_a.reports_sent / 10  # stop, mode, 3 definitions, configuration
    assert c.image_load_init not in _commands(device) and c.image_load not in _commands(device)
    device.log.clear()
    driver.select_sequence("A", order=[2, 0, 1])
    driver.start()
    assert [np.array_equal(x, a[k]) for x, k in zip(device.displayed_sequence(), [2, 0, 1])] == [True] * 3
    device.log.clear()
    sent = driver.select_sequence("B")
    assert c.image_load_init not in _commands(device) and c.image_load not in _commands(device)
    assert sent == 1 + 1 + 8 + 1 and sent < upload_b.reports_sent / 10
    lut = device.lut_entries()
    assert [e.wait_for_trigger for e in lut] == [True, False, False, False] * 2
    assert [e.dark_time_us for e in lut] == [0, 0, 0, 500] * 2
    driver.start()
    # a camera-triggered grey mask takes one trigger: the mirrors show its grey (level / 15) until the next
    for step in range(4):
        np.testing.assert_allclose(device.showing(), greys[step % 2] / 15.0, atol=2 / 4500)
        device.trigger_in()
    # the same frames shown again are recognised: LUT only
    driver.stop()
    report = driver.show_frames(a, exposure_us=1000)
    again = driver.show_frames(a, exposure_us=1000)
    assert not report.reused and again.reused and again.n_images == 0 and again.reports_sent < 10


def test_a_full_pattern_memory_forgets_the_least_recently_shown(driver, device):
    names = [f"s{k}" for k in range(driver.dmd.max_images)]
    for k, name in enumerate(names):  # one 24-bit image each: the memory is full
        driver.upload_sequence(_frames(1, seed=k), exposure_us=500, name=name)
    with pytest.raises(PatternMemoryFull, match="do not fit the pattern memory"):
        driver.upload_sequence(_frames(1, seed=99), exposure_us=500, name="new")
    driver.select_sequence("s0")  # shown again: now the most recent
    driver.show_frames(_frames(1, seed=99), exposure_us=500, name="new")
    assert "s1" not in driver.library and "s0" in driver.library and "new" in driver.library
    driver.start()
    assert np.array_equal(device.displayed_sequence()[0], _frames(1, seed=99)[0])


def test_two_controllers_the_one_named_by_serial_number():
    from napari_vlfe.device import list_controllers

    first = VirtualDLPC900(serial_number="LCR6500-A")
    second = VirtualDLPC900(dmd=p.DMD_MODELS[2], serial_number="LCR9000-B")
    backend = VirtualBackend(first, second)
    listed = list_controllers(backend)  # read through pyusb's own string-descriptor requests
    assert [x["serial_number"] for x in listed] == ["LCR6500-A", "LCR9000-B"]
    with pytest.raises(DeviceError, match="2 .* attached .*'LCR6500-A', 'LCR9000-B'.*serial_number="):
        DLPC900Driver(backend=backend).connect()
    with pytest.raises(DeviceNotFound, match="'LCR0000'"):
        DLPC900Driver(backend=backend, serial_number="LCR0000").connect()
    with DLPC900Driver(backend=backend, serial_number="LCR9000-B", timeout_ms=10) as drv:
        assert drv.dmd.name == "DLP9000" and second.claimed and not first.claimed
        drv.upload_sequence(_frames(2, shape=(1600, 2560)), exposure_us=500)
    assert first.messages_received == 0 and second.messages_received > 0
    assert backend.open_handles == 0


def test_malformed_short_and_long_replies_are_device_errors(driver, device):
    device.reply_fault_at[device.messages_received] = "short"
    with pytest.raises(DeviceError, match="shorter than its 4-byte header"):
        driver.main_status()
    device.reply_fault_at[device.messages_received] = "too long"
    with pytest.raises(DeviceError, match="more than the controller's 512-byte buffer"):
        driver.main_status()
    device._replies.clear()  # what the faulty replies left behind
    device.reply_fault_at[device.messages_received] = "spurious error"
    with pytest.raises(DeviceError, match="error bit set but the controller's error code reads 0") as caught:
        driver.stop()
    assert caught.value.code == 0
    assert driver.main_status()["running"] is False  # the link works on


def test_a_reply_longer_than_one_report_is_read_whole():
    tag = "firmware tag " * 9  # 117 bytes + type + NUL: the reply spans three 64-byte reports
    device = VirtualDLPC900(firmware_tag=tag)
    with DLPC900Driver(backend=VirtualBackend(device), timeout_ms=10) as drv:
        assert drv.firmware_tag() == tag
        assert drv.main_status()["running"] is False  # the continuation reports were all consumed


def test_an_out_report_that_times_out_mid_message_is_sent_again(driver, device):
    """A report of an image chunk (8 reports a message) not taken: the driver sends it again and
    the rest after it, so the controller never reads the next message as the rest of this one."""
    frames = _frames(2, seed=4)
    device.out_timeout_mid_message = {"command": p.DLPC900.image_load, "report": 3, "times": 2}
    before = device.messages_received
    driver.upload_sequence(frames, exposure_us=500)
    assert driver.resyncs == 2 and device.out_timeout_mid_message["times"] == 0
    # every message the driver sent arrived whole (none swallowed into another): one log line each
    assert device.messages_received - before == len(device.log) - before
    driver.start()
    assert all(np.array_equal(x, y) for x, y in zip(device.displayed_sequence(), frames))


def test_a_controller_that_stops_taking_reports_mid_message_is_a_clear_error(driver, device):
    device.out_timeout_mid_message = {"command": p.DLPC900.image_load, "report": 3, "times": driver.retries + 1}
    with pytest.raises(DeviceError, match=r"stopped taking reports after 3 of 8 of a message"):
        driver.upload_sequence(_frames(1), exposure_us=500)


def test_a_stall_is_cleared_and_a_lasting_one_is_not_an_unplug(driver, device):
    start = device.write_attempts
    device.stall_out_at = {start + 5}
    driver.upload_sequence(_frames(1, seed=2), exposure_us=500)
    driver.start()
    assert np.array_equal(device.displayed_sequence()[0], _frames(1, seed=2)[0])
    device.stall_for_ever = True
    device.stall_out_at = {device.write_attempts}
    with pytest.raises(DeviceStalled, match="stalls and a clear-halt did not lift it") as caught:
        driver.stop()
    assert not isinstance(caught.value, DeviceDisconnected)
    assert driver.connected  # plugged in: the driver keeps the device


def test_image_chunks_without_replies_are_confirmed_per_image(device):
    with DLPC900Driver(backend=VirtualBackend(device), timeout_ms=10, chunk_replies=False) as drv:
        frames = _frames(30, seed=8)
        drv.upload_sequence(frames, exposure_us=500)
        flags = [f for command, f, _ in device.log if command == p.DLPC900.image_load]
        assert flags and all(not f & p.FLAG_REPLY for f in flags)  # as TI's SDK and mcSIM send them
        drv.start()
        assert all(np.array_equal(x, y) for x, y in zip(device.displayed_sequence(), frames))


@pytest.mark.parametrize("variant, byte", [("guide", 0x00), ("ti-sdk", 0x01)])
def test_header_reserved_bytes_follow_the_chosen_source(device, variant, byte):
    with DLPC900Driver(backend=VirtualBackend(device), timeout_ms=10, header_variant=variant) as drv:
        entries, config, images = drv.plan_sequence(_frames(1), exposure_us=500)
        blob = images[0][0]
        assert blob[24] == byte and blob[29] == byte and blob[26] == 0x01
        drv.upload_sequence(_frames(1), exposure_us=500)
        drv.start()
        assert np.array_equal(device.displayed_sequence()[0], _frames(1)[0])
    with pytest.raises(ValueError, match="header_variant"):
        DLPC900Driver(header_variant="other")
