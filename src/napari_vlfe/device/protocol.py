"""The DLPC900 USB HID protocol as TI's DLPC900 Programmer's Guide (DLPU018) documents it, pure Python.

Every number here cites the guide (section or table of revision I/J; ``docs/dmd_protocol.md`` lists
them with the tests that pin them). Where sources disagree the decision and its evidence are in the
docs.

**Messages** (DLPU018 1.2.1): ``[flags, sequence, length LSB, length MSB, command LSB, command MSB,
data...]``; flags bit 7 = read (1) / write (0), bit 6 = the host wants a reply, bit 5 = error (set
by the controller in a reply); the reply echoes the sequence byte; the length counts the command
bytes and the data. A message travels as consecutive 64-byte HID reports (the report ID byte is the
HID layer's). The controller's buffer takes 512 bytes per message, so an image travels in 0x1A2B
messages of at most 504 data bytes (4 header + 2 command + 2 count + 504 = 512).

**Pattern images** (DLPU018 2.4.4.4, Tables 2-109 to 2-113): up to 24 binary patterns per 24-bit
image, pattern k in bit k of the pixel value v; a pixel travels as the three bytes
``(v >> 16) & 0xFF, (v >> 8) & 0xFF, v & 0xFF``, so patterns 0-7 are in the third byte. The image is
compressed with the enhanced run-length encoding (ERLE) behind a 48-byte header whose signature is
``0x53 0x70 0x6C 0x64`` ("Spld").
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numba
import numpy as np

__all__ = [
    "REPORT_SIZE", "MAX_MESSAGE_BYTES", "MAX_IMAGE_CHUNK", "FLAG_READ", "FLAG_REPLY", "FLAG_ERROR",
    "CommandSet", "DLPC900", "DmdModel", "DMD_MODELS", "ERROR_CODES", "MAIN_STATUS_BITS",
    "HARDWARE_STATUS_BITS", "Message", "build_message", "split_reports", "parse_message", "parse_reply_header",
    "PatternEntry", "LutConfiguration", "pack_patterns", "unpack_patterns", "erle_encode", "erle_decode",
    "rle_decode", "splash_header", "splash_image", "parse_splash", "SPLASH_SIGNATURE", "HEADER_VARIANTS",
]

REPORT_SIZE = 64
MAX_MESSAGE_BYTES = 512  # the controller's receive buffer per message (header + command + data)
MAX_IMAGE_CHUNK = 504  # image bytes per 0x1A2B message: 512 - 4 header - 2 command - 2 count (DLPU018 2.4.4.3.8)
FLAG_READ, FLAG_REPLY, FLAG_ERROR = 0x80, 0x40, 0x20


@dataclass(frozen=True)
class CommandSet:
    """USB command numbers of the DLPC900 (DLPU018, Appendix command list and Chapter 2)."""

    name: str
    vendor_id: int
    product_id: int
    display_mode: int  # 0x1A1B, 2.4.1
    pattern_start_stop: int  # 0x1A24, 2.4.4.3.1
    lut_config: int  # 0x1A31, 2.4.4.3.4
    pattern_entry: int  # 0x1A34, 2.4.4.3.5
    image_load_init: int  # 0x1A2A, 2.4.4.3.7 (primary controller)
    image_load: int  # 0x1A2B, 2.4.4.3.8 (primary controller)
    image_load_init_secondary: int  # 0x1A2C (dual-controller DMDs)
    image_load_secondary: int  # 0x1A2D
    trigger_in1: int  # 0x1A35, 2.4.3.1
    trigger_out1: int  # 0x1A1D, 2.4.2.1
    error_code: int  # 0x0100, 2.1.6
    firmware_version: int  # 0x0205, 2.1.4
    firmware_type: int  # 0x0206, 2.1.5: DMD type and firmware tag
    hardware_status: int  # 0x1A0A, 2.1.1
    main_status: int  # 0x1A0C, 2.1.3
    trigger_out2: int = 0x1A1E  # 2.4.2.2; TI's SDK sends it in trigger out 1's five-byte layout
    trigger_in2: int = 0x1A36  # 2.4.3.2: byte 0 bit 0, the edge that starts the sequence
    idle_mode: int = 0x0201  # 2.3.1.2 DMD Idle Mode: 1 = mirrors in a 50/50 duty cycle, 0 = off

    def name_of(self, command: int) -> str:
        """The command's name ("pattern start/stop") for a message, its number if this set has none."""
        for field, value in vars(self).items():
            if value == command and field not in ("name", "vendor_id", "product_id"):
                return field.replace("_", " ").replace("start stop", "start/stop")
        return f"{command:#06x}"


DLPC900 = CommandSet(
    name="DLPC900 (DLP LightCrafter 6500/9000)", vendor_id=0x0451, product_id=0xC900,
    display_mode=0x1A1B, pattern_start_stop=0x1A24, lut_config=0x1A31, pattern_entry=0x1A34,
    image_load_init=0x1A2A, image_load=0x1A2B, image_load_init_secondary=0x1A2C, image_load_secondary=0x1A2D,
    trigger_in1=0x1A35, trigger_out1=0x1A1D, error_code=0x0100, firmware_version=0x0205, firmware_type=0x0206,
    hardware_status=0x1A0A, main_status=0x1A0C,
)


@dataclass(frozen=True)
class DmdModel:
    """A DMD a DLPC900 drives (the type byte of 0x0206, DLPU018 2.1.5).

    ``min_exposure_us``: the shortest 1-bit exposure with every DMD block loaded, from DLPU018's
    "DMD Block Load Minimum Exposure Times" table (also the minimum trigger-in delay, 2.4.3.1).
    ``min_exposure_us_by_bit_depth``: the shortest exposure of one LUT entry of bit depth 1-8; 1 bit
    is the guide's block-load minimum, 2-8 bits TI's DLP SDK (``LCr6500::Pattern::Exposure::MININUM``,
    "the maximum pattern rate for preloaded patterns with external trigger": 320, 420, 840, 1230,
    1506, 2016, 4065 us; TI's GUI shows 4,046 us for 8 bits, the SDK's larger figure is kept).
    A dual-controller DMD takes each image as two halves, the left one through the primary and the
    right one through the secondary controller (2.4.4.4.2).
    """

    name: str
    type_code: int
    width: int
    height: int
    controllers: int
    min_exposure_us: int
    max_lut_entries: int = 400  # 0x1A31 bytes 1:0, 1-400 (960 only for the DLP5500)
    min_exposure_us_by_bit_depth: tuple[int, ...] = (105, 320, 420, 840, 1230, 1506, 2016, 4065)

    def min_exposure_for(self, bit_depth: int) -> int:
        """The shortest exposure of a LUT entry of ``bit_depth`` bits (1-8) on this DMD."""
        if isinstance(bit_depth, bool) or int(bit_depth) != bit_depth or not 1 <= bit_depth <= 8:
            raise ValueError(f"bit_depth must be a whole number in [1, 8], got {bit_depth!r}")
        return max(int(self.min_exposure_us), int(self.min_exposure_us_by_bit_depth[int(bit_depth) - 1]))

    @property
    def image_width(self) -> int:
        """Width of one controller's image (the header's width, Table 2-109)."""
        return self.width // self.controllers

    @property
    def max_images(self) -> int:
        """24-bit images the pattern memory holds: 400 1-bit patterns, 24 per image."""
        return -(-self.max_lut_entries // 24)


DMD_MODELS = {
    1: DmdModel("DLP6500", 1, 1920, 1080, 1, 105),
    2: DmdModel("DLP9000", 2, 2560, 1600, 2, 105),
}

# DLPU018 2.1.6, Read Error Code (0x0100)
ERROR_CODES = {
    0: "no error",
    1: "batch file checksum error",
    2: "device failure",
    3: "invalid command number",
    4: "incompatible controller and DMD combination",
    5: "command not allowed in current mode",
    6: "invalid command parameter",
    7: "item referred by the parameter is not present",
    8: "out of resource (RAM or flash)",
    9: "invalid BMP compression type",
    10: "pattern bit number out of range",
    11: "pattern BMP not present in flash",
    12: "pattern dark time is out of range",
    13: "signal delay parameter is out of range",
    14: "pattern exposure time is out of range",
    15: "pattern number is out of range",
    16: "invalid pattern definition (errors other than 9-15)",
    17: "pattern image memory address is out of range",
    255: "internal error",
}

# DLPU018 2.1.3 Main Status (0x1A0C), one byte; the same bit names as mcSIM's DLP6500 driver
MAIN_STATUS_BITS = {0: "DMD micromirrors parked", 1: "sequencer running", 2: "video frozen",
                    3: "external video source locked", 4: "port 1 syncs valid", 5: "port 2 syncs valid"}
# DLPU018 2.1.1 Hardware Status (0x1A0A)
HARDWARE_STATUS_BITS = {0: "internal initialization success", 1: "incompatible controller or DMD",
                        2: "DMD reset controller error", 3: "forced swap error", 4: "secondary controller present",
                        6: "sequence abort status error", 7: "sequencer error"}

DISPLAY_MODES = {"video": 0, "pre-stored": 1, "video pattern": 2, "pattern on the fly": 3}  # 0x1A1B, 2.4.1
START_STOP = {"stop": 0, "pause": 1, "start": 2}  # 0x1A24


@dataclass(frozen=True)
class Message:
    flags: int
    sequence: int
    command: int
    data: bytes

    @property
    def is_read(self) -> bool:
        return bool(self.flags & FLAG_READ)


def build_message(command: int, data: bytes = b"", *, read: bool = False, reply: bool = True, sequence: int = 0) -> bytes:
    """The bytes of one message: 4-byte header, 2-byte little-endian command, data (DLPU018 1.2.1).

    A message longer than the controller's 512-byte buffer is refused here, before any traffic.
    """
    if not 0 <= command <= 0xFFFF:
        raise ValueError(f"command must be a 16-bit number, got {command:#x}")
    if not 0 <= sequence <= 0xFF:
        raise ValueError(f"sequence must be one byte, got {sequence}")
    payload = struct.pack("<H", command) + bytes(data)
    if 4 + len(payload) > MAX_MESSAGE_BYTES:
        raise ValueError(f"a {4 + len(payload)}-byte message exceeds the DLPC900's {MAX_MESSAGE_BYTES}-byte "
                         f"buffer (command {command:#06x}); split its data")
    flags = (FLAG_READ if read else 0) | (FLAG_REPLY if reply or read else 0)
    return struct.pack("<BBH", flags, sequence, len(payload)) + payload


def split_reports(message: bytes) -> list[bytes]:
    """64-byte HID reports, the last zero-padded."""
    reports = []
    for start in range(0, len(message), REPORT_SIZE):
        chunk = message[start:start + REPORT_SIZE]
        reports.append(chunk + bytes(REPORT_SIZE - len(chunk)))
    return reports


def parse_message(buffer: bytes) -> Message:
    """Parse a whole message (header, command, data) as the device receives it."""
    if len(buffer) < 6:
        raise ValueError(f"a message needs at least 6 bytes, got {len(buffer)}")
    flags, sequence, length = struct.unpack_from("<BBH", buffer)
    if length < 2 or len(buffer) < 4 + length:
        raise ValueError(f"message length field {length} does not fit {len(buffer)} bytes")
    command = struct.unpack_from("<H", buffer, 4)[0]
    return Message(flags, sequence, command, bytes(buffer[6:4 + length]))


def parse_reply_header(report: bytes) -> tuple[int, int, int]:
    """(flags, sequence, length) of a reply's first report."""
    if len(report) < 4:
        raise ValueError(f"a reply report needs at least 4 bytes, got {len(report)}")
    return struct.unpack_from("<BBH", bytes(report))


def _check_field(name: str, value, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not low <= value <= high:
        raise ValueError(f"pattern {name} must be a whole number in [{low}, {high}], got {value!r}")
    return int(value)


@dataclass(frozen=True)
class PatternEntry:
    """One Pattern Display LUT definition, command 0x1A34 (DLPU018 2.4.4.3.5).

    12 bytes: 1:0 pattern index; 4:2 exposure (us, 24 bits); 5: bit 0 clear after exposure, bits 3:1
    bit depth - 1, bits 6:4 LEDs (1 red, 2 green, 4 blue), bit 7 wait for trigger; 8:6 dark time
    after the exposure (us, 24 bits); 9: bit 0 disable trigger 2 output, bit 1 extended bit depth;
    11:10: bits 10:0 image index (0-255), bits 15:11 bit position in the 24-bit image (0-23).
    Exposure and dark time are integers of microseconds, as the controller takes them.
    """

    index: int
    exposure_us: int
    dark_time_us: int
    image_index: int
    bit_position: int
    bit_depth: int = 1
    wait_for_trigger: bool = False
    clear_after: bool = True
    led: int = 0b111  # red, green and blue enables
    disable_trigger2: bool = False

    def __post_init__(self):
        for name, low, high in (("index", 0, 0xFFFF), ("exposure_us", 1, 0xFFFFFF), ("dark_time_us", 0, 0xFFFFFF),
                                ("image_index", 0, 255), ("bit_position", 0, 23), ("bit_depth", 1, 8),
                                ("led", 0, 7)):
            _check_field(name, getattr(self, name), low, high)

    def encode(self) -> bytes:
        options = (int(self.clear_after) | ((self.bit_depth - 1) << 1) | (self.led << 4)
                   | (int(self.wait_for_trigger) << 7))
        image = self.image_index | (self.bit_position << 11)
        return (struct.pack("<H", self.index) + int(self.exposure_us).to_bytes(3, "little") + bytes([options])
                + int(self.dark_time_us).to_bytes(3, "little") + bytes([int(self.disable_trigger2)])
                + struct.pack("<H", image))

    @classmethod
    def decode(cls, data: bytes) -> PatternEntry:
        if len(data) != 12:
            raise ValueError(f"a pattern entry is 12 bytes, got {len(data)}")
        index = struct.unpack_from("<H", data)[0]
        exposure = int.from_bytes(data[2:5], "little")
        options = data[5]
        dark = int.from_bytes(data[6:9], "little")
        image = struct.unpack_from("<H", data, 10)[0]
        return cls(index=index, exposure_us=exposure, dark_time_us=dark, image_index=image & 0x7FF,
                   bit_position=image >> 11, bit_depth=((options >> 1) & 0x7) + 1,
                   wait_for_trigger=bool(options & 0x80), clear_after=bool(options & 1), led=(options >> 4) & 0x7,
                   disable_trigger2=bool(data[9] & 1))


@dataclass(frozen=True)
class LutConfiguration:
    """Pattern Display LUT Configuration, command 0x1A31 (DLPU018 2.4.4.3.4).

    Bytes 1:0 (bits 10:0): the number of LUT entries NL, 1-400. Bytes 5:2: the number of patterns
    to *display* NP, 0 for "repeat forever"; the sequence then shows floor(NP / NL) times and the
    first NP mod NL entries once more (to show it once, NP = NL).
    """

    n_entries: int
    n_patterns_to_display: int = 0

    def __post_init__(self):
        if not isinstance(self.n_entries, (int, np.integer)) or not 1 <= self.n_entries <= 0x7FF:
            raise ValueError(f"n_entries must be a whole number in [1, 2047], got {self.n_entries!r}")
        if not isinstance(self.n_patterns_to_display, (int, np.integer)) or not 0 <= self.n_patterns_to_display <= 0xFFFFFFFF:
            raise ValueError(f"n_patterns_to_display must be a 32-bit whole number, got {self.n_patterns_to_display!r}")

    @classmethod
    def repeating(cls, n_entries: int, repeats: int | None = None) -> LutConfiguration:
        """``repeats`` times through the sequence (None: forever)."""
        if repeats is not None and (isinstance(repeats, bool) or int(repeats) != repeats or repeats < 1):
            raise ValueError(f"repeats must be a positive whole number or None (forever), got {repeats!r}")
        return cls(int(n_entries), 0 if repeats is None else int(n_entries) * int(repeats))

    def encode(self) -> bytes:
        return struct.pack("<HI", self.n_entries, self.n_patterns_to_display)

    @classmethod
    def decode(cls, data: bytes) -> LutConfiguration:
        if len(data) != 6:
            raise ValueError(f"a LUT configuration is 6 bytes, got {len(data)}")
        n_entries, n_display = struct.unpack("<HI", data)
        return cls(n_entries & 0x7FF, n_display)


def pack_patterns(patterns) -> np.ndarray:
    """Up to 24 binary patterns (N, H, W) -> one 24-bit image (H, W, 3) uint8 in wire byte order.

    Pattern k is bit k of the pixel value v, and the three bytes are ``v >> 16, v >> 8, v``: patterns
    0-7 in byte 2, 8-15 in byte 1, 16-23 in byte 0 (DLPU018 2.4.4.4; TI's SDK and public drivers).
    """
    patterns = np.asarray(patterns)
    if patterns.ndim != 3 or not 1 <= patterns.shape[0] <= 24:
        raise ValueError(f"patterns must be (N, H, W) with 1 <= N <= 24, got shape {patterns.shape}")
    if patterns.dtype != bool:
        # binary means 0 or 1 (or 0/255 as 8-bit images write them): NaN, 0.3 or 7.5 would
        # otherwise be read as "on" without a word
        on = (patterns == 1) | (patterns == 255)
        if not (on | (patterns == 0)).all():
            raise ValueError("patterns must be binary: bool, or numbers 0 and 1 (or 0 and 255); got other values "
                             f"(e.g. {patterns[~(on | (patterns == 0))].ravel()[0]!r})")
        patterns = on
    bits = np.ascontiguousarray(patterns).view(np.uint8)
    image = np.empty(patterns.shape[1:] + (3,), dtype=np.uint8)
    _pack_kernel(bits, image)
    return image


@numba.njit(parallel=True, cache=True, nogil=True)
def _pack_kernel(bits, image):
    n, height, width = bits.shape
    for y in numba.prange(height):
        for x in range(width):
            value = 0
            for k in range(n):
                value |= np.uint32(bits[k, y, x]) << np.uint32(k)
            image[y, x, 0] = (value >> 16) & 0xFF
            image[y, x, 1] = (value >> 8) & 0xFF
            image[y, x, 2] = value & 0xFF


def unpack_patterns(image: np.ndarray, count: int = 24) -> np.ndarray:
    """The inverse of :func:`pack_patterns`: (count, H, W) bool."""
    image = np.asarray(image, dtype=np.uint32)
    value = (image[..., 0] << 16) | (image[..., 1] << 8) | image[..., 2]
    return np.stack([((value >> k) & 1).astype(bool) for k in range(count)])


@numba.njit(cache=True, nogil=True)
def _put_count(out, pos, n):
    """An ERLE count: one byte below 128, else two: ``(n & 0x7F) | 0x80, n >> 7`` (Table 2-112)."""
    if n < 128:
        out[pos] = n
        return pos + 1
    out[pos] = (n & 0x7F) | 0x80
    out[pos + 1] = n >> 7
    return pos + 2


@numba.njit(cache=True, nogil=True)
def _put_literal(out, pos, image, y, start, stop):
    n = stop - start
    if n == 1:  # a single pixel is a repeat of one (0x00 0x01 would be a copy)
        pos = _put_count(out, pos, 1)
    else:
        out[pos] = 0
        pos = _put_count(out, pos + 1, n)
    for x in range(start, stop):
        out[pos] = image[y, x, 0]
        out[pos + 1] = image[y, x, 1]
        out[pos + 2] = image[y, x, 2]
        pos += 3
    return pos


@numba.njit(cache=True, nogil=True)
def _encode_line(packed, image, y, out, pos):
    """One line's codes from ``out[pos]`` on; returns the position after them.

    At each pixel the longer of two runs wins: the pixels equal to the ones above (a copy, 3-4
    bytes) or the pixels equal to this one (a repeat, 4-5 bytes); a pixel that starts neither run
    of two joins an uncompressed literal (2-3 bytes + 3 per pixel). Lines end implicitly when their
    width is reached, as TI's SDK and mcSIM's encoder write them (no end-of-line codes)."""
    width = packed.shape[1]
    x = 0
    literal = -1
    while x < width:
        r = 1
        while x + r < width and packed[y, x + r] == packed[y, x]:
            r += 1
        c = 0
        if y > 0:
            while x + c < width and packed[y, x + c] == packed[y - 1, x + c]:
                c += 1
        if c >= 2 and c >= r:
            if literal >= 0:
                pos = _put_literal(out, pos, image, y, literal, x)
                literal = -1
            out[pos] = 0
            out[pos + 1] = 1
            pos = _put_count(out, pos + 2, c)
            x += c
        elif r >= 2:
            if literal >= 0:
                pos = _put_literal(out, pos, image, y, literal, x)
                literal = -1
            pos = _put_count(out, pos, r)
            out[pos] = image[y, x, 0]
            out[pos + 1] = image[y, x, 1]
            out[pos + 2] = image[y, x, 2]
            pos += 3
            x += r
        else:
            if literal < 0:
                literal = x
            x += 1
    if literal >= 0:
        pos = _put_literal(out, pos, image, y, literal, width)
    return pos


@numba.njit(parallel=True, cache=True, nogil=True)
def _encode_lines(packed, image, scratch, lengths):
    """Every line into its own slot of ``scratch`` (4 bytes per pixel bounds any line), in parallel:
    a line's codes depend only on it and the line above, both read-only here."""
    height, width = packed.shape
    slot = 4 * width
    for y in numba.prange(height):
        lengths[y] = _encode_line(packed, image, y, scratch, y * slot) - y * slot


@numba.njit(cache=True, nogil=True)
def _compact(scratch, lengths, slot, out):
    pos = 0
    for y in range(lengths.shape[0]):
        start = y * slot
        for i in range(lengths[y]):
            out[pos + i] = scratch[start + i]
        pos += lengths[y]
    out[pos] = 0  # end of image: copy zero pixels
    out[pos + 1] = 1
    out[pos + 2] = 0


def erle_encode(image: np.ndarray) -> bytes:
    """Enhanced run-length encoding of a 24-bit image (H, W, 3), DLPU018 Tables 2-112 and 2-113.

    Codes: ``n, b0 b1 b2`` repeats a pixel n times; ``0x00, n, n pixels`` (n >= 2) is uncompressed;
    ``0x00, 0x01, n`` copies n pixels from the same place in the line above; ``0x00, 0x01, 0x00``
    ends the image. Counts of 128 and more take two bytes, ``(n & 0x7F) | 0x80`` then ``n >> 7``.
    Lines are encoded in parallel (numba), each into its own slot, then packed together.
    """
    image = np.ascontiguousarray(image, dtype=np.uint8)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must be (H, W, 3) uint8, got shape {image.shape}")
    height, width, _ = image.shape
    if width >= 1 << 15:
        raise ValueError(f"image width {width} exceeds the ERLE count range")
    packed = (image[..., 0].astype(np.uint32) << 16) | (image[..., 1].astype(np.uint32) << 8) | image[..., 2]
    scratch = np.empty(height * 4 * width, dtype=np.uint8)
    lengths = np.empty(height, dtype=np.int64)
    _encode_lines(packed, image, scratch, lengths)
    out = np.empty(int(lengths.sum()) + 3, dtype=np.uint8)
    _compact(scratch, lengths, 4 * width, out)
    return out.tobytes()


def _read_count(data: bytes, pos: int) -> tuple[int, int]:
    first = data[pos]
    if first & 0x80:
        return (first & 0x7F) | (data[pos + 1] << 7), pos + 2
    return first, pos + 1


class _Canvas:
    """Where decoded pixels go, line by line.

    A line ends when its width is reached (streams without end-of-line codes: TI's SDK, mcSIM) or
    at an end-of-line code; the pixels an end-of-line code leaves unwritten are black (the
    "end-of-line padding" of DLPU018 Table 2-111). The move to the next line is made lazily, so an
    end-of-line code right after a full line closes that line and does not add an empty one."""

    def __init__(self, width: int, height: int):
        self.image = np.zeros((height, width, 3), dtype=np.uint8)
        self.width, self.height = width, height
        self.y, self.x = 0, 0

    def _room(self) -> None:
        if self.x == self.width:
            self.y, self.x = self.y + 1, 0
        if self.y >= self.height:
            raise ValueError(f"the stream holds more than {self.height} lines")

    def end_of_line(self) -> None:
        if self.y >= self.height:
            raise ValueError(f"the stream holds more than {self.height} lines")
        self.y, self.x = self.y + 1, 0

    def put(self, pixels: np.ndarray, n: int) -> None:
        self._room()
        if self.x + n > self.width:
            raise ValueError(f"a run of {n} pixels overflows line {self.y} (at pixel {self.x} of {self.width})")
        self.image[self.y, self.x:self.x + n] = pixels
        self.x += n

    def copy_above(self, n: int) -> None:
        self._room()
        if self.y == 0:
            raise ValueError("copy from the previous line on the first line")
        if self.x + n > self.width:
            raise ValueError(f"a copy of {n} pixels overflows line {self.y}")
        self.image[self.y, self.x:self.x + n] = self.image[self.y - 1, self.x:self.x + n]
        self.x += n

    def literal(self, data: bytes, pos: int, n: int) -> int:
        """n uncompressed pixels from ``data[pos]``; returns the position after them."""
        if pos + 3 * n > len(data):
            raise IndexError
        self.put(np.frombuffer(data[pos:pos + 3 * n], dtype=np.uint8).reshape(n, 3), n)
        return pos + 3 * n

    def finish(self, complete: bool, codec: str) -> np.ndarray:
        lines = self.y + (1 if self.x == self.width else 0)
        if complete and lines != self.height:
            raise ValueError(f"the {codec} stream fills {lines} of {self.height} lines")
        return self.image


def erle_decode(data: bytes, width: int, height: int, *, complete: bool = True) -> np.ndarray:
    """Decode an ERLE stream (DLPU018 Tables 2-112, 2-113) as the controller expands it.

    Accepts streams with and without end-of-line codes (see ``_Canvas``). ``complete``: raise
    unless every line was written before the end-of-image code (a partial image, as in the guide's
    Table 2-113 example, comes back black where nothing was written when False).
    """
    canvas = _Canvas(int(width), int(height))
    data = bytes(data)
    pos = 0
    try:
        while True:
            if data[pos] == 0:
                code = data[pos + 1]
                if code == 0:  # end of line
                    canvas.end_of_line()
                    pos += 2
                    continue
                if code == 1:
                    n, pos = _read_count(data, pos + 2)
                    if n == 0:  # end of image
                        break
                    canvas.copy_above(n)
                    continue
                n, pos = _read_count(data, pos + 1)  # n uncompressed pixels
                pos = canvas.literal(data, pos, n)
                continue
            n, pos = _read_count(data, pos)
            if pos + 3 > len(data):
                raise IndexError
            canvas.put(np.frombuffer(data[pos:pos + 3], dtype=np.uint8), n)
            pos += 3
    except IndexError:
        raise ValueError("the ERLE stream ends before its end-of-image code") from None
    return canvas.finish(complete, "ERLE")


def rle_decode(data: bytes, width: int, height: int, *, complete: bool = True) -> np.ndarray:
    """Decode the plain run-length encoding (compression 1; DLPU018 Tables 2-110 and 2-111).

    Codes: ``n, pixel`` repeats (n >= 1, one byte); ``0x00, n, n pixels`` (n >= 2) uncompressed;
    ``0x00, 0x00`` ends a line (the rest of it black); ``0x00, 0x01`` ends the image.
    """
    canvas = _Canvas(int(width), int(height))
    data = bytes(data)
    pos = 0
    try:
        while True:
            n = data[pos]
            if n == 0:
                code = data[pos + 1]
                pos += 2
                if code == 0:
                    canvas.end_of_line()
                    continue
                if code == 1:
                    break
                pos = canvas.literal(data, pos, code)
                continue
            if pos + 4 > len(data):
                raise IndexError
            canvas.put(np.frombuffer(data[pos + 1:pos + 4], dtype=np.uint8), n)
            pos += 4
    except IndexError:
        raise ValueError("the RLE stream ends before its end-of-image code") from None
    return canvas.finish(complete, "RLE")


SPLASH_SIGNATURE = bytes([0x53, 0x70, 0x6C, 0x64])  # "Spld", DLPU018 Table 2-109
COMPRESSION_NONE, COMPRESSION_RLE, COMPRESSION_ERLE = 0, 1, 2


#: the two readings of the header's reserved bytes 24 and 29 (``docs/dmd_protocol.md``)
HEADER_VARIANTS = {"guide": 0x00, "ti-sdk": 0x01}


def splash_header(width: int, height: int, n_body_bytes: int, compression: int = COMPRESSION_ERLE,
                  variant: str = "guide") -> bytes:
    """The 48-byte image header of DLPU018 Table 2-109.

    ``variant``: "guide" writes the reserved bytes 24 and 29 as 0x00 (the table, Pycrafter6500),
    "ti-sdk" as 0x01 (TI's SDK and a capture of TI's GUI); a firmware that wants the other can be
    given it without a code change (``DLPC900Driver(header_variant=...)``).

    Signature (4), width (2; half the DMD's width on dual-controller DMDs), height (2), the number
    of bytes of encoded image data (4), reserved 0xFF x 8, background colour BB GG RR 00 (4),
    reserved 0x00, compression (0 none, 1 RLE, 2 enhanced RLE), reserved 0x01, reserved 0x00 x 21.
    The byte count is that of the encoded data after the header (the table's wording; what mcSIM
    recorded from TI's GUI); ``docs/dmd_protocol.md`` gives the evidence against the other reading.
    """
    if variant not in HEADER_VARIANTS:
        raise ValueError(f"variant must be one of {sorted(HEADER_VARIANTS)}, got {variant!r}")
    reserved = HEADER_VARIANTS[variant]
    header = bytearray(SPLASH_SIGNATURE + struct.pack("<HHI", width, height, n_body_bytes) + b"\xff" * 8 + bytes(4)
                       + bytes([0x00, compression, 0x01]) + bytes(21))
    header[24] = header[29] = reserved
    assert len(header) == 48
    return bytes(header)


def splash_image(image: np.ndarray, variant: str = "guide") -> bytes:
    """Header and ERLE body of one 24-bit image (H, W, 3): what 0x1A2A/0x1A2B carry."""
    height, width = image.shape[:2]
    body = erle_encode(image)
    return splash_header(width, height, len(body), variant=variant) + body


def parse_splash(blob: bytes, *, complete: bool = True) -> np.ndarray:
    """The image of a header + body blob (Table 2-109); raises ValueError for a bad signature, byte
    count or compression. The byte count may be the body's (this project, TI's GUI) or the whole
    blob's, header and padding included (an independent encoder's reading): both are accepted."""
    blob = bytes(blob)
    if len(blob) < 48 or blob[:4] != SPLASH_SIGNATURE:
        raise ValueError("not a DLPC900 pattern image (signature 0x53 0x70 0x6C 0x64 'Spld' missing)")
    width, height, count = struct.unpack_from("<HHI", blob, 4)
    if width == 0 or height == 0:
        raise ValueError(f"pattern image of {width} x {height} pixels")
    body = blob[48:]
    if count not in (len(body), len(blob)) and count > len(body):
        raise ValueError(f"pattern image truncated: the header announces {count} bytes, {len(body)} follow it")
    compression = blob[25]
    if compression == COMPRESSION_ERLE:
        return erle_decode(body, width, height, complete=complete)
    if compression == COMPRESSION_RLE:
        return rle_decode(body, width, height, complete=complete)
    if compression == COMPRESSION_NONE:
        if len(body) < 3 * width * height:
            raise ValueError("uncompressed pattern image truncated")
        return np.frombuffer(body[:3 * width * height], dtype=np.uint8).reshape(height, width, 3).copy()
    raise ValueError(f"unsupported pattern image compression {compression} (DLPU018: 0, 1 or 2)")
