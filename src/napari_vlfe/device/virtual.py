"""A virtual DLPC900 behind a pyusb backend, emulated at the byte level.

:class:`VirtualDLPC900` decodes the HID reports the driver writes, keeps the controller's state
(display mode, pattern LUT, 400-pattern memory, loaded images), answers with replies framed like
the real controller (sequence echoed, error bit) and sets error codes for bad input. It can drop
or delay replies and be unplugged, to test the driver's recovery. :class:`VirtualBackend`
implements ``usb.backend.IBackend``, so ``usb.core.find(backend=VirtualBackend(device))`` and the
real pyusb code path (descriptors, kernel driver, claim, interrupt transfers) drive it.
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

# Error codes as the driver reports them (the numbers follow DLPU018's error-code table).
ERROR_CODES = {
    0: "no error",
    1: "batch file checksum error",
    2: "device failure",
    3: "invalid command number",
    4: "incompatible controller / DMD",
    5: "command not allowed in the current mode",
    6: "invalid command parameter",
    7: "item referred by the parameter is not present",
    8: "out of resource (RAM / pattern memory full)",
    9: "invalid BMP compression type",
    10: "pixel count exceeds the limit",
    11: "invalid image width or height",
}

MIN_EXPOSURE_1BIT_US = 105  # the LightCrafter 6500's shortest 1-bit exposure


class VirtualDLPC900:
    """State machine of the controller; ``write_report`` / ``read_report`` are its HID endpoints."""

    def __init__(self, commands: p.CommandSet = p.DLPC900):
        self.commands = commands
        self.mode = 0
        self.running = False
        self.lut: dict[int, p.PatternEntry] = {}
        self.lut_size = 0
        self.lut_repeat = 0
        self.images: dict[int, np.ndarray] = {}
        self.error = 0
        self.trigger_in1 = (0, 0)
        self.trigger_out1 = b""
        self._incoming = bytearray()
        self._replies: deque[bytes] = deque()
        self._load: tuple[int, int, bytearray] | None = None
        self.plugged = True
        self.drop_replies = 0  # the next N replies are lost
        self.late_replies = 0  # the next N replies arrive after the one that follows them
        self._held: deque[bytes] = deque()
        self.unplug_after_reports: int | None = None
        self.reports_received = 0
        self.log: list[tuple[int, int, int]] = []  # (command, flags, sequence) of each message

    # -- the mirror sequence the controller holds -------------------------------------------
    def displayed_sequence(self) -> list[np.ndarray]:
        """Binary frames in LUT order (what the mirrors show while running)."""
        frames = []
        for k in range(self.lut_size):
            entry = self.lut[k]
            frames.append(p.unpack_patterns(self.images[entry.image_index])[entry.bit_position])
        return frames

    # -- HID endpoints ---------------------------------------------------------------------------
    def write_report(self, report: bytes) -> None:
        if not self.plugged:
            raise usb.core.USBError("No such device (it may have been disconnected)", -4, errno.ENODEV)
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
            # a message occupies whole reports
            reports_needed = -(-total // p.REPORT_SIZE)
            if len(self._incoming) < reports_needed * p.REPORT_SIZE:
                break
            message = p.parse_message(bytes(self._incoming[:total]))
            del self._incoming[:reports_needed * p.REPORT_SIZE]
            self._handle(message)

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
        self._load = None

    def replug(self) -> None:
        """Power-cycle: the controller restarts stopped, its RAM (LUT, images) cleared."""
        self.__init__(self.commands)

    # -- command handling ----------------------------------------------------------------------
    def _reply(self, message: p.Message, data: bytes = b"", failed: bool = False) -> None:
        if not message.flags & p.FLAG_REPLY:
            return
        flags = (message.flags & p.FLAG_READ) | (p.FLAG_ERROR if failed else 0)
        report = (struct.pack("<BBH", flags, message.sequence, len(data)) + data).ljust(p.REPORT_SIZE, b"\0")
        if self.drop_replies > 0:
            self.drop_replies -= 1
            return
        if self.late_replies > 0:
            self.late_replies -= 1
            self._held.append(report)
            return
        self._replies.append(report)
        while self._held:  # a delayed reply arrives after the next one
            self._replies.append(self._held.popleft())

    def _fail(self, message: p.Message, code: int) -> None:
        self.error = code
        self._reply(message, failed=True)

    def _handle(self, m: p.Message) -> None:
        c = self.commands
        self.log.append((m.command, m.flags, m.sequence))
        if m.is_read:
            if m.command == c.error_code:
                code, self.error = self.error, 0
                return self._reply(m, bytes([code]))
            if m.command == c.firmware_version:
                return self._reply(m, struct.pack("<IIII", 0x0606_0000, 0x0001_0000, 0x0004_0000, 0x0001_0000))
            if m.command == c.hardware_status:
                return self._reply(m, bytes([0x01]))  # internal initialisation OK
            if m.command == c.main_status:
                return self._reply(m, bytes([0x01 | (0x08 if self.running else 0) | (0x04 if self.mode else 0)]))
            if m.command == c.display_mode:
                return self._reply(m, bytes([self.mode]))
            return self._fail(m, 3)
        if m.command == c.display_mode:
            if len(m.data) != 1 or m.data[0] > 3:
                return self._fail(m, 6)
            if self.running:
                return self._fail(m, 5)  # the firmware refuses a mode change while a sequence runs
            self.mode = m.data[0]
            return self._reply(m)
        if m.command == c.pattern_start_stop:
            if len(m.data) != 1 or m.data[0] > 2:
                return self._fail(m, 6)
            if m.data[0] == 2:
                if self.mode != 3:
                    return self._fail(m, 5)
                missing = [k for k in range(self.lut_size) if k not in self.lut
                           or self.lut[k].image_index not in self.images]
                if self.lut_size == 0 or missing:
                    return self._fail(m, 7)
                self.running = True
            else:
                self.running = False
            return self._reply(m)
        if m.command == c.lut_config:
            if len(m.data) != 6:
                return self._fail(m, 6)
            size, repeat = struct.unpack("<HI", m.data)
            if size > c.max_binary_patterns:
                return self._fail(m, 8)
            self.lut_size, self.lut_repeat = size, repeat
            return self._reply(m)
        if m.command == c.pattern_entry:
            if self.running:
                return self._fail(m, 5)
            try:
                entry = p.PatternEntry.decode(m.data)
            except ValueError:
                return self._fail(m, 6)
            if entry.index >= c.max_binary_patterns:
                return self._fail(m, 8)
            if entry.bit_depth == 1 and entry.exposure_us < MIN_EXPOSURE_1BIT_US:
                return self._fail(m, 6)
            self.lut[entry.index] = entry
            return self._reply(m)
        if m.command == c.image_load_init:
            if self.running:
                return self._fail(m, 5)
            if len(m.data) != 6:
                return self._fail(m, 6)
            index, size = struct.unpack("<HI", m.data)
            if len(self.images) >= -(-c.max_binary_patterns // 24) and index not in self.images:
                return self._fail(m, 8)
            # firmware quirks: loading image i invalidates the images before it in memory, and the
            # pattern LUT is cleared by an upload (so images go last-first and the LUT after them)
            for earlier in [k for k in self.images if k < index]:
                del self.images[earlier]
            self.lut.clear()
            self.lut_size = 0
            self._load = (index, size, bytearray())
            return self._reply(m)
        if m.command == c.image_load:
            if self._load is None or len(m.data) < 2:
                return self._fail(m, 7)
            n = struct.unpack_from("<H", m.data)[0]
            chunk = m.data[2:2 + n]
            if n > p.MAX_IMAGE_CHUNK or len(chunk) != n:
                return self._fail(m, 6)
            index, size, buffer = self._load
            buffer += chunk
            if len(buffer) > size:
                self._load = None
                return self._fail(m, 10)
            if len(buffer) == size:
                self._load = None
                try:
                    image = p.parse_splash(bytes(buffer))
                except ValueError:
                    return self._fail(m, 9)
                if image.shape[:2] != (c.dmd_height, c.dmd_width):
                    return self._fail(m, 11)
                self.images[index] = image
            return self._reply(m)
        if m.command == c.trigger_in1:
            if len(m.data) != 3:
                return self._fail(m, 6)
            self.trigger_in1 = struct.unpack("<HB", m.data)
            return self._reply(m)
        if m.command == c.trigger_out1:
            self.trigger_out1 = m.data
            return self._reply(m)
        return self._fail(m, 3)


def _descriptor(**fields):
    return SimpleNamespace(extra_descriptors=[], **fields)


class VirtualBackend(usb.backend.IBackend):
    """A pyusb backend with one virtual DLPC900 on bus 1, address 7."""

    def __init__(self, device: VirtualDLPC900 | None = None):
        super().__init__()
        self.device = device or VirtualDLPC900()
        self.kernel_driver_active = True
        self.claimed = False
        self.open_handles = 0

    def enumerate_devices(self):
        if self.device.plugged:
            yield self.device

    def get_device_descriptor(self, dev):
        c = dev.commands
        return _descriptor(bLength=18, bDescriptorType=1, bcdUSB=0x0200, bDeviceClass=0, bDeviceSubClass=0,
                           bDeviceProtocol=0, bMaxPacketSize0=64, idVendor=c.vendor_id, idProduct=c.product_id,
                           bcdDevice=0x0100, iManufacturer=0, iProduct=0, iSerialNumber=0, bNumConfigurations=1,
                           address=7, bus=1, port_number=1, port_numbers=(1,), speed=2)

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
        if self.kernel_driver_active:
            raise usb.core.USBError("Resource busy (the kernel HID driver holds the interface)", -6, errno.EBUSY)
        self.claimed = True

    def release_interface(self, dev_handle, intf):
        self.claimed = False

    def is_kernel_driver_active(self, dev_handle, intf):
        return self.kernel_driver_active

    def detach_kernel_driver(self, dev_handle, intf):
        self.kernel_driver_active = False

    def attach_kernel_driver(self, dev_handle, intf):
        self.kernel_driver_active = True

    def intr_write(self, dev_handle, ep, intf, data, timeout):
        if ep != 0x01:
            raise usb.core.USBError(f"no OUT endpoint {ep:#x}", -5, errno.EINVAL)
        if not self.claimed:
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
        return 0 if isinstance(data, int) else len(data)
