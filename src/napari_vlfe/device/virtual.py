"""A virtual DLPC900 behind a pyusb backend, built from TI's Programmer's Guide (DLPU018) alone.

:class:`VirtualDLPC900` decodes the HID reports the driver writes, keeps the controller's state as
the guide describes it (display mode, the pattern LUT definitions and their activation by the LUT
configuration, the image memory, the trigger settings, the error code of the last command) and
answers with replies framed like the controller's (sequence echoed, error bit). Each behaviour
cites the guide's section; nothing is invented: where the guide is silent, the device accepts.
It can also drop or delay replies and be unplugged, to test the driver's recovery.
:class:`VirtualBackend` implements ``usb.backend.IBackend``, so ``usb.core.find(backend=...)`` and
the real pyusb code path (descriptors, kernel driver, claim, interrupt transfers) drive it.
"""

from __future__ import annotations

import array
import errno
import struct
from collections import deque
from types import SimpleNamespace

import numpy as np
import usb.backend
import usb.core

from napari_vlfe.device import protocol as p

__all__ = ["VirtualDLPC900", "VirtualBackend", "ERROR_CODES"]

ERROR_CODES = p.ERROR_CODES  # kept importable from here for callers of the first version

_PATTERN_MODES = (p.DISPLAY_MODES["pre-stored"], p.DISPLAY_MODES["pattern on the fly"])


class VirtualDLPC900:
    """State machine of the controller; ``write_report`` / ``read_report`` are its HID endpoints.

    Parameters
    ----------
    dmd : DmdModel
        The DMD behind the controller (DLP6500 by default; the DLP9000 has two controllers).
    flash_images : dict, optional
        Images stored in flash (index -> (H, W, 3) uint8 in wire byte order), for pre-stored
        pattern mode.
    serial_number : str
        The USB serial number string (iSerialNumber), to tell several controllers apart.
    firmware_tag : str
        What 0x0206 returns after the DMD type byte (a long one makes the reply span reports).
    """

    def __init__(self, commands: p.CommandSet = p.DLPC900, dmd: p.DmdModel = p.DMD_MODELS[1],
                 flash_images: dict | None = None, serial_number: str = "VDLPC900-0001",
                 firmware_tag: str = "virtual DLPC900"):
        self.commands = commands
        self.dmd = dmd
        self.flash_images = dict(flash_images or {})
        self.serial_number = str(serial_number)
        self.firmware_tag = str(firmware_tag)
        self.kernel_driver_active = True  # the HID driver holds a freshly plugged controller
        self.claimed = False
        self.mode = p.DISPLAY_MODES["video"]
        self.running = False
        self.position = 0  # the LUT entry shown while running (advanced by trigger_in)
        self._unpacked: dict[int, np.ndarray] = {}  # image index -> its 24 bit planes (what showing reads)
        self.definitions: dict[int, p.PatternEntry] = {}  # sent by 0x1A34, not yet active
        self.lut: dict[int, p.PatternEntry] = {}  # activated by 0x1A31
        self.lut_config: p.LutConfiguration | None = None
        self.images: dict[int, list] = {}  # index -> one image per controller (None until loaded)
        self.error = 0
        self.trigger_in1 = (105, 0)  # delay reset value d105 us (DLPU018 2.4.3.1), rising edge
        self.trigger_out1 = (0, 0, 0)
        self.trigger_out2 = (0, 0, 0)
        self.trigger_in2 = 0  # 2.4.3.2: 0 = a rising edge starts the sequence
        self.idle = False  # 2.3.1.2, reset value: disabled
        self._incoming = bytearray()
        self._replies: deque[bytes] = deque()
        self._loads: dict[int, tuple[int, int, bytearray]] = {}  # controller -> (image index, size, data)
        self.plugged = True
        self.drop_replies = 0  # the next N replies are lost
        self.late_replies = 0  # the next N replies arrive after the one that follows them
        self.drop_reply_at: set[int] = set()  # drop the reply to the k-th message (0-based count)
        self.late_reply_at: set[int] = set()  # the reply to the k-th message arrives after the next one
        self._held: deque[bytes] = deque()
        self.unplug_after_reports: int | None = None
        # faults of the link, by the count of report writes tried (0-based): an OUT report that
        # times out (not taken), a stalled OUT endpoint (until a clear-halt, or for ever)
        self.out_timeout_at: set[int] = set()
        self.stall_out_at: set[int] = set()
        self.stall_for_ever = False
        # {"command": c, "report": r, "times": n}: report r (> 0) of the next messages of command c
        # times out n times (a controller busy part-way through a message)
        self.out_timeout_mid_message: dict | None = None
        self.halted = False
        self.write_attempts = 0
        # faults of the replies, by the count of messages received (0-based): "short" (a 2-byte
        # report), "spurious error" (the error bit with error code 0), "too long" (a length field
        # beyond the 512-byte buffer)
        self.reply_fault_at: dict[int, str] = {}
        self.reports_received = 0
        self.messages_received = 0
        self.log: list[tuple[int, int, int]] = []  # (command, flags, sequence) of each message

    # -- what the mirrors show -----------------------------------------------------------------
    def _full_image(self, index: int) -> np.ndarray:
        if self.mode == p.DISPLAY_MODES["pre-stored"]:
            return self.flash_images[index]
        return np.concatenate(self.images[index], axis=1)  # primary left, secondary right (2.4.4.4.2)

    def displayed_sequence(self) -> list[np.ndarray]:
        """Binary frames in LUT order (what the mirrors show while running)."""
        return [p.unpack_patterns(self._full_image(entry.image_index))[entry.bit_position]
                for _, entry in sorted(self.lut.items())]

    def lut_entries(self) -> list[p.PatternEntry]:
        """The active LUT, in display order."""
        return [entry for _, entry in sorted(self.lut.items())]

    def showing(self) -> np.ndarray | None:
        """What a camera exposure sees of the mirrors, float (H, W) in [0, 1]; None while stopped.

        A sequence whose entries wait for a trigger shows one pattern at a time (the entry at
        :attr:`position`); a free-running one is seen as its exposure-weighted mean over a cycle
        (bit planes of 2^b exposures make grey this way)."""
        if not self.running:
            return None
        entries = self._trigger_group()
        weights = np.array([entry.exposure_us for entry in entries], dtype=np.float64)
        total = np.zeros((self.dmd.height, self.dmd.width), np.float64)
        for entry, w in zip(entries, weights):
            total += w * self._plane(entry)
        return total / weights.sum()

    def _trigger_starts(self) -> list[int]:
        return [k for k, entry in enumerate(self.lut_entries()) if entry.wait_for_trigger]

    def _trigger_group(self) -> list[p.PatternEntry]:
        """The entries one trigger shows: from a waiting entry up to the next waiting one (those in
        between run on the internal clock, 2.4.4.3.5 byte 5 bit 7); all of them when none waits."""
        entries = self.lut_entries()
        starts = self._trigger_starts()
        if not starts:
            return entries
        first = starts[self.position % len(starts)]
        group = [entries[first]]
        k = (first + 1) % len(entries)
        while k != first and not entries[k].wait_for_trigger:
            group.append(entries[k])
            k = (k + 1) % len(entries)
        return group

    def _plane(self, entry: p.PatternEntry) -> np.ndarray:
        if self.mode == p.DISPLAY_MODES["pre-stored"]:
            return p.unpack_patterns(self._full_image(entry.image_index))[entry.bit_position]
        if entry.image_index not in self._unpacked:
            self._unpacked[entry.image_index] = p.unpack_patterns(self._full_image(entry.image_index))
        return self._unpacked[entry.image_index][entry.bit_position]

    def trigger_in(self) -> None:
        """A rising edge on TRIG_IN_1 (e.g. a camera's exposure-out): the next entry that waits for
        a trigger, with the entries after it that do not."""
        starts = self._trigger_starts()
        if self.running and starts:
            self.position = (self.position + 1) % len(starts)

    # -- HID endpoints ---------------------------------------------------------------------------
    def write_report(self, report: bytes) -> None:
        if not self.plugged:
            raise usb.core.USBError("No such device (it may have been disconnected)", -4, errno.ENODEV)
        attempt = self.write_attempts
        self.write_attempts += 1
        if self.halted or attempt in self.stall_out_at:
            self.halted = True
            raise usb.core.USBError("Pipe error (endpoint halted)", -9, errno.EPIPE)
        if attempt in self.out_timeout_at:
            raise usb.core.USBTimeoutError("Operation timed out", -7, errno.ETIMEDOUT)
        fault = self.out_timeout_mid_message
        if fault and fault["times"] > 0 and len(self._incoming) >= 6:
            position = len(self._incoming) // p.REPORT_SIZE
            if position == fault["report"] and struct.unpack_from("<H", self._incoming, 4)[0] == fault["command"]:
                fault["times"] -= 1
                raise usb.core.USBTimeoutError("Operation timed out", -7, errno.ETIMEDOUT)
        self.reports_received += 1
        if self.unplug_after_reports is not None and self.reports_received >= self.unplug_after_reports:
            self.unplug()
            raise usb.core.USBError("No such device (it may have been disconnected)", -4, errno.ENODEV)
        if len(report) != p.REPORT_SIZE:
            raise usb.core.USBError(f"HID report must be {p.REPORT_SIZE} bytes, got {len(report)}", -2, errno.EINVAL)
        self._incoming += report
        while len(self._incoming) >= 4:
            length = struct.unpack_from("<H", self._incoming, 2)[0]
            total = 4 + length
            reports_needed = -(-total // p.REPORT_SIZE)  # a message occupies whole reports
            if len(self._incoming) < reports_needed * p.REPORT_SIZE:
                break
            raw = bytes(self._incoming[:total])
            del self._incoming[:reports_needed * p.REPORT_SIZE]
            message = p.parse_message(raw)
            if total > p.MAX_MESSAGE_BYTES:  # the 512-byte buffer (DLPU018 1.2)
                self._fail(message, 6)
                continue
            self._handle(message)
            self.messages_received += 1

    def clear_halt(self) -> None:
        """A CLEAR_FEATURE(ENDPOINT_HALT): lifts a stall unless the fault stays."""
        if not self.stall_for_ever:
            self.halted = False

    def read_report(self) -> bytes | None:
        if not self.plugged:
            raise usb.core.USBError("No such device (it may have been disconnected)", -4, errno.ENODEV)
        if self._replies:
            return self._replies.popleft()
        return None

    def unplug(self) -> None:
        self.plugged = False
        self.running = False
        self._incoming.clear()
        self._replies.clear()
        self._loads.clear()

    def replug(self) -> None:
        """Power-cycle: the controller restarts in its reset state, its RAM (LUT, images) cleared."""
        self.__init__(self.commands, self.dmd, self.flash_images, self.serial_number, self.firmware_tag)

    # -- replies ---------------------------------------------------------------------------------
    def _reply(self, message: p.Message, data: bytes = b"", failed: bool = False) -> None:
        if not message.flags & p.FLAG_REPLY:
            return
        # the reply repeats the flags with the error bit added, and the sequence byte (DLPU018 1.2.2);
        # a reply longer than one report continues in whole 64-byte reports
        flags = (message.flags & (p.FLAG_READ | p.FLAG_REPLY)) | (p.FLAG_ERROR if failed else 0)
        fault = self.reply_fault_at.get(self.messages_received)
        length = len(data)
        if fault == "spurious error":
            flags |= p.FLAG_ERROR
        elif fault == "too long":
            length = 1000
        reports = p.split_reports(struct.pack("<BBH", flags, message.sequence, length) + data)
        if fault == "short":
            reports = [reports[0][:2]]
        if self.messages_received in self.drop_reply_at:
            return
        if self.messages_received in self.late_reply_at:
            self._held.extend(reports)
            return
        if self.drop_replies > 0:
            self.drop_replies -= 1
            return
        if self.late_replies > 0:
            self.late_replies -= 1
            self._held.extend(reports)
            return
        self._replies.extend(reports)
        while self._held:  # a delayed reply arrives after the next one
            self._replies.append(self._held.popleft())

    def _ok(self, message: p.Message, data: bytes = b"") -> None:
        self.error = 0
        self._reply(message, data)

    def _fail(self, message: p.Message, code: int) -> None:
        self.error = code  # the error code of the last executed command (2.1.6)
        self._reply(message, failed=True)

    # -- commands ------------------------------------------------------------------------------
    def _handle(self, m: p.Message) -> None:
        c = self.commands
        self.log.append((m.command, m.flags, m.sequence))
        if m.is_read:
            return self._read(m)
        handler = {
            c.display_mode: self._display_mode, c.pattern_start_stop: self._start_stop, c.lut_config: self._lut_config,
            c.pattern_entry: self._pattern_entry, c.image_load_init: self._image_load_init,
            c.image_load: self._image_load, c.image_load_init_secondary: self._image_load_init,
            c.image_load_secondary: self._image_load, c.trigger_in1: self._trigger_in1,
            c.trigger_out1: self._trigger_out1, c.trigger_out2: self._trigger_out2, c.trigger_in2: self._trigger_in2,
            c.idle_mode: self._idle_mode,
        }.get(m.command)
        if handler is None:
            return self._fail(m, 3)  # invalid command number
        return handler(m)

    def _read(self, m: p.Message) -> None:
        c = self.commands
        if m.command == c.error_code:  # 2.1.6: the code of the last executed command
            return self._reply(m, bytes([self.error]))
        if m.command == c.firmware_version:  # 2.1.4: application, API, software and sequencer revisions
            return self._ok(m, struct.pack("<IIII", 0x0606_0000, 0x0001_0000, 0x0004_0000, 0x0001_0000))
        if m.command == c.firmware_type:  # 2.1.5: DMD type, then the firmware tag (NUL terminated)
            return self._ok(m, bytes([self.dmd.type_code]) + self.firmware_tag.encode() + b"\0")
        if m.command == c.hardware_status:  # 2.1.1: bit 0 init OK; bit 4 secondary controller present
            return self._ok(m, bytes([0x01 | (0x10 if self.dmd.controllers == 2 else 0)]))
        if m.command == c.main_status:  # 2.1.3: bit 1 sequencer running
            return self._ok(m, bytes([0x02 if self.running else 0x00]))
        if m.command == c.display_mode:
            return self._ok(m, bytes([self.mode]))
        if m.command == c.trigger_in1:
            return self._ok(m, struct.pack("<HB", *self.trigger_in1))
        if m.command == c.lut_config:
            config = self.lut_config or p.LutConfiguration(1, 0)
            return self._ok(m, config.encode())
        return self._fail(m, 3)

    def _display_mode(self, m: p.Message) -> None:
        # 2.4.1: 0 video, 1 pre-stored, 2 video pattern, 3 pattern on the fly; stop the sequence first
        if len(m.data) != 1 or m.data[0] > 3:
            return self._fail(m, 6)
        if self.running:
            return self._fail(m, 5)
        self.mode = m.data[0]
        return self._ok(m)

    def _start_stop(self, m: p.Message) -> None:
        # 2.4.4.3.1: 0 stop, 1 pause, 2 start
        if len(m.data) != 1 or m.data[0] > 2:
            return self._fail(m, 6)
        if m.data[0] != p.START_STOP["start"]:
            self.running = False
            return self._ok(m)
        if self.mode not in _PATTERN_MODES:
            return self._fail(m, 5)
        if self.lut_config is None or not self.lut:
            return self._fail(m, 7)
        for entry in self.lut.values():
            if self.mode == p.DISPLAY_MODES["pre-stored"]:
                if entry.image_index not in self.flash_images:
                    return self._fail(m, 11)  # pattern BMP not present in flash
            elif entry.image_index not in self.images or any(part is None for part in self.images[entry.image_index]):
                return self._fail(m, 7)  # item referred by the parameter is not present
        self.running = True
        self.position = 0
        return self._ok(m)

    def _pattern_entry(self, m: p.Message) -> None:
        # 2.4.4.3.5: set the display mode before any LUT definition; stop the sequence first
        if self.mode not in _PATTERN_MODES or self.running:
            return self._fail(m, 5)
        if len(m.data) != 12:
            return self._fail(m, 6)
        raw_image = struct.unpack_from("<H", m.data, 10)[0]
        exposure = int.from_bytes(m.data[2:5], "little")
        index = struct.unpack_from("<H", m.data)[0]
        if index >= self.dmd.max_lut_entries:
            return self._fail(m, 15)  # pattern number is out of range
        if (raw_image >> 11) > 23:
            return self._fail(m, 10)  # pattern bit number out of range
        if (raw_image & 0x7FF) >= self.dmd.max_images and self.mode == p.DISPLAY_MODES["pattern on the fly"]:
            return self._fail(m, 17)  # pattern image memory address out of range
        bit_depth = ((m.data[5] >> 1) & 0x7) + 1
        if exposure < self.dmd.min_exposure_for(bit_depth):
            return self._fail(m, 14)  # shorter than the DMD allows for this bit depth
        try:
            entry = p.PatternEntry.decode(m.data)
        except ValueError:
            return self._fail(m, 16)  # invalid pattern definition
        self.definitions[entry.index] = entry
        return self._ok(m)

    def _lut_config(self, m: p.Message) -> None:
        # 2.4.4.3.4: issued after the definitions; it activates them (entries 0 .. NL-1)
        if self.running:
            return self._fail(m, 5)
        if len(m.data) != 6:
            return self._fail(m, 6)
        config = p.LutConfiguration.decode(m.data)
        if config.n_entries > self.dmd.max_lut_entries:
            return self._fail(m, 15)
        missing = [k for k in range(config.n_entries) if k not in self.definitions]
        if missing:
            return self._fail(m, 7)
        self.lut = {k: self.definitions[k] for k in range(config.n_entries)}
        self.lut_config = config
        return self._ok(m)

    def _controller(self, m: p.Message) -> int:
        c = self.commands
        return 1 if m.command in (c.image_load_init_secondary, c.image_load_secondary) else 0

    def _image_load_init(self, m: p.Message) -> None:
        # 2.4.4.3.7: image index (2 bytes) and the number of bytes to follow (4 bytes), header included
        if self.mode != p.DISPLAY_MODES["pattern on the fly"] or self.running:
            return self._fail(m, 5)
        controller = self._controller(m)
        if controller >= self.dmd.controllers:
            return self._fail(m, 4)  # no secondary controller on this DMD
        if len(m.data) != 6:
            return self._fail(m, 6)
        index, size = struct.unpack("<HI", m.data)
        if index >= self.dmd.max_images:
            return self._fail(m, 17)
        if size < 48:
            return self._fail(m, 6)
        self._loads[controller] = (index, size, bytearray())  # a new init restarts that image's load
        return self._ok(m)

    def _image_load(self, m: p.Message) -> None:
        # 2.4.4.3.8: 2-byte count then at most 504 bytes of image data
        controller = self._controller(m)
        load = self._loads.get(controller)
        if load is None:
            return self._fail(m, 7)  # no image load initialised
        if len(m.data) < 2:
            return self._fail(m, 6)
        n = struct.unpack_from("<H", m.data)[0]
        chunk = m.data[2:2 + n]
        if n > p.MAX_IMAGE_CHUNK or len(chunk) != n:
            return self._fail(m, 6)
        index, size, buffer = load
        buffer += chunk
        if len(buffer) > size:
            del self._loads[controller]
            return self._fail(m, 6)  # more data than the init announced
        if len(buffer) == size:
            del self._loads[controller]
            blob = bytes(buffer)
            if blob[:4] != p.SPLASH_SIGNATURE:
                return self._fail(m, 6)
            if blob[25] not in (p.COMPRESSION_NONE, p.COMPRESSION_RLE, p.COMPRESSION_ERLE):
                return self._fail(m, 9)  # invalid BMP compression type
            try:
                image = p.parse_splash(blob)
            except ValueError:
                return self._fail(m, 6)
            if image.shape[:2] != (self.dmd.height, self.dmd.image_width):
                return self._fail(m, 6)
            parts = self.images.get(index) or [None] * self.dmd.controllers
            parts[controller] = image
            self.images[index] = parts
            self._unpacked.pop(index, None)
        return self._ok(m)

    def _trigger_in1(self, m: p.Message) -> None:
        # 2.4.3.1: delay (us, 2 bytes; the block-load minimum applies) and byte 2 bit 0
        if self.running:
            return self._fail(m, 5)
        if len(m.data) != 3:
            return self._fail(m, 6)
        delay, edge = struct.unpack("<HB", m.data)
        if delay < self.dmd.min_exposure_us:
            return self._fail(m, 13)  # signal delay parameter is out of range
        self.trigger_in1 = (delay, edge & 1)
        return self._ok(m)

    def _trigger_out1(self, m: p.Message) -> None:
        # 2.4.2.1: polarity, rising and falling edge delays as int16 us in [-20, 20000]
        self._trigger_out(m, "trigger_out1", check_falling=True)

    def _trigger_out2(self, m: p.Message) -> None:
        # 2.4.2.2, in trigger out 1's layout as TI's SDK sends it (the falling delay unused)
        self._trigger_out(m, "trigger_out2", check_falling=False)

    def _trigger_out(self, m: p.Message, attribute: str, check_falling: bool) -> None:
        if self.running:
            return self._fail(m, 5)
        if len(m.data) != 5:
            return self._fail(m, 6)
        invert, rising, falling = struct.unpack("<Bhh", m.data)
        if not -20 <= rising <= 20000 or (check_falling and not -20 <= falling <= 20000):
            return self._fail(m, 13)
        setattr(self, attribute, (invert & 1, rising, falling))
        return self._ok(m)

    def _trigger_in2(self, m: p.Message) -> None:
        # 2.4.3.2: byte 0 bit 0, 0 = started on a rising edge, stopped on a falling one; stop first
        if self.running:
            return self._fail(m, 5)
        if len(m.data) != 1:
            return self._fail(m, 6)
        self.trigger_in2 = m.data[0] & 1
        return self._ok(m)

    def _idle_mode(self, m: p.Message) -> None:
        # 2.3.1.2: 1 enables the 50/50 duty cycle of the mirrors, 0 disables it
        if len(m.data) != 1 or m.data[0] > 1:
            return self._fail(m, 6)
        if m.data[0] and self.running:
            return self._fail(m, 5)
        self.idle = bool(m.data[0])
        return self._ok(m)


def _descriptor(**fields):
    return SimpleNamespace(extra_descriptors=[], **fields)


_STRINGS = {1: "Texas Instruments", 2: "DLPC900"}  # iManufacturer, iProduct; 3 is the serial number


class VirtualBackend(usb.backend.IBackend):
    """A pyusb backend with one or several virtual DLPC900s on bus 1 (addresses 7, 8, ...)."""

    def __init__(self, device: VirtualDLPC900 | None = None, *more: VirtualDLPC900):
        super().__init__()
        self.devices = [device or VirtualDLPC900(), *more]
        self.device = self.devices[0]
        self.open_handles = 0

    # the first controller's interface state, as the single-device tests read it
    @property
    def kernel_driver_active(self) -> bool:
        return self.device.kernel_driver_active

    @kernel_driver_active.setter
    def kernel_driver_active(self, value: bool) -> None:
        self.device.kernel_driver_active = bool(value)

    @property
    def claimed(self) -> bool:
        return self.device.claimed

    def enumerate_devices(self):
        for device in self.devices:
            if device.plugged:
                yield device

    def get_device_descriptor(self, dev):
        c = dev.commands
        address = 7 + self.devices.index(dev)
        return _descriptor(bLength=18, bDescriptorType=1, bcdUSB=0x0200, bDeviceClass=0, bDeviceSubClass=0,
                           bDeviceProtocol=0, bMaxPacketSize0=64, idVendor=c.vendor_id, idProduct=c.product_id,
                           bcdDevice=0x0100, iManufacturer=1, iProduct=2, iSerialNumber=3, bNumConfigurations=1,
                           address=address, bus=1, port_number=address - 6, port_numbers=(address - 6,), speed=2)

    def get_configuration_descriptor(self, dev, config):
        return _descriptor(bLength=9, bDescriptorType=2, wTotalLength=41, bNumInterfaces=1, bConfigurationValue=1,
                           iConfiguration=0, bmAttributes=0xC0, bMaxPower=50)

    def get_interface_descriptor(self, dev, intf, alt, config):
        return _descriptor(bLength=9, bDescriptorType=4, bInterfaceNumber=0, bAlternateSetting=0, bNumEndpoints=2,
                           bInterfaceClass=3, bInterfaceSubClass=0, bInterfaceProtocol=0, iInterface=0)

    def get_endpoint_descriptor(self, dev, ep, intf, alt, config):
        address = 0x81 if ep == 0 else 0x01
        return _descriptor(bLength=7, bDescriptorType=5, bEndpointAddress=address, bmAttributes=0x03,
                           wMaxPacketSize=64, bInterval=1, bRefresh=0, bSynchAddress=0)

    def open_device(self, dev):
        if not dev.plugged:
            raise usb.core.USBError("No such device", -4, errno.ENODEV)
        self.open_handles += 1
        return dev

    def close_device(self, dev_handle):
        self.open_handles -= 1

    def set_configuration(self, dev_handle, config_value):
        pass

    def get_configuration(self, dev_handle):
        return 1

    def claim_interface(self, dev_handle, intf):
        if dev_handle.kernel_driver_active:
            raise usb.core.USBError("Resource busy (the kernel HID driver holds the interface)", -6, errno.EBUSY)
        dev_handle.claimed = True

    def release_interface(self, dev_handle, intf):
        dev_handle.claimed = False

    def is_kernel_driver_active(self, dev_handle, intf):
        return dev_handle.kernel_driver_active

    def detach_kernel_driver(self, dev_handle, intf):
        dev_handle.kernel_driver_active = False

    def attach_kernel_driver(self, dev_handle, intf):
        dev_handle.kernel_driver_active = True

    def clear_halt(self, dev_handle, ep):
        dev_handle.clear_halt()

    def intr_write(self, dev_handle, ep, intf, data, timeout):
        if ep != 0x01:
            raise usb.core.USBError(f"no OUT endpoint {ep:#x}", -5, errno.EINVAL)
        if not dev_handle.claimed:
            raise usb.core.USBError("interface not claimed", -3, errno.EACCES)
        dev_handle.write_report(bytes(data))
        return len(data)

    def intr_read(self, dev_handle, ep, intf, buff, timeout):
        if ep != 0x81:
            raise usb.core.USBError(f"no IN endpoint {ep:#x}", -5, errno.EINVAL)
        report = dev_handle.read_report()
        if report is None:
            raise usb.core.USBTimeoutError("Operation timed out", -7, errno.ETIMEDOUT)
        n = min(len(buff), len(report))
        buff[:n] = array.array("B", report[:n])
        return n

    def ctrl_transfer(self, dev_handle, bmRequestType, bRequest, wValue, wIndex, data, timeout):
        # GET_DESCRIPTOR of a string (USB 2.0 9.4.3, 9.6.7): index 0 lists the languages (US English)
        if bmRequestType == 0x80 and bRequest == 0x06 and wValue >> 8 == 0x03 and not isinstance(data, int):
            index = wValue & 0xFF
            if index == 0:
                payload = bytes([4, 3, 0x09, 0x04])
            else:
                text = dev_handle.serial_number if index == 3 else _STRINGS.get(index)
                if text is None:
                    raise usb.core.USBError("Pipe error (no such string)", -9, errno.EPIPE)
                encoded = text.encode("utf-16-le")
                payload = bytes([2 + len(encoded), 3]) + encoded
            n = min(len(data), len(payload))
            data[:n] = array.array("B", payload[:n])
            return n
        return 0 if isinstance(data, int) else len(data)
