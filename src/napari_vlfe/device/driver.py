"""pyusb driver for the DLPC900 pattern-on-the-fly mode (DLP LightCrafter 6500 / 9000).

Real pyusb calls throughout: ``usb.core.find``, kernel-driver detach and re-attach, interface
claim, interrupt transfers with timeouts, bounded retries, resource release. libusb comes from
``libusb-package`` so no system library is needed; tests pass a virtual backend instead.
"""

from __future__ import annotations

import errno
import struct
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NewType

import numpy as np
import usb.core
import usb.util

from napari_vlfe.device import protocol as p

__all__ = ["Microseconds", "DeviceError", "DeviceNotFound", "DeviceDisconnected", "DLPC900Driver", "UploadReport"]

Microseconds = NewType("Microseconds", int)


class DeviceError(RuntimeError):
    """The controller answered with its error bit set; ``code`` is its error code."""

    def __init__(self, message: str, code: int | None = None):
        super().__init__(message)
        self.code = code


class DeviceNotFound(DeviceError):
    pass


class DeviceDisconnected(DeviceError):
    pass


@dataclass
class UploadReport:
    n_patterns: int
    n_images: int
    encoded_bytes: int
    reports_sent: int
    seconds: float


def _default_backend():
    import libusb_package

    return libusb_package.get_libusb1_backend()


def _as_microseconds(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be a whole number of microseconds (int), got {type(value).__name__} {value!r}")
    if value < 0:
        raise ValueError(f"{name} must be >= 0 us, got {value}")
    return int(value)


class DLPC900Driver:
    """Connect, configure and run binary pattern sequences on a DLPC900.

    Parameters
    ----------
    backend : usb.backend.IBackend, optional
        Default: libusb 1.0 from ``libusb-package``. Tests pass
        :class:`~napari_vlfe.device.virtual.VirtualBackend`.
    timeout_ms : int
        Per interrupt transfer.
    retries : int
        How often a command whose reply does not come is sent again.
    """

    def __init__(self, backend=None, commands: p.CommandSet = p.DLPC900, timeout_ms: int = 500, retries: int = 3):
        self.commands = commands
        self.backend = backend
        self.timeout_ms = int(timeout_ms)
        self.retries = int(retries)
        self.device = None
        self._detached = False
        self._sequence = 0
        self.reports_sent = 0

    # -- connection ------------------------------------------------------------------------------
    @property
    def connected(self) -> bool:
        return self.device is not None

    def connect(self) -> DLPC900Driver:
        backend = self.backend if self.backend is not None else _default_backend()
        c = self.commands
        device = usb.core.find(idVendor=c.vendor_id, idProduct=c.product_id, backend=backend)
        if device is None:
            raise DeviceNotFound(
                f"no {c.name} found on USB (vendor {c.vendor_id:04x}, product {c.product_id:04x}): is it plugged in "
                "and powered, and may this user access it (udev rule)?"
            )
        try:
            if device.is_kernel_driver_active(0):
                device.detach_kernel_driver(0)
                self._detached = True
            device.set_configuration()
            usb.util.claim_interface(device, 0)
        except usb.core.USBError as exc:
            usb.util.dispose_resources(device)
            raise DeviceError(f"cannot claim the {c.name}'s USB interface: {exc}") from exc
        self.device = device
        self._sequence = 0
        return self

    def close(self) -> None:
        """Release the interface, give the kernel driver back, free pyusb's resources."""
        device, self.device = self.device, None
        if device is None:
            return
        try:
            usb.util.release_interface(device, 0)
            if self._detached:
                device.attach_kernel_driver(0)
        except usb.core.USBError:
            pass  # an unplugged device cannot be released; its resources are freed below
        finally:
            self._detached = False
            usb.util.dispose_resources(device)

    def __enter__(self):
        return self.connect() if not self.connected else self

    def __exit__(self, *exc):
        self.close()

    # -- transport -------------------------------------------------------------------------------
    def _next_sequence(self) -> int:
        self._sequence = (self._sequence + 1) % 256
        return self._sequence

    def _write(self, message: bytes) -> None:
        for report in p.split_reports(message):
            self.device.write(0x01, report, self.timeout_ms)
            self.reports_sent += 1

    def _lost(self, exc: usb.core.USBError) -> bool:
        return getattr(exc, "errno", None) in (errno.ENODEV, errno.EPIPE) or getattr(exc, "backend_error_code", None) == -4

    def transact(self, command: int, data: bytes = b"", *, read: bool = False) -> bytes:
        """Send one command and wait for its reply (matched by sequence byte; stale replies skipped).

        Raises DeviceError (error bit; the device's error code is read and named), DeviceDisconnected
        (unplugged) or TimeoutError (no reply after the retries).
        """
        if self.device is None:
            raise DeviceDisconnected("not connected: call connect() first")
        for attempt in range(self.retries + 1):
            sequence = self._next_sequence()
            message = p.build_message(command, data, read=read, reply=True, sequence=sequence)
            try:
                self._write(message)
                while True:
                    report = bytes(self.device.read(0x81, p.REPORT_SIZE, self.timeout_ms))
                    flags, seq, length = p.parse_reply_header(report)
                    if seq != sequence:
                        continue  # a late reply to an earlier (retried) command
                    payload = report[4:4 + length]
                    if flags & p.FLAG_ERROR:
                        code = self.error_code() if command != self.commands.error_code else None
                        from napari_vlfe.device.virtual import ERROR_CODES

                        raise DeviceError(f"command {command:#06x} failed: error {code} "
                                          f"({ERROR_CODES.get(code, 'unknown')})", code)
                    return payload
            except usb.core.USBTimeoutError:
                if attempt == self.retries:
                    raise TimeoutError(f"no reply to command {command:#06x} after {self.retries + 1} tries "
                                       f"of {self.timeout_ms} ms") from None
            except usb.core.USBError as exc:
                if self._lost(exc):
                    self.close()
                    raise DeviceDisconnected(f"the {self.commands.name} was disconnected: {exc}") from exc
                raise DeviceError(f"USB error on command {command:#06x}: {exc}") from exc
        raise AssertionError("unreachable")

    # -- commands --------------------------------------------------------------------------------
    def error_code(self) -> int:
        return self.transact(self.commands.error_code, read=True)[0]

    def firmware_version(self) -> str:
        data = self.transact(self.commands.firmware_version, read=True)
        app = struct.unpack_from("<I", data)[0]
        return f"{app >> 24}.{(app >> 16) & 0xFF}.{app & 0xFFFF}"

    def hardware_status(self) -> int:
        return self.transact(self.commands.hardware_status, read=True)[0]

    def main_status(self) -> dict:
        bits = self.transact(self.commands.main_status, read=True)[0]
        return {"running": bool(bits & 0x08), "pattern mode": bool(bits & 0x04), "raw": bits}

    def set_display_mode(self, mode: str) -> None:
        if mode not in p.DISPLAY_MODES:
            raise ValueError(f"mode must be one of {sorted(p.DISPLAY_MODES)}, got {mode!r}")
        self.stop()  # the firmware refuses a mode change while a sequence runs
        self.transact(self.commands.display_mode, bytes([p.DISPLAY_MODES[mode]]))

    def start(self) -> None:
        self.transact(self.commands.pattern_start_stop, bytes([p.START_STOP["start"]]))

    def pause(self) -> None:
        self.transact(self.commands.pattern_start_stop, bytes([p.START_STOP["pause"]]))

    def stop(self) -> None:
        self.transact(self.commands.pattern_start_stop, bytes([p.START_STOP["stop"]]))

    def set_trigger_in(self, delay_us: Microseconds = 0, falling_edge: bool = False) -> None:
        delay = _as_microseconds("delay_us", delay_us)
        self.transact(self.commands.trigger_in1, struct.pack("<HB", delay, int(falling_edge)))

    def upload_sequence(
        self,
        frames: Sequence[np.ndarray] | np.ndarray,
        exposure_us: Microseconds,
        dark_time_us: Microseconds = 0,
        *,
        wait_for_trigger: bool = False,
        repeat: int = 0,
        keep_dir: str | Path | None = None,
        progress: Callable[[int, int, str], None] | None = None,
    ) -> UploadReport:
        """Upload binary frames (N, H, W) as a pattern-on-the-fly sequence; the device is left stopped.

        The frames are written to ``keep_dir`` (PNG, atomically) before anything is sent, so they
        survive a failed upload. Images go last-first and the LUT after them (firmware order); on
        any failure the device is stopped (if still reachable) and the error re-raised.
        ``repeat`` 0 repeats the sequence forever.
        """
        exposure = _as_microseconds("exposure_us", exposure_us)
        dark = _as_microseconds("dark_time_us", dark_time_us)
        frames = np.asarray(frames)
        if frames.ndim == 2:
            frames = frames[None]
        c = self.commands
        if frames.ndim != 3 or frames.shape[1:] != (c.dmd_height, c.dmd_width):
            raise ValueError(f"frames must be (N, {c.dmd_height}, {c.dmd_width}) for the {c.name}, got {frames.shape}")
        if not 1 <= frames.shape[0] <= c.max_binary_patterns:
            raise ValueError(f"between 1 and {c.max_binary_patterns} binary patterns fit the pattern memory, got "
                             f"{frames.shape[0]}")
        if keep_dir is not None:
            from napari_vlfe.device.frames import save_frames

            save_frames(frames, keep_dir)
        start = time.perf_counter()
        sent_before = self.reports_sent
        images = [p.splash_image(p.pack_patterns(frames[k:k + 24])) for k in range(0, frames.shape[0], 24)]
        total_chunks = sum(-(-len(blob) // p.MAX_IMAGE_CHUNK) for blob in images)
        done = 0
        try:
            self.set_display_mode("pattern on the fly")
            for index in reversed(range(len(images))):
                blob = images[index]
                self.transact(c.image_load_init, struct.pack("<HI", index, len(blob)))
                for offset in range(0, len(blob), p.MAX_IMAGE_CHUNK):
                    chunk = blob[offset:offset + p.MAX_IMAGE_CHUNK]
                    self.transact(c.image_load, struct.pack("<H", len(chunk)) + chunk)
                    done += 1
                    if progress is not None:
                        progress(done, total_chunks + 1, "uploading patterns")
            for k in range(frames.shape[0]):
                entry = p.PatternEntry(index=k, exposure_us=exposure, dark_time_us=dark, image_index=k // 24,
                                       bit_position=k % 24, wait_for_trigger=wait_for_trigger)
                self.transact(c.pattern_entry, entry.encode())
            self.transact(c.lut_config, struct.pack("<HI", frames.shape[0], int(repeat)))
        except BaseException:
            if self.connected:
                try:
                    self.stop()
                except (DeviceError, TimeoutError):
                    pass
            raise
        if progress is not None:
            progress(total_chunks + 1, total_chunks + 1, "uploading patterns")
        return UploadReport(frames.shape[0], len(images), sum(map(len, images)), self.reports_sent - sent_before,
                            time.perf_counter() - start)
