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
its init, never re-sends a chunk the controller may already hold. A message cut off part-way (an OUT
report that timed out) is finished before anything else is sent, so the controller's receive buffer
never swallows the next message as the rest of the last one.

Images uploaded under a name stay in the controller's pattern memory: :meth:`DLPC900Driver.select_sequence`
switches to them (or re-orders them) with LUT definitions alone, a few reports instead of an upload.
"""

from __future__ import annotations

import errno
import hashlib
import struct
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NewType

import numpy as np
import usb.core
import usb.util

from napari_vlfe.device import protocol as p

__all__ = ["Microseconds", "DeviceError", "DeviceNotFound", "DeviceDisconnected", "DeviceStalled", "DLPC900Driver",
           "UploadReport", "StoredSequence", "PatternMemoryFull", "list_controllers"]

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


class DeviceStalled(DeviceError):
    """An endpoint answered with a stall (EPIPE) that a clear-halt did not lift: the controller is
    plugged in but refuses the transfer (a firmware fault, a power problem); it is not unplugged."""


class PatternMemoryFull(ValueError):
    """The images of an upload do not fit beside the sequences the controller already holds."""


@dataclass
class StoredSequence:
    """Patterns kept in the controller's pattern memory under a name, with their default timing."""

    name: str
    slots: list[tuple[int, int]]  # (image index, bit position) of each pattern
    exposures_us: list[int]
    dark_times_us: list[int]
    waits: list[bool]
    repeats: int | None = None
    digest: str = ""  # of the frames, to recognise the same patterns uploaded again

    @property
    def images(self) -> list[int]:
        return sorted({image for image, _ in self.slots})


@dataclass
class UploadReport:
    n_patterns: int
    n_images: int
    encoded_bytes: int
    reports_sent: int
    seconds: float
    reused: bool = False  # the patterns were in the pattern memory already: only the LUT was sent


def frames_digest(frames: np.ndarray) -> str:
    """A digest of binary frames (N, H, W): the same patterns give the same digest."""
    frames = np.asarray(frames)
    packed = np.packbits(frames.astype(bool), axis=-1)
    return hashlib.blake2b(packed.tobytes() + repr(frames.shape).encode(), digest_size=16).hexdigest()


def _default_backend():
    import libusb_package

    return libusb_package.get_libusb1_backend()


def _serial_number(device) -> str | None:
    """The USB serial number string of a device, None where it has none or it cannot be read."""
    try:
        if not device.iSerialNumber:
            return None
        return usb.util.get_string(device, device.iSerialNumber)
    except (usb.core.USBError, ValueError, NotImplementedError):
        return None


def list_controllers(backend=None, commands: p.CommandSet = p.DLPC900) -> list[dict]:
    """The DLPC900 controllers on USB: bus, address and serial number of each (nothing is claimed)."""
    backend = backend if backend is not None else _default_backend()
    found = usb.core.find(find_all=True, idVendor=commands.vendor_id, idProduct=commands.product_id, backend=backend)
    listed = []
    for device in found or []:
        listed.append({"bus": device.bus, "address": device.address, "serial_number": _serial_number(device)})
        usb.util.dispose_resources(device)
    return listed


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
    serial_number : str, optional
        With several controllers attached, the one whose USB serial number this is (see
        :func:`list_controllers`); without it, the only one (several and none named is an error).
    header_variant : "guide" or "ti-sdk"
        The pattern image header's reserved bytes 24 and 29: 0x00 as DLPU018's Table 2-109 shows
        them, or 0x01 as TI's SDK and GUI write them (``docs/dmd_protocol.md``).
    chunk_replies : bool
        Ask for a reply to every image data message (0x1A2B/0x1A2D), as Pycrafter6500 does: a lost
        reply is seen at its chunk and restarts the image. Off, as TI's SDK and mcSIM send them,
        each image is confirmed once by reading the error code after its last chunk (fewer round
        trips; a refused chunk is still caught, at the image's end).
    """

    def __init__(self, backend=None, commands: p.CommandSet = p.DLPC900, timeout_ms: int = 500, retries: int = 3,
                 *, serial_number: str | None = None, header_variant: str = "guide", chunk_replies: bool = True):
        if header_variant not in p.HEADER_VARIANTS:
            raise ValueError(f"header_variant must be one of {sorted(p.HEADER_VARIANTS)}, got {header_variant!r}")
        self.commands = commands
        self.backend = backend
        self.timeout_ms = int(timeout_ms)
        self.retries = int(retries)
        self.serial_number = None if serial_number is None else str(serial_number)
        self.header_variant = header_variant
        self.chunk_replies = bool(chunk_replies)
        self.device: Any = None  # a pyusb Device while connected
        self.dmd: p.DmdModel | None = None
        self._detached = False
        self._sequence = 0
        self.reports_sent = 0
        self.image_load_restarts = 0
        # what the controller's pattern memory holds, as far as this driver knows: "unknown" (what it
        # held when we connected), "partial" (an upload or a LUT change began and did not finish: a
        # start would play new patterns, old ones and garbage mixed) or "complete"
        self.sequence_state = "unknown"
        self.library: dict[str, StoredSequence] = {}  # named sequences whose images the controller holds
        self.selected: str | None = None  # the stored sequence the LUT plays, None for an unnamed upload
        self.resyncs = 0  # partial messages completed after an OUT timeout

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
        found = list(usb.core.find(find_all=True, idVendor=c.vendor_id, idProduct=c.product_id, backend=backend) or [])
        if not found:
            raise DeviceNotFound(
                f"no {c.name} found on USB (vendor {c.vendor_id:04x}, product {c.product_id:04x}): is it plugged in "
                "and powered, and may this user access it (udev rule)?"
            )
        # string descriptors are read only where a choice is to be made
        serials: list[str | None] = ([_serial_number(d) for d in found] if self.serial_number is not None
                                     or len(found) > 1 else [None])
        if self.serial_number is not None:
            if self.serial_number not in serials:
                for other in found:
                    usb.util.dispose_resources(other)
                raise DeviceNotFound(f"no {c.name} with serial number {self.serial_number!r} on USB; attached: "
                                     f"{', '.join(repr(x) for x in serials)}")
            device = found[serials.index(self.serial_number)]
        elif len(found) > 1:
            for other in found:
                usb.util.dispose_resources(other)
            raise DeviceError(f"{len(found)} {c.name} controllers are attached (serial numbers "
                              f"{', '.join(repr(x) for x in serials)}): name one with serial_number=")
        else:
            device = found[0]
        for other in found:
            if other is not device:
                usb.util.dispose_resources(other)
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
        self._drain()  # replies a previous session left unread would otherwise be read as ours
        try:
            self.dmd = self._read_dmd_model()
        except BaseException:
            self.close()
            raise
        # the pattern memory of a controller we did not upload to holds nothing we know
        self.library.clear()
        self.selected = None
        return self

    def _read_dmd_model(self) -> p.DmdModel:
        # DLPU018 2.1.5: byte 0 of 0x0206 is the DMD type (1 DLP6500, 2 DLP9000)
        code = self.transact(self.commands.firmware_type, read=True)[0]
        model = p.DMD_MODELS.get(code)
        if model is None:
            raise DeviceError(f"the controller reports DMD type {code}, which this driver does not know "
                              f"(it drives {', '.join(m.name for m in p.DMD_MODELS.values())})")
        return model

    def close(self, idle: bool = False) -> None:
        """Release the interface, give the kernel driver back, free pyusb's resources.

        ``idle``: stop the sequence and put the mirrors in idle mode first (DLPU018 2.3.1.2: a 50/50
        duty cycle, which keeps mirrors from sticking while the DMD is left unused)."""
        if idle and self.device is not None:
            try:
                self.set_idle(True)  # stops the sequence first
            except (DeviceError, TimeoutError):
                pass  # closing must not fail on a controller that refuses or has gone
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
        """Send a message's reports; an OUT report that times out is sent again (a timed-out
        interrupt transfer was not taken), so a message is never left half-sent: the controller
        would read the next message's first report as the rest of this one."""
        reports = p.split_reports(message)
        for k, report in enumerate(reports):
            for attempt in range(self.retries + 1):
                try:
                    self._out(report)
                    break
                except usb.core.USBTimeoutError:
                    if attempt == self.retries:
                        if k == 0:
                            raise  # nothing of this message reached the controller
                        raise DeviceError(f"the controller stopped taking reports after {k} of {len(reports)} of a "
                                          f"message ({self.timeout_ms} ms, {self.retries + 1} tries each): its receive "
                                          "buffer holds part of a message; unplug and replug it") from None
                    if k > 0:
                        self.resyncs += 1
            self.reports_sent += 1

    def _out(self, report: bytes) -> None:
        self._transfer(0x01, lambda: self.device.write(0x01, report, self.timeout_ms))

    def _in(self) -> bytes:
        return bytes(self._transfer(0x81, lambda: self.device.read(0x81, p.REPORT_SIZE, self.timeout_ms)))

    def _transfer(self, endpoint: int, transfer: Callable[[], Any]) -> Any:
        """One interrupt transfer; a stall is not an unplug: the halt is cleared once and the transfer
        tried again (USB 2.0 9.4.5), and a stall that stays is :class:`DeviceStalled`."""
        try:
            return transfer()
        except usb.core.USBError as exc:
            if not self._stalled(exc):
                raise
        try:
            self.device.clear_halt(endpoint)
            return transfer()
        except usb.core.USBTimeoutError:
            raise
        except usb.core.USBError as again:
            if self._gone(again):
                raise
            direction = "IN" if endpoint & 0x80 else "OUT"
            raise DeviceStalled(f"the {self.commands.name}'s {direction} endpoint stalls and a clear-halt did not "
                                f"lift it: {again}") from again

    def _drain(self, limit: int = 64) -> int:
        """Read and drop replies waiting on the IN endpoint (at most ``limit``); returns how many."""
        dropped = 0
        for _ in range(limit):
            try:
                self.device.read(0x81, p.REPORT_SIZE, 1)
            except usb.core.USBError:
                break
            dropped += 1
        return dropped

    @staticmethod
    def _stalled(exc: usb.core.USBError) -> bool:
        return getattr(exc, "errno", None) == errno.EPIPE or getattr(exc, "backend_error_code", None) == -9

    @staticmethod
    def _gone(exc: usb.core.USBError) -> bool:
        return getattr(exc, "errno", None) == errno.ENODEV or getattr(exc, "backend_error_code", None) == -4

    def _lost(self, exc: usb.core.USBError) -> bool:
        return self._gone(exc)

    def _read_reply(self, command: int, sequence: int) -> tuple[int, bytes]:
        """(flags, payload) of the reply with this sequence byte; a reply longer than one report is
        read from its continuation reports. Malformed, short or over-long replies are DeviceErrors."""
        name = f"{self.commands.name_of(command)} ({command:#06x})"
        while True:
            report = self._in()
            if len(report) < 4:
                raise DeviceError(f"the reply to {name} is {len(report)} bytes, shorter than its 4-byte header "
                                  "(DLPU018 1.2.2)")
            flags, seq, length = p.parse_reply_header(report)
            if seq != sequence:
                continue  # a late reply to an earlier (retried) command
            if 4 + length > p.MAX_MESSAGE_BYTES:
                raise DeviceError(f"the reply to {name} announces {length} data bytes, more than the controller's "
                                  f"{p.MAX_MESSAGE_BYTES}-byte buffer holds: a corrupted reply")
            payload = bytearray(report[4:4 + length])
            while len(payload) < length:  # the rest follows in whole 64-byte reports
                more = self._in()
                payload += more[:length - len(payload)]
            return flags, bytes(payload)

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
                flags, payload = self._read_reply(command, sequence)
                if flags & p.FLAG_ERROR:
                    self._raise_refused(command)
                return payload
            except usb.core.USBTimeoutError:
                if attempt == retries:
                    raise TimeoutError(f"no reply to command {command:#06x} after {retries + 1} tries "
                                       f"of {self.timeout_ms} ms") from None
            except usb.core.USBError as exc:
                raise self._usb_failure(command, exc) from exc
        raise AssertionError("unreachable")

    def _usb_failure(self, command: int, exc: usb.core.USBError) -> DeviceError:
        """The error to raise for a USB error on ``command``: an unplug closes the driver."""
        if self._lost(exc):
            self.close()
            return DeviceDisconnected(f"the {self.commands.name} was disconnected: {exc}")
        return DeviceError(f"USB error on command {command:#06x}: {exc}")

    def _raise_refused(self, command: int):
        name = f"{self.commands.name_of(command)} ({command:#06x})"
        if command == self.commands.error_code:
            raise DeviceError(f"{name} failed: the controller cannot even report its error code")
        code = self.error_code()
        if code == 0:
            raise DeviceError(f"{name}: the reply has its error bit set but the controller's error code reads 0 "
                              "(no error), so whether the command took effect is unknown; send it again", 0)
        raise DeviceError(f"{name} failed: error {code} ({p.ERROR_CODES.get(code, 'not defined in DLPU018 2.1.6')})",
                          code)

    def send(self, command: int, data: bytes = b"") -> None:
        """Send a write command without asking for a reply (0x1A2B chunks with ``chunk_replies`` off)."""
        if self.device is None:
            raise DeviceDisconnected("not connected: call connect() first")
        message = p.build_message(command, data, read=False, reply=False, sequence=self._next_sequence())
        try:
            self._write(message)
        except usb.core.USBTimeoutError:
            raise TimeoutError(f"command {command:#06x} was not taken in {self.retries + 1} tries of "
                               f"{self.timeout_ms} ms") from None
        except usb.core.USBError as exc:
            raise self._usb_failure(command, exc) from exc

    # -- status ----------------------------------------------------------------------------------
    def error_code(self) -> int:
        return self.transact(self.commands.error_code, read=True)[0]

    def firmware_version(self) -> str:
        data = self.transact(self.commands.firmware_version, read=True)
        app = struct.unpack_from("<I", data)[0]
        return f"{app >> 24}.{(app >> 16) & 0xFF}.{app & 0xFFFF}"

    def firmware_tag(self) -> str:
        """The firmware tag after the DMD type byte of 0x0206 (DLPU018 2.1.5), up to its NUL."""
        data = self.transact(self.commands.firmware_type, read=True)
        return data[1:].split(b"\0", 1)[0].decode("ascii", errors="replace")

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

    def set_trigger_in2(self, falling_edge_starts: bool = False) -> None:
        """TRIG_IN_2 starts and stops the sequence (DLPU018 2.4.3.2; TI's SDK ``SetTrigIn2Config``):
        by default a rising edge starts it and a falling edge stops it; ``falling_edge_starts`` the
        other way round."""
        self.stop()
        self.transact(self.commands.trigger_in2, bytes([int(bool(falling_edge_starts))]))

    def set_trigger_out(self, line: int = 1, *, inverted: bool = False, rising_delay_us: int = 0,
                        falling_delay_us: int = 0) -> None:
        """TRIG_OUT_1 (frames each pattern's exposure) or TRIG_OUT_2 (marks the sequence's start):
        polarity and edge delays, int16 us in [-20, 20000] (DLPU018 2.4.2.1; TRIG_OUT_2 takes the
        same five bytes in TI's SDK, its falling delay unused)."""
        if line not in (1, 2):
            raise ValueError(f"line must be 1 (TRIG_OUT_1) or 2 (TRIG_OUT_2), got {line!r}")
        delays = []
        for name, value in (("rising_delay_us", rising_delay_us), ("falling_delay_us", falling_delay_us)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not -20 <= value <= 20000:
                raise ValueError(f"{name} must be a whole number of microseconds in [-20, 20000] (DLPU018 2.4.2.1), "
                                 f"got {value!r}")
            delays.append(int(value))
        self.stop()
        command = self.commands.trigger_out1 if line == 1 else self.commands.trigger_out2
        self.transact(command, struct.pack("<Bhh", int(bool(inverted)), *delays))

    def set_idle(self, enabled: bool = True) -> None:
        """DMD idle mode (DLPU018 2.3.1.2): the mirrors switch at a 50/50 duty cycle while the DMD is
        unused (stop the sequence first), so that no mirror rests on one side for hours."""
        if enabled:
            self.stop()
        self.transact(self.commands.idle_mode, bytes([int(bool(enabled))]))

    # -- pattern memory ------------------------------------------------------------------------
    def _held_images(self, except_name: str | None = None) -> set[int]:
        return {image for name, stored in self.library.items() if name != except_name for image in stored.images}

    def _allocate_images(self, n_images: int, name: str | None) -> list[int]:
        """Image indices for a new upload: a named one keeps away from every other named sequence;
        an unnamed one too (it replaces the last unnamed upload)."""
        dmd = self._model()
        held = self._held_images(except_name=name)
        free = [k for k in range(dmd.max_images) if k not in held]
        if len(free) < n_images:
            raise PatternMemoryFull(f"{n_images} 24-pattern image(s) do not fit the pattern memory beside the stored "
                                    f"sequences {sorted(self.library)} ({len(free)} of {dmd.max_images} images free): "
                                    "forget_sequence() one first")
        return free[:n_images]

    def forget_sequence(self, name: str) -> None:
        """Drop a stored sequence from the library (its images may then be overwritten)."""
        if name not in self.library:
            raise KeyError(f"no stored sequence {name!r}; stored: {sorted(self.library)}")
        del self.library[name]
        if self.selected == name:
            self.selected = None

    def _model(self) -> p.DmdModel:
        if self.dmd is None:
            raise DeviceDisconnected("not connected: call connect() first")
        return self.dmd

    def _define_lut(self, mode: str, entries: Sequence[p.PatternEntry], config: p.LutConfiguration) -> None:
        """The display mode, one LUT definition per pattern, then the configuration that activates
        them (DLPU018 2.4.1, 2.4.4.3.5, 2.4.4.3.4: in this order)."""
        self.set_display_mode(mode)
        for entry in entries:
            self.transact(self.commands.pattern_entry, entry.encode())
        self.transact(self.commands.lut_config, config.encode())

    def _check_frames(self, frames) -> np.ndarray:
        dmd = self._model()
        frames = np.asarray(frames)
        if frames.ndim == 2:
            frames = frames[None]
        if frames.ndim != 3 or frames.shape[1:] != (dmd.height, dmd.width):
            raise ValueError(f"frames must be (N, {dmd.height}, {dmd.width}) for the {dmd.name}, got {frames.shape}")
        if not 1 <= frames.shape[0] <= dmd.max_lut_entries:
            raise ValueError(f"between 1 and {dmd.max_lut_entries} binary patterns fit the pattern memory "
                             f"(DLPU018 2.4.4.3.4), got {frames.shape[0]}")
        return frames

    def plan_sequence(self, frames, exposure_us, dark_time_us=0, *, wait_for_trigger=False,
                      repeats: int | None = None, image_indices: Sequence[int] | None = None
                      ) -> tuple[list[p.PatternEntry], p.LutConfiguration, list[list[bytes]]]:
        """Check every parameter and encode everything an upload sends, before any USB traffic.

        ``wait_for_trigger``: one flag for all patterns or one per pattern (a grey mask: only its
        first plane waits, :func:`~napari_vlfe.device.frames.grey_sequence_timing`).
        ``image_indices``: where the 24-pattern images go in the pattern memory (default 0, 1, ...).
        Returns the LUT definitions, the LUT configuration and, per 24-bit image, one header + ERLE
        blob per controller. Raises ValueError (naming the parameter) or TypeError.
        """
        frames = self._check_frames(frames)
        dmd = self._model()
        n = frames.shape[0]
        n_images = -(-n // 24)
        indices = list(range(n_images)) if image_indices is None else [int(k) for k in image_indices]
        if len(indices) != n_images or any(not 0 <= k < dmd.max_images for k in indices):
            raise ValueError(f"image_indices must be {n_images} index(es) in [0, {dmd.max_images - 1}] (the "
                             f"{dmd.name}'s pattern memory, DLPU018 2.4.4.3.5), got {list(image_indices or [])}")
        exposures, darks, waits = _timings(exposure_us, dark_time_us, n, dmd, wait_for_trigger=wait_for_trigger)
        entries = [p.PatternEntry(index=k, exposure_us=exposures[k], dark_time_us=darks[k],
                                  image_index=indices[k // 24], bit_position=k % 24, wait_for_trigger=waits[k])
                   for k in range(n)]
        config = p.LutConfiguration.repeating(n, repeats)
        images = []
        for first in range(0, n, 24):
            packed = p.pack_patterns(frames[first:first + 24])
            halves = np.split(packed, dmd.controllers, axis=1)  # left half to the primary (2.4.4.4.2)
            images.append([p.splash_image(np.ascontiguousarray(half), self.header_variant) for half in halves])
        return entries, config, images

    def upload_sequence(
        self,
        frames: Sequence[np.ndarray] | np.ndarray,
        exposure_us,
        dark_time_us=0,
        *,
        wait_for_trigger=False,
        repeats: int | None = None,
        keep_dir: str | Path | None = None,
        progress: Callable[[int, int, str], None] | None = None,
        name: str | None = None,
    ) -> UploadReport:
        """Upload binary frames (N, H, W) as a pattern-on-the-fly sequence; the device is left stopped.

        ``exposure_us`` and ``dark_time_us``: integer microseconds, one for all patterns or one per
        pattern (binary-weighted bit planes carry their own). ``wait_for_trigger``: one flag or one
        per pattern. ``repeats``: times through the sequence, None for ever. ``name``: keep the
        patterns in the controller's memory under this name, so that :meth:`select_sequence`
        shows them again later without an upload (other stored sequences are left untouched).
        The frames are written to ``keep_dir`` (PNG, atomically) before anything is sent, so they
        survive a failed upload; on any failure the device is stopped (if still reachable) and the
        error re-raised.
        """
        frames = self._check_frames(frames)
        indices = self._allocate_images(-(-frames.shape[0] // 24), name)
        entries, config, images = self.plan_sequence(frames, exposure_us, dark_time_us,
                                                     wait_for_trigger=wait_for_trigger, repeats=repeats,
                                                     image_indices=indices)
        if keep_dir is not None:
            from napari_vlfe.device.frames import save_frames

            save_frames(frames, keep_dir,
                        exposures_us=[e.exposure_us for e in entries])
        start = time.perf_counter()
        sent_before = self.reports_sent
        total_chunks = sum(-(-len(blob) // p.MAX_IMAGE_CHUNK) for parts in images for blob in parts)
        counter = {"done": 0}

        def chunk_done():
            counter["done"] += 1
            if progress is not None:
                progress(counter["done"], total_chunks + 1, "uploading patterns")

        self.sequence_state = "partial"  # until the last chunk's reply
        if name is not None:
            self.library.pop(name, None)  # its old images are being overwritten
        self.selected = None
        try:
            self._define_lut("pattern on the fly", entries, config)
            for position in reversed(range(len(images))):  # last image first, as in DLPU018's example
                for controller, blob in enumerate(images[position]):
                    self._load_image(controller, indices[position], blob, chunk_done)
        except BaseException:
            if self.connected:
                try:
                    self.stop()
                except (DeviceError, TimeoutError):
                    pass
            raise
        self.sequence_state = "complete"
        if name is not None:
            self.library[name] = StoredSequence(
                name, [(e.image_index, e.bit_position) for e in entries], [e.exposure_us for e in entries],
                [e.dark_time_us for e in entries], [e.wait_for_trigger for e in entries], repeats,
                frames_digest(frames))
            self.selected = name
        if progress is not None:
            progress(total_chunks + 1, total_chunks + 1, "uploading patterns")
        return UploadReport(len(entries), len(images), sum(len(b) for parts in images for b in parts),
                            self.reports_sent - sent_before, time.perf_counter() - start)

    def show_frames(self, frames, exposure_us, dark_time_us=0, *, wait_for_trigger=False, repeats: int | None = None,
                    name: str | None = None, progress: Callable[[int, int, str], None] | None = None) -> UploadReport:
        """Put frames in the LUT, uploading them only when the controller does not hold them already.

        The frames are stored under ``name`` (default: a digest of their content); a second call
        with the same patterns only sends the LUT (:meth:`select_sequence`, ``reused`` in the
        report). When the pattern memory is full the least recently shown sequences are forgotten.
        The device is left stopped.
        """
        frames = self._check_frames(frames)
        digest = frames_digest(frames)
        key = name if name is not None else f"frames-{digest[:12]}"
        stored = self.library.get(key)
        if stored is not None and stored.digest == digest:
            start = time.perf_counter()
            sent = self.select_sequence(key, exposure_us=exposure_us, dark_time_us=dark_time_us,
                                        wait_for_trigger=wait_for_trigger, repeats=repeats)
            if progress is not None:
                progress(1, 1, "patterns already on the controller: LUT only")
            return UploadReport(len(frames), 0, 0, sent, time.perf_counter() - start, reused=True)
        while True:
            try:
                return self.upload_sequence(frames, exposure_us, dark_time_us, wait_for_trigger=wait_for_trigger,
                                            repeats=repeats, name=key, progress=progress)
            except PatternMemoryFull:
                others = [n for n in self.library if n != key]
                if not others:
                    raise
                self.forget_sequence(others[0])  # the least recently shown first

    def select_sequence(self, name: str, *, order: Sequence[int] | None = None, exposure_us=None,
                        dark_time_us=None, wait_for_trigger=None, repeats: int | None | str = "stored") -> int:
        """Show a stored sequence again, from the pattern memory, without uploading an image.

        Sends the display mode, one LUT definition per pattern and the LUT configuration (DLPU018
        2.4.4.3.5 and 2.4.4.3.4); the device is left stopped. ``order`` re-orders (or repeats, or
        leaves out) the stored patterns by their index in the stored sequence, each keeping its
        own exposure, dark time and trigger flag, as TI's GUI's "Edit LUT" does (DLPU101 6.6: the
        display order changes "without having to reload or change any data in the DLPC900
        memory"). ``exposure_us``, ``dark_time_us``, ``wait_for_trigger`` (one value or one per
        shown pattern) and ``repeats`` override the stored timing. Returns the HID reports sent.
        """
        if self.dmd is None:
            raise DeviceDisconnected("not connected: call connect() first")
        if name not in self.library:
            raise KeyError(f"no stored sequence {name!r}; stored: {sorted(self.library)} (upload it with name=)")
        stored = self.library[name]
        n_stored = len(stored.slots)
        picks = list(range(n_stored)) if order is None else [int(k) for k in order]
        if not picks or len(picks) > self.dmd.max_lut_entries or any(not 0 <= k < n_stored for k in picks):
            raise ValueError(f"order must list 1 to {self.dmd.max_lut_entries} pattern indices in [0, {n_stored - 1}] "
                             f"of {name!r}, got {list(order or [])}")
        exposures = [stored.exposures_us[k] for k in picks] if exposure_us is None else exposure_us
        darks = [stored.dark_times_us[k] for k in picks] if dark_time_us is None else dark_time_us
        waits = [stored.waits[k] for k in picks] if wait_for_trigger is None else wait_for_trigger
        exposures, darks, waits = _timings(exposures, darks, len(picks), self.dmd, wait_for_trigger=waits)
        entries = [p.PatternEntry(index=i, exposure_us=exposures[i], dark_time_us=darks[i],
                                  image_index=stored.slots[k][0], bit_position=stored.slots[k][1],
                                  wait_for_trigger=waits[i]) for i, k in enumerate(picks)]
        config = p.LutConfiguration.repeating(len(entries), stored.repeats if isinstance(repeats, str) else repeats)
        before = self.reports_sent
        self.sequence_state = "partial"
        self._define_lut("pattern on the fly", entries, config)
        self.sequence_state = "complete"
        self.selected = name
        self.library[name] = self.library.pop(name)  # most recently shown last: forgotten last
        return self.reports_sent - before

    def _load_image(self, controller: int, index: int, blob: bytes, chunk_done: Callable[[], None]) -> None:
        """0x1A2A then 0x1A2B chunks (or 0x1A2C / 0x1A2D for the secondary controller).

        A chunk is never sent twice: its reply may be lost after the controller stored it, and a
        second copy would overflow the announced size. A missing reply restarts the whole image
        from its init instead, at most ``retries`` times. Without chunk replies the image is
        confirmed by the error code read after its last chunk."""
        c = self.commands
        init, load = ((c.image_load_init, c.image_load) if controller == 0
                      else (c.image_load_init_secondary, c.image_load_secondary))
        for attempt in range(self.retries + 1):
            try:
                self.transact(init, struct.pack("<HI", index, len(blob)))
                for offset in range(0, len(blob), p.MAX_IMAGE_CHUNK):
                    chunk = blob[offset:offset + p.MAX_IMAGE_CHUNK]
                    if self.chunk_replies:
                        self.transact(load, struct.pack("<H", len(chunk)) + chunk, retries=0)
                    else:
                        self.send(load, struct.pack("<H", len(chunk)) + chunk)
                    chunk_done()
                if not self.chunk_replies:
                    code = self.error_code()  # the reply also proves every chunk before it was read
                    if code:
                        raise DeviceError(f"image {index} was refused after its last chunk: error {code} "
                                          f"({p.ERROR_CODES.get(code, 'not defined in DLPU018 2.1.6')})", code)
                return
            except TimeoutError:
                if attempt == self.retries:
                    raise
                self.image_load_restarts += 1

    def run_prestored(self, images_and_bits: Sequence[tuple[int, int]], exposure_us, dark_time_us=0, *,
                      wait_for_trigger=False, repeats: int | None = None, bit_depths=1) -> None:
        """Pre-stored pattern mode (DLPU018 2.4.4.3, "Pre-Stored Pattern Mode" example): patterns
        from images in the controller's flash, given as (image index, bit position); mode 1, the LUT
        definitions, the LUT configuration, then start. ``bit_depths``: 1-8, one or one per
        pattern (a grey pattern of b bits starts at its bit position); each exposure is checked
        against its bit depth's minimum."""
        if self.dmd is None:
            raise DeviceDisconnected("not connected: call connect() first")
        n = len(images_and_bits)
        if not 1 <= n <= self.dmd.max_lut_entries:
            raise ValueError(f"between 1 and {self.dmd.max_lut_entries} patterns, got {n}")
        depths = _per_pattern_depth(bit_depths, n)
        exposures, darks, waits = _timings(exposure_us, dark_time_us, n, self.dmd, wait_for_trigger=wait_for_trigger,
                                           bit_depths=depths)
        for k, (image, bit) in enumerate(images_and_bits):
            if not 0 <= int(image) <= 255 or not 0 <= int(bit) <= 24 - depths[k]:
                raise ValueError(f"pattern {k}: image {image} must be in [0, 255] and its {depths[k]}-bit pattern "
                                 f"must fit bits {bit}..{int(bit) + depths[k] - 1} of a 24-bit image (0-23)")
        entries = [p.PatternEntry(index=k, exposure_us=exposures[k], dark_time_us=darks[k], image_index=int(image),
                                  bit_position=int(bit), bit_depth=depths[k], wait_for_trigger=waits[k])
                   for k, (image, bit) in enumerate(images_and_bits)]
        config = p.LutConfiguration.repeating(n, repeats)
        self.sequence_state = "partial"
        self.selected = None
        self._define_lut("pre-stored", entries, config)
        self.sequence_state = "complete"
        self.start()


def _one_per_pattern(name: str, value, n: int, noun: str = "value") -> list:
    """``value`` for each of n patterns: a scalar repeated, or a sequence of length n."""
    values = list(value) if isinstance(value, (list, tuple, np.ndarray)) else [value] * n
    if len(values) != n:
        raise ValueError(f"{name} must be one {noun} or one per pattern ({n}), got {len(values)}")
    return values


def _per_pattern(name: str, value, n: int) -> list[int]:
    """One integer of microseconds per pattern from a scalar or a sequence of length n."""
    return [_as_microseconds(name, v) for v in _one_per_pattern(name, value, n)]


def _per_pattern_depth(value, n: int) -> list[int]:
    values = _one_per_pattern("bit_depths", value, n)
    for v in values:
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 1 <= v <= 8:
            raise ValueError(f"bit_depths must be whole numbers in [1, 8] (DLPU018 2.4.4.3.5), got {v!r}")
    return [int(v) for v in values]


def _timings(exposure_us, dark_time_us, n: int, dmd: p.DmdModel, *, wait_for_trigger=False,
             bit_depths: Sequence[int] | None = None) -> tuple[list[int], list[int], list[bool]]:
    """Per-pattern exposures, dark times and trigger flags, checked against the LUT definition's ranges
    (DLPU018 2.4.4.3.5: 24-bit fields) and the shortest exposure of each pattern's bit depth (1 bit:
    the DMD's block-load minimum, DLPU018; 2-8 bits: TI's DLP SDK, ``DmdModel.min_exposure_for``)."""
    exposures = _per_pattern("exposure_us", exposure_us, n)
    darks = _per_pattern("dark_time_us", dark_time_us, n)
    waits = [bool(w) for w in _one_per_pattern("wait_for_trigger", wait_for_trigger, n, "flag")]
    depths = [1] * n if bit_depths is None else list(bit_depths)
    for k, (exposure, dark, depth) in enumerate(zip(exposures, darks, depths)):
        minimum = dmd.min_exposure_for(depth)
        source = "DLPU018 block-load minimum" if depth == 1 else "TI DLP SDK, LCr6500 Exposure::MININUM"
        if not minimum <= exposure <= 0xFFFFFF:
            raise ValueError(f"exposure_us of pattern {k} must be in [{minimum}, {0xFFFFFF}] us for {depth}-bit "
                             f"patterns on the {dmd.name} ({source}; 24-bit field, DLPU018 2.4.4.3.5), got {exposure}")
        if dark > 0xFFFFFF:
            raise ValueError(f"dark_time_us of pattern {k} must be at most {0xFFFFFF} us (a 24-bit field, DLPU018 "
                             f"2.4.4.3.5), got {dark}")
    return exposures, darks, waits
