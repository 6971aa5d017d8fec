"""pyusb driver for the DLPC900 (DLP LightCrafter 6500 / 9000), in the order TI's guide documents.

Real pyusb calls throughout: ``usb.core.find``, kernel-driver detach and re-attach, interface
claim, interrupt transfers with timeouts, bounded retries, resource release. libusb comes from
``libusb-package`` so no system library is needed; tests pass a virtual backend instead.

A pattern-on-the-fly upload follows DLPU018's example (2.4.4.3, "Image On-The-Fly Pattern Mode"):
stop, display mode 3, one LUT definition (0x1A34) per pattern with its own exposure, the LUT
configuration (0x1A31), then the images last-first, each as an image-load init (0x1A2A) and its
data in messages of at most 504 bytes (0x1A2B); dual-controller DMDs (DLP9000) take the right half
of each image through the secondary controller (0x1A2C, 0x1A2D). Every parameter is checked before
the first USB write. A lost or late reply during an image's data restarts that image's load from
its init, never re-sends a chunk the controller may already hold.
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
        How often a command whose reply does not come is sent again (an image load: restarted).
    """

    def __init__(self, backend=None, commands: p.CommandSet = p.DLPC900, timeout_ms: int = 500, retries: int = 3):
        self.commands = commands
        self.backend = backend
        self.timeout_ms = int(timeout_ms)
        self.retries = int(retries)
        self.device = None
        self.dmd: p.DmdModel | None = None
        self._detached = False
        self._sequence = 0
        self.reports_sent = 0
        self.image_load_restarts = 0
        # what the controller's pattern memory holds, as far as this driver knows: "unknown" (what it
        # held when we connected), "partial" (an upload or a LUT change began and did not finish: a
        # start would play new patterns, old ones and garbage mixed) or "complete"
        self.sequence_state = "unknown"

    # -- connection ------------------------------------------------------------------------------
    @property
    def connected(self) -> bool:
        return self.device is not None

    @property
    def dmd_shape(self) -> tuple[int, int]:
        """(height, width) of the connected DMD, in mirrors."""
        if self.dmd is None:
            raise DeviceDisconnected("not connected: call connect() first")
        return (self.dmd.height, self.dmd.width)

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
        try:
            self.dmd = self._read_dmd_model()
        except BaseException:
            self.close()
            raise
        return self

    def _read_dmd_model(self) -> p.DmdModel:
        # DLPU018 2.1.5: byte 0 of 0x0206 is the DMD type (1 DLP6500, 2 DLP9000)
        code = self.transact(self.commands.firmware_type, read=True)[0]
        model = p.DMD_MODELS.get(code)
        if model is None:
            raise DeviceError(f"the controller reports DMD type {code}, which this driver does not know "
                              f"(it drives {', '.join(m.name for m in p.DMD_MODELS.values())})")
        return model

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

    def transact(self, command: int, data: bytes = b"", *, read: bool = False, retries: int | None = None) -> bytes:
        """Send one command and wait for its reply (matched by sequence byte; stale replies skipped).

        Raises DeviceError (error bit; the device's error code is read and named), DeviceDisconnected
        (unplugged) or TimeoutError (no reply after ``retries`` re-sends, default the driver's).
        """
        if self.device is None:
            raise DeviceDisconnected("not connected: call connect() first")
        retries = self.retries if retries is None else int(retries)
        for attempt in range(retries + 1):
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
                        raise DeviceError(f"{self.commands.name_of(command)} ({command:#06x}) failed: error {code} "
                                          f"({p.ERROR_CODES.get(code, 'not defined')})", code)
                    return payload
            except usb.core.USBTimeoutError:
                if attempt == retries:
                    raise TimeoutError(f"no reply to command {command:#06x} after {retries + 1} tries "
                                       f"of {self.timeout_ms} ms") from None
            except usb.core.USBError as exc:
                if self._lost(exc):
                    self.close()
                    raise DeviceDisconnected(f"the {self.commands.name} was disconnected: {exc}") from exc
                raise DeviceError(f"USB error on command {command:#06x}: {exc}") from exc
        raise AssertionError("unreachable")

    # -- status ----------------------------------------------------------------------------------
    def error_code(self) -> int:
        return self.transact(self.commands.error_code, read=True)[0]

    def firmware_version(self) -> str:
        data = self.transact(self.commands.firmware_version, read=True)
        app = struct.unpack_from("<I", data)[0]
        return f"{app >> 24}.{(app >> 16) & 0xFF}.{app & 0xFFFF}"

    def hardware_status(self) -> dict:
        """DLPU018 2.1.1, bit by bit."""
        bits = self.transact(self.commands.hardware_status, read=True)[0]
        return {name: bool(bits >> bit & 1) for bit, name in p.HARDWARE_STATUS_BITS.items()} | {"raw": bits}

    def main_status(self) -> dict:
        """DLPU018 2.1.3, bit by bit; ``running`` is bit 1, the sequencer-running flag."""
        bits = self.transact(self.commands.main_status, read=True)[0]
        status = {name: bool(bits >> bit & 1) for bit, name in p.MAIN_STATUS_BITS.items()}
        return status | {"running": status["sequencer running"], "raw": bits}

    # -- modes and sequencing --------------------------------------------------------------------
    def set_display_mode(self, mode: str) -> None:
        if mode not in p.DISPLAY_MODES:
            raise ValueError(f"mode must be one of {sorted(p.DISPLAY_MODES)}, got {mode!r}")
        self.stop()  # DLPU018 2.4.1: stop the current pattern sequence before changing the mode
        self.transact(self.commands.display_mode, bytes([p.DISPLAY_MODES[mode]]))

    def start(self) -> None:
        """Start the pattern sequence loaded last.

        Raises
        ------
        DeviceError
            After an upload (or a pre-stored LUT) that failed part-way, until a complete one: the
            controller would play the patterns of both mixed with half-written ones.
        """
        if self.sequence_state == "partial":
            raise DeviceError("the last pattern upload did not complete, so the controller holds a mix of new and "
                              "old patterns: upload the sequence again before starting it")
        self.transact(self.commands.pattern_start_stop, bytes([p.START_STOP["start"]]))

    def pause(self) -> None:
        self.transact(self.commands.pattern_start_stop, bytes([p.START_STOP["pause"]]))

    def stop(self) -> None:
        self.transact(self.commands.pattern_start_stop, bytes([p.START_STOP["stop"]]))

    def set_trigger_in(self, delay_us: Microseconds = 105, falling_edge: bool = False) -> None:
        """Trigger-in 1 delay (DLPU018 2.4.3.1: reset value 105 us; at least the DMD's block-load minimum)."""
        delay = _as_microseconds("delay_us", delay_us)
        minimum = self.dmd.min_exposure_us if self.dmd is not None else 105
        if not minimum <= delay <= 0xFFFF:
            raise ValueError(f"delay_us must be in [{minimum}, 65535] us for this DMD (DLPU018 2.4.3.1), got {delay}")
        self.stop()
        self.transact(self.commands.trigger_in1, struct.pack("<HB", delay, int(bool(falling_edge))))

    def plan_sequence(self, frames, exposure_us, dark_time_us=0, *, wait_for_trigger: bool = False,
                      repeats: int | None = None) -> tuple[list[p.PatternEntry], p.LutConfiguration, list[list[bytes]]]:
        """Check every parameter and encode everything an upload sends, before any USB traffic.

        Returns the LUT definitions, the LUT configuration and, per 24-bit image, one header + ERLE
        blob per controller. Raises ValueError (naming the parameter) or TypeError.
        """
        if self.dmd is None:
            raise DeviceDisconnected("not connected: call connect() first")
        dmd = self.dmd
        frames = np.asarray(frames)
        if frames.ndim == 2:
            frames = frames[None]
        if frames.ndim != 3 or frames.shape[1:] != (dmd.height, dmd.width):
            raise ValueError(f"frames must be (N, {dmd.height}, {dmd.width}) for the {dmd.name}, got {frames.shape}")
        n = frames.shape[0]
        if not 1 <= n <= dmd.max_lut_entries:
            raise ValueError(f"between 1 and {dmd.max_lut_entries} binary patterns fit the pattern memory "
                             f"(DLPU018 2.4.4.3.4), got {n}")
        exposures, darks = _timings(exposure_us, dark_time_us, n, dmd)
        entries = [p.PatternEntry(index=k, exposure_us=exposures[k], dark_time_us=darks[k], image_index=k // 24,
                                  bit_position=k % 24, wait_for_trigger=bool(wait_for_trigger)) for k in range(n)]
        config = p.LutConfiguration.repeating(n, repeats)
        images = []
        for first in range(0, n, 24):
            packed = p.pack_patterns(frames[first:first + 24])
            halves = np.split(packed, dmd.controllers, axis=1)  # left half to the primary (2.4.4.4.2)
            images.append([p.splash_image(np.ascontiguousarray(half)) for half in halves])
        return entries, config, images

    def upload_sequence(
        self,
        frames: Sequence[np.ndarray] | np.ndarray,
        exposure_us,
        dark_time_us=0,
        *,
        wait_for_trigger: bool = False,
        repeats: int | None = None,
        keep_dir: str | Path | None = None,
        progress: Callable[[int, int, str], None] | None = None,
    ) -> UploadReport:
        """Upload binary frames (N, H, W) as a pattern-on-the-fly sequence; the device is left stopped.

        ``exposure_us`` and ``dark_time_us``: integer microseconds, one for all patterns or one per
        pattern (binary-weighted bit planes carry their own). ``repeats``: times through the
        sequence, None for ever. The frames are written to ``keep_dir`` (PNG, atomically) before
        anything is sent, so they survive a failed upload; on any failure the device is stopped (if
        still reachable) and the error re-raised.
        """
        entries, config, images = self.plan_sequence(frames, exposure_us, dark_time_us,
                                                     wait_for_trigger=wait_for_trigger, repeats=repeats)
        if keep_dir is not None:
            from napari_vlfe.device.frames import save_frames

            save_frames(np.asarray(frames).reshape(-1, *self.dmd_shape), keep_dir,
                        exposures_us=[e.exposure_us for e in entries])
        c = self.commands
        start = time.perf_counter()
        sent_before = self.reports_sent
        total_chunks = sum(-(-len(blob) // p.MAX_IMAGE_CHUNK) for parts in images for blob in parts)
        counter = {"done": 0}

        def chunk_done():
            counter["done"] += 1
            if progress is not None:
                progress(counter["done"], total_chunks + 1, "uploading patterns")

        self.sequence_state = "partial"  # until the last chunk's reply
        try:
            self.set_display_mode("pattern on the fly")
            for entry in entries:
                self.transact(c.pattern_entry, entry.encode())
            self.transact(c.lut_config, config.encode())
            for index in reversed(range(len(images))):  # last image first, as in DLPU018's example
                for controller, blob in enumerate(images[index]):
                    self._load_image(controller, index, blob, chunk_done)
        except BaseException:
            if self.connected:
                try:
                    self.stop()
                except (DeviceError, TimeoutError):
                    pass
            raise
        self.sequence_state = "complete"
        if progress is not None:
            progress(total_chunks + 1, total_chunks + 1, "uploading patterns")
        return UploadReport(len(entries), len(images), sum(len(b) for parts in images for b in parts),
                            self.reports_sent - sent_before, time.perf_counter() - start)

    def _load_image(self, controller: int, index: int, blob: bytes, chunk_done: Callable[[], None]) -> None:
        """0x1A2A then 0x1A2B chunks (or 0x1A2C / 0x1A2D for the secondary controller).

        A chunk is never sent twice: its reply may be lost after the controller stored it, and a
        second copy would overflow the announced size. A missing reply restarts the whole image
        from its init instead, at most ``retries`` times."""
        c = self.commands
        init, load = ((c.image_load_init, c.image_load) if controller == 0
                      else (c.image_load_init_secondary, c.image_load_secondary))
        for attempt in range(self.retries + 1):
            try:
                self.transact(init, struct.pack("<HI", index, len(blob)))
                for offset in range(0, len(blob), p.MAX_IMAGE_CHUNK):
                    chunk = blob[offset:offset + p.MAX_IMAGE_CHUNK]
                    self.transact(load, struct.pack("<H", len(chunk)) + chunk, retries=0)
                    chunk_done()
                return
            except TimeoutError:
                if attempt == self.retries:
                    raise
                self.image_load_restarts += 1

    def run_prestored(self, images_and_bits: Sequence[tuple[int, int]], exposure_us, dark_time_us=0, *,
                      wait_for_trigger: bool = False, repeats: int | None = None) -> None:
        """Pre-stored pattern mode (DLPU018 2.4.4.3, "Pre-Stored Pattern Mode" example): patterns
        from images in the controller's flash, given as (image index, bit position); mode 1, the LUT
        definitions, the LUT configuration, then start."""
        if self.dmd is None:
            raise DeviceDisconnected("not connected: call connect() first")
        n = len(images_and_bits)
        if not 1 <= n <= self.dmd.max_lut_entries:
            raise ValueError(f"between 1 and {self.dmd.max_lut_entries} patterns, got {n}")
        exposures, darks = _timings(exposure_us, dark_time_us, n, self.dmd)
        entries = [p.PatternEntry(index=k, exposure_us=exposures[k], dark_time_us=darks[k], image_index=int(image),
                                  bit_position=int(bit), wait_for_trigger=bool(wait_for_trigger))
                   for k, (image, bit) in enumerate(images_and_bits)]
        config = p.LutConfiguration.repeating(n, repeats)
        c = self.commands
        self.sequence_state = "partial"
        self.set_display_mode("pre-stored")
        for entry in entries:
            self.transact(c.pattern_entry, entry.encode())
        self.transact(c.lut_config, config.encode())
        self.sequence_state = "complete"
        self.start()


def _per_pattern(name: str, value, n: int) -> list[int]:
    """One integer of microseconds per pattern from a scalar or a sequence of length n."""
    values = list(value) if isinstance(value, (list, tuple, np.ndarray)) else [value] * n
    if len(values) != n:
        raise ValueError(f"{name} must be one value or one per pattern ({n}), got {len(values)}")
    return [_as_microseconds(name, v) for v in values]


def _timings(exposure_us, dark_time_us, n: int, dmd: p.DmdModel) -> tuple[list[int], list[int]]:
    """Per-pattern exposures and dark times, checked against the LUT definition's ranges (DLPU018
    2.4.4.3.5: 24-bit fields; 1-bit exposures at least the DMD's block-load minimum)."""
    exposures = _per_pattern("exposure_us", exposure_us, n)
    darks = _per_pattern("dark_time_us", dark_time_us, n)
    for k, (exposure, dark) in enumerate(zip(exposures, darks)):
        if not dmd.min_exposure_us <= exposure <= 0xFFFFFF:
            raise ValueError(f"exposure_us of pattern {k} must be in [{dmd.min_exposure_us}, {0xFFFFFF}] us for "
                             f"1-bit patterns on the {dmd.name} (DLPU018 2.4.4.3.5), got {exposure}")
        if dark > 0xFFFFFF:
            raise ValueError(f"dark_time_us of pattern {k} must be at most {0xFFFFFF} us, got {dark}")
    return exposures, darks
