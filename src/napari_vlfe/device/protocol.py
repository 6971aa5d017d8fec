"""The DLPC900 USB HID protocol (TI DLPU018), pure Python: framing, commands, pattern images.

A message is ``[flags, sequence, length LSB, length MSB, command LSB, command MSB, data...]``:
flags bit 7 = read (1) or write (0), bit 6 = reply wanted, bit 5 = error (set by the device in a
reply); the sequence byte is echoed by the reply; the length counts the command bytes and the
data. A message is sent as consecutive 64-byte HID reports (the header only in the first); the
DLPC350 (LightCrafter 4500) uses the same framing with its own command numbers, so everything
here is parameterised by a :class:`CommandSet`.

Binary patterns are packed 24 to an image (pattern k in bit k of the 24-bit pixel: bits 0-7 in
the first colour byte, 8-15 in the second, 16-23 in the third) and compressed with the
controller's enhanced run-length encoding (ERLE) behind a 48-byte splash header.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numba
import numpy as np

__all__ = [
    "REPORT_SIZE", "MAX_IMAGE_CHUNK", "FLAG_READ", "FLAG_REPLY", "FLAG_ERROR", "CommandSet", "DLPC900",
    "DLPC350", "Message", "build_message", "split_reports", "parse_reply_header", "PatternEntry",
    "pack_patterns", "unpack_patterns", "erle_encode", "erle_decode", "splash_image", "parse_splash",
]

REPORT_SIZE = 64
MAX_IMAGE_CHUNK = 504  # bytes of image data per 0x1A2B message (DLPU018)
FLAG_READ, FLAG_REPLY, FLAG_ERROR = 0x80, 0x40, 0x20


@dataclass(frozen=True)
class CommandSet:
    """USB command numbers of one controller family."""

    name: str
    vendor_id: int
    product_id: int
    display_mode: int
    pattern_start_stop: int
    lut_config: int
    pattern_entry: int
    image_load_init: int
    image_load: int
    trigger_in1: int
    trigger_out1: int
    error_code: int
    firmware_version: int
    hardware_status: int
    main_status: int
    dmd_width: int
    dmd_height: int
    max_binary_patterns: int


DLPC900 = CommandSet(
    name="DLPC900 (DLP LightCrafter 6500/9000)", vendor_id=0x0451, product_id=0xC900,
    display_mode=0x1A1B, pattern_start_stop=0x1A24, lut_config=0x1A31, pattern_entry=0x1A34,
    image_load_init=0x1A2A, image_load=0x1A2B, trigger_in1=0x1A35, trigger_out1=0x1A1D,
    error_code=0x0100, firmware_version=0x0205, hardware_status=0x1A0A, main_status=0x1A0C,
    dmd_width=1920, dmd_height=1080, max_binary_patterns=400,
)

# The LightCrafter 4500 shares the framing; its pattern commands differ and are not driven yet.
DLPC350 = CommandSet(
    name="DLPC350 (DLP LightCrafter 4500)", vendor_id=0x0451, product_id=0x6401,
    display_mode=0x1A1B, pattern_start_stop=0x1A24, lut_config=0x1A31, pattern_entry=0x1A34,
    image_load_init=0x1A2A, image_load=0x1A2B, trigger_in1=0x1A35, trigger_out1=0x1A1D,
    error_code=0x0100, firmware_version=0x0205, hardware_status=0x1A0A, main_status=0x1A0C,
    dmd_width=912, dmd_height=1140, max_binary_patterns=128,
)

DISPLAY_MODES = {"video": 0, "pre-stored": 1, "video pattern": 2, "pattern on the fly": 3}
START_STOP = {"stop": 0, "pause": 1, "start": 2}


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
    """The bytes of one message: 4-byte header, 2-byte little-endian command, data."""
    if not 0 <= command <= 0xFFFF:
        raise ValueError(f"command must be a 16-bit number, got {command:#x}")
    if not 0 <= sequence <= 0xFF:
        raise ValueError(f"sequence must be one byte, got {sequence}")
    payload = struct.pack("<H", command) + bytes(data)
    if len(payload) > 0xFFFF:
        raise ValueError(f"message payload of {len(payload)} bytes exceeds the 16-bit length field")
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


@dataclass(frozen=True)
class PatternEntry:
    """One entry of the pattern-on-the-fly LUT (command 0x1A34).

    Exposure and dark time are microseconds (integers), as the controller takes them; the names
    say so because peers have mixed microseconds and milliseconds.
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

    def __post_init__(self):
        for name, low, high in (("index", 0, 399), ("exposure_us", 1, 0xFFFFFF), ("dark_time_us", 0, 0xFFFFFF),
                                ("image_index", 0, 0x7FF), ("bit_position", 0, 23), ("bit_depth", 1, 8),
                                ("led", 0, 7)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not low <= value <= high:
                raise ValueError(f"pattern {name} must be a whole number in [{low}, {high}], got {value!r}")

    def encode(self) -> bytes:
        options = (int(self.clear_after) | ((self.bit_depth - 1) << 1) | (self.led << 4)
                   | (int(self.wait_for_trigger) << 7))
        image = (self.image_index & 0x7FF) | (self.bit_position << 11)
        return (struct.pack("<H", self.index) + int(self.exposure_us).to_bytes(3, "little") + bytes([options])
                + int(self.dark_time_us).to_bytes(3, "little") + bytes([0]) + struct.pack("<H", image))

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
                   bit_position=image >> 11, bit_depth=((options >> 1) & 0x7) + 1, wait_for_trigger=bool(options & 0x80),
                   clear_after=bool(options & 1), led=(options >> 4) & 0x7)


def pack_patterns(patterns) -> np.ndarray:
    """Up to 24 binary patterns (N, H, W) -> one 24-bit image (H, W, 3) uint8, pattern k in bit k."""
    patterns = np.asarray(patterns)
    if patterns.ndim != 3 or not 1 <= patterns.shape[0] <= 24:
        raise ValueError(f"patterns must be (N, H, W) with 1 <= N <= 24, got shape {patterns.shape}")
    image = np.zeros(patterns.shape[1:] + (3,), dtype=np.uint8)
    for k in range(patterns.shape[0]):
        # pattern k is bit k % 8 of colour byte k // 8
        image[..., k // 8] |= (patterns[k] != 0).view(np.uint8) << np.uint8(k % 8)
    return image


def unpack_patterns(image: np.ndarray, count: int = 24) -> np.ndarray:
    """The inverse of :func:`pack_patterns`: (count, H, W) bool."""
    image = np.asarray(image, dtype=np.uint32)
    bits = image[..., 0] | (image[..., 1] << 8) | (image[..., 2] << 16)
    return np.stack([((bits >> k) & 1).astype(bool) for k in range(count)])


def _count_bytes(n: int) -> bytes:
    # ERLE counts: one byte below 128, else two bytes with the high bit of the first set
    if n < 128:
        return bytes([n])
    if n >= 1 << 15:
        raise ValueError(f"ERLE run of {n} pixels is too long")
    return bytes([(n & 0x7F) | 0x80, n >> 7])


@numba.njit(cache=True)
def _put_count(out, pos, n, fill):
    """An ERLE count: one byte below 128, else two with the high bit of the first set."""
    if n < 128:
        if fill:
            out[pos] = n
        return pos + 1
    if fill:
        out[pos] = (n & 0x7F) | 0x80
        out[pos + 1] = n >> 7
    return pos + 2


@numba.njit(cache=True)
def _erle_pass(packed, image, out, fill):
    """One pass over the lines: with ``fill`` False it returns the encoded size, else it writes."""
    height, width = packed.shape
    pos = 0
    for y in range(height):
        same = y > 0
        if same:
            for x in range(width):
                if packed[y, x] != packed[y - 1, x]:
                    same = False
                    break
        if same:  # 0x00 0x01 count: copy the line above
            if fill:
                out[pos] = 0
                out[pos + 1] = 1
            pos = _put_count(out, pos + 2, width, fill)
        else:
            x = 0
            while x < width:
                start = x
                value = packed[y, x]
                while x < width and packed[y, x] == value:
                    x += 1
                pos = _put_count(out, pos, x - start, fill)
                if fill:
                    out[pos] = image[y, start, 0]
                    out[pos + 1] = image[y, start, 1]
                    out[pos + 2] = image[y, start, 2]
                pos += 3
        if fill:  # end of line
            out[pos] = 0
            out[pos + 1] = 0
        pos += 2
    if fill:  # end of image
        out[pos] = 0
        out[pos + 1] = 1
        out[pos + 2] = 0
    return pos + 3


def erle_encode(image: np.ndarray) -> bytes:
    """Enhanced run-length encoding of a 24-bit image (H, W, 3).

    Per line: runs of equal pixels as ``count, b0, b1, b2`` (count in one byte below 128, else two
    with the high bit of the first set); a line equal to the one above as ``0x00, 0x01, count``
    (copy ``count`` pixels from the previous line); ``0x00, 0x00`` ends a line and
    ``0x00, 0x01, 0x00`` ends the image. A numba kernel walks the lines twice, once to size the
    output and once to write it (the line-by-line reference is ``_erle_encode_reference``).
    """
    image = np.ascontiguousarray(image, dtype=np.uint8)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must be (H, W, 3) uint8, got shape {image.shape}")
    height, width, _ = image.shape
    if width >= 1 << 15:
        raise ValueError(f"image width {width} exceeds the ERLE count range")
    packed = image[..., 0].astype(np.uint32) | (image[..., 1].astype(np.uint32) << 8) | (image[..., 2].astype(np.uint32) << 16)
    size = _erle_pass(packed, image, np.zeros(1, np.uint8), False)
    out = np.empty(size, dtype=np.uint8)
    _erle_pass(packed, image, out, True)
    return out.tobytes()


def _erle_encode_reference(image: np.ndarray) -> bytes:
    """A line-by-line version of :func:`erle_encode`, kept to check the vectorised one."""
    image = np.ascontiguousarray(image, dtype=np.uint8)
    height, width, _ = image.shape
    packed = image[..., 0].astype(np.uint32) | (image[..., 1].astype(np.uint32) << 8) | (image[..., 2].astype(np.uint32) << 16)
    out = bytearray()
    for y in range(height):
        row = packed[y]
        if y > 0 and np.array_equal(row, packed[y - 1]):
            out += b"\x00\x01" + _count_bytes(width)
        else:
            starts = np.flatnonzero(np.concatenate(([True], row[1:] != row[:-1])))
            lengths = np.diff(np.append(starts, width))
            for start, length in zip(starts.tolist(), lengths.tolist()):
                out += _count_bytes(length) + bytes(image[y, start])
        out += b"\x00\x00"
    out += b"\x00\x01\x00"
    return bytes(out)


def _read_count(data: bytes, pos: int) -> tuple[int, int]:
    first = data[pos]
    if first & 0x80:
        return (first & 0x7F) | (data[pos + 1] << 7), pos + 2
    return first, pos + 1


def erle_decode(data: bytes, width: int, height: int) -> np.ndarray:
    """Decode :func:`erle_encode`'s stream (as the controller does); raises on a malformed stream."""
    image = np.zeros((height, width, 3), dtype=np.uint8)
    pos, y, x = 0, 0, 0
    try:
        while True:
            if data[pos] == 0:
                code = data[pos + 1]
                if code == 0:  # end of line
                    if x != width:
                        raise ValueError(f"line {y} has {x} pixels, expected {width}")
                    y, x, pos = y + 1, 0, pos + 2
                    continue
                if code == 1:
                    n, pos = _read_count(data, pos + 2)
                    if n == 0:  # end of image
                        break
                    if y == 0:
                        raise ValueError("copy from the previous line on the first line")
                    image[y, x:x + n] = image[y - 1, x:x + n]
                    x += n
                    continue
                n, pos = _read_count(data, pos + 1)  # uncompressed run of n pixels
                image[y, x:x + n] = np.frombuffer(data[pos:pos + 3 * n], dtype=np.uint8).reshape(n, 3)
                pos += 3 * n
                x += n
                continue
            n, pos = _read_count(data, pos)
            if x + n > width or y >= height:
                raise ValueError(f"run of {n} pixels overflows line {y}")
            image[y, x:x + n] = np.frombuffer(data[pos:pos + 3], dtype=np.uint8)
            pos += 3
            x += n
    except IndexError:
        raise ValueError("ERLE stream ends before the end-of-image code") from None
    if y != height:
        raise ValueError(f"ERLE stream holds {y} lines, expected {height}")
    return image


SPLASH_SIGNATURE = b"Splc"
COMPRESSION_ERLE = 2


def splash_image(image: np.ndarray) -> bytes:
    """A 48-byte splash header followed by the ERLE-compressed image."""
    height, width = image.shape[:2]
    body = erle_encode(image)
    header = (SPLASH_SIGNATURE + struct.pack("<HHIII", width, height, len(body), 0xFFFFFFFF, 0xFFFFFFFF)
              + bytes(4) + bytes([0, COMPRESSION_ERLE, 1, 0]) + bytes(20))
    assert len(header) == 48
    return header + body


def parse_splash(blob: bytes) -> np.ndarray:
    """Image of a splash blob; raises ValueError for a bad signature, size or compression."""
    if len(blob) < 48 or blob[:4] != SPLASH_SIGNATURE:
        raise ValueError("not a splash image (signature 'Splc' missing)")
    width, height, size = struct.unpack_from("<HHI", blob, 4)
    if blob[25] != COMPRESSION_ERLE:
        raise ValueError(f"unsupported splash compression {blob[25]}")
    if len(blob) < 48 + size:
        raise ValueError(f"splash image truncated: {len(blob) - 48} of {size} bytes")
    return erle_decode(blob[48:48 + size], width, height)
