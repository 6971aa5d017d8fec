"""The DLPC900 protocol against references this project did not write: the byte-level examples of
TI's DLPC900 Programmer's Guide (DLPU018, revision I/J, and its Japanese edition JAJU884I) and the
pattern images of an independent encoder (tests/data/dlpc900-golden, see its README)."""

from pathlib import Path

import numpy as np
import pytest

from napari_vlfe.device import protocol as p

GOLDEN = Path(__file__).resolve().parents[1] / "data" / "dlpc900-golden"
GOLDEN_NAMES = ["three_patterns_1920x1080", "twentyfour_patterns_1920x1080", "random24_61x37"]


def _hex(text: str) -> bytes:
    return bytes.fromhex(text.replace(" ", ""))


# --- DLPU018 1.2.2 / 1.2.3: the USB read and write transaction examples ----------------------------

def test_read_transaction_example_table_1_5_and_reply_table_1_6():
    # read the curtain colour (0x1100) with sequence 0x11: flags 0xC0, length 2, command LSB first
    assert p.build_message(0x1100, read=True, sequence=0x11) == _hex("C0 11 02 00 00 11")
    reply = _hex("C0 11 06 00 FF 01 FF 01 FF 01").ljust(64, b"\0")
    flags, sequence, length = p.parse_reply_header(reply)
    assert (flags, sequence, length) == (0xC0, 0x11, 6) and not flags & p.FLAG_ERROR
    assert reply[4:4 + length] == _hex("FF 01 FF 01 FF 01")


def test_write_transaction_example_table_1_7():
    # set the curtain colour to 511 in each colour, no reply wanted, sequence 0x12
    message = p.build_message(0x1100, _hex("FF 01 FF 01 FF 01"), reply=False, sequence=0x12)
    assert message == _hex("00 12 08 00 00 11 FF 01 FF 01 FF 01")


def test_long_messages_travel_in_64_byte_reports_with_one_header():
    # DLPU018 1.2.1: a command over 64 bytes takes several transfers; only the first has the header
    message = p.build_message(0x1A2B, bytes(range(70)))
    reports = p.split_reports(message)
    assert len(reports) == 2 and all(len(r) == 64 for r in reports)
    assert reports[0][:6] == _hex("40 00 48 00 2B 1A") and reports[1][:12] == bytes(range(58, 70))


def test_messages_over_the_512_byte_buffer_are_refused_before_traffic():
    # JAJU884I 1.2.1: the controller's command buffer holds at most 512 bytes
    assert len(p.build_message(0x1A2B, bytes(2 + p.MAX_IMAGE_CHUNK))) == 512
    with pytest.raises(ValueError, match="512-byte buffer"):
        p.build_message(0x1A2B, bytes(2 + p.MAX_IMAGE_CHUNK + 1))
    with pytest.raises(ValueError, match="16-bit"):
        p.build_message(0x1_0000)
    with pytest.raises(ValueError, match="one byte"):
        p.build_message(0x1A1B, sequence=256)
    with pytest.raises(ValueError, match="does not fit"):
        p.parse_message(bytes([0, 0, 50, 0, 0x1B, 0x1A]))


# --- DLPU018 2.4.4.3: the pattern LUT, its configuration and the image load -----------------------

@pytest.mark.parametrize("data, fields", [
    # "Image On-The-Fly Pattern Mode" example, steps 2 and 3
    ("00 00 C8 00 00 11 00 00 00 00 00 00",
     dict(index=0, exposure_us=200, dark_time_us=0, image_index=0, bit_position=0, bit_depth=1, clear_after=True,
          led=0b001)),
    ("01 00 90 01 00 23 00 00 00 00 00 08",
     dict(index=1, exposure_us=400, dark_time_us=0, image_index=0, bit_position=1, bit_depth=2, clear_after=True,
          led=0b010)),
    # "Pre-Stored Pattern Mode" example, steps 2 and 3
    ("00 00 C8 00 00 10 00 00 00 00 00 00",
     dict(index=0, exposure_us=200, dark_time_us=0, image_index=0, bit_position=0, bit_depth=1, clear_after=False,
          led=0b001)),
    ("01 00 90 01 00 21 00 00 00 00 00 08",
     dict(index=1, exposure_us=400, dark_time_us=0, image_index=0, bit_position=1, bit_depth=1, clear_after=True,
          led=0b010)),
])
def test_lut_definition_examples_byte_for_byte(data, fields):
    # Table "Pattern Display LUT Definition" (0x1A34): red is LED code 1, green 2 (bits 6:4 of byte 5)
    entry = p.PatternEntry.decode(_hex(data))
    assert {k: getattr(entry, k) for k in fields} == fields
    assert p.PatternEntry(**fields).encode() == _hex(data)


def test_lut_configuration_example_and_its_meaning():
    # both examples, step 4: "02 00 00 00 00 00" = two LUT entries, repeated indefinitely
    assert p.LutConfiguration.decode(_hex("02 00 00 00 00 00")) == p.LutConfiguration(2, 0)
    assert p.LutConfiguration.repeating(2).encode() == _hex("02 00 00 00 00 00")
    # bytes 5:2 count patterns to *display*, not repeats: three times through five entries is 15
    assert p.LutConfiguration.repeating(5, 3).encode() == _hex("05 00 0F 00 00 00")


def test_image_load_init_example_counts_the_header():
    # OTF example step 5: "00 00 A9 17 00 00": image 0, 6057 bytes = 6009 bytes of data + the 48-byte header
    index, size = __import__("struct").unpack("<HI", _hex("00 00 A9 17 00 00"))
    assert (index, size) == (0, 6009 + 48)
    blob = p.splash_image(p.pack_patterns(np.zeros((2, 4, 8), bool)))
    assert len(blob) == 48 + int.from_bytes(blob[8:12], "little")  # what 0x1A2A announces for our images


def test_pattern_entry_units_and_ranges():
    entry = p.PatternEntry(index=5, exposure_us=100_000, dark_time_us=250, image_index=3, bit_position=17,
                           wait_for_trigger=True, disable_trigger2=True)
    data = entry.encode()
    assert int.from_bytes(data[2:5], "little") == 100_000  # microseconds on the wire, not milliseconds
    assert data[5] & 0x80 and data[9] == 1 and p.PatternEntry.decode(data) == entry
    for bad, match in (({"exposure_us": 0}, "exposure_us"), ({"bit_position": 24}, "bit_position"),
                       ({"image_index": 256}, "image_index"), ({"exposure_us": 1 << 24}, "exposure_us")):
        args = dict(index=0, exposure_us=500, dark_time_us=0, image_index=0, bit_position=0) | bad
        with pytest.raises(ValueError, match=match):
            p.PatternEntry(**args)


# --- DLPU018 2.4.4.4: pattern images ---------------------------------------------------------------

def test_pattern_k_is_bit_k_of_the_pixel_and_patterns_0_to_7_travel_in_the_third_byte():
    frames = np.zeros((24, 1, 24), bool)
    for k in range(24):
        frames[k, 0, k] = True  # pixel k shows pattern k only
    image = p.pack_patterns(frames)
    value = (image[0, :, 0].astype(np.uint32) << 16) | (image[0, :, 1].astype(np.uint32) << 8) | image[0, :, 2]
    assert value.tolist() == [1 << k for k in range(24)]
    assert p.pack_patterns(frames[:1])[0, 0].tolist() == [0, 0, 1]  # a single pattern lights the third byte
    assert np.array_equal(p.unpack_patterns(image), frames)
    with pytest.raises(ValueError, match="24"):
        p.pack_patterns(np.zeros((25, 2, 2)))


def test_header_is_table_2_109():
    blob = p.splash_image(p.pack_patterns(np.ones((1, 6, 200), bool)))
    header = blob[:48]
    assert header[:4] == _hex("53 70 6C 64")  # "Spld"
    assert int.from_bytes(header[4:6], "little") == 200 and int.from_bytes(header[6:8], "little") == 6
    assert int.from_bytes(header[8:12], "little") == len(blob) - 48
    assert header[12:20] == b"\xff" * 8 and header[20:24] == bytes(4)
    assert header[24:27] == _hex("00 02 01") and header[27:] == bytes(21)


def test_enhanced_rle_example_table_2_113():
    # JAJU884I Table 2-113 (enhanced RLE), read as the golden streams and mcSIM read two-byte counts:
    # 0x82 0x01 = (0x82 & 0x7F) | (0x01 << 7) = 130 (the edition's "513" fits no two-byte reading)
    stream = _hex("03 040506 05 777777 00 03 040506 070809 0A0B0C 82 01 789ABC 00 00 01 010203 00 01 09 00 01 00")
    line1 = ["040506"] * 3 + ["777777"] * 5 + ["040506", "070809", "0A0B0C"] + ["789ABC"] * 130
    image = p.erle_decode(stream, len(line1), 2, complete=False)  # the example stops in line 2
    assert [bytes(px).hex().upper() for px in image[0]] == line1
    expected2 = ["010203", "040506", "040506"] + ["777777"] * 5 + ["040506", "070809"]
    assert [bytes(px).hex().upper() for px in image[1, :10]] == expected2
    assert not image[1, 10:].any()
    with pytest.raises(ValueError, match="fills 1 of 2 lines"):
        p.erle_decode(stream, len(line1), 2)


def test_rle_example_table_2_111():
    # DLPU018 Table 2-111 (plain RLE), its compressed rows in order; the "end-of-line padding" row
    # (three black pixels) is what the end-of-line code leaves in a 16-pixel line
    stream = _hex("03 040506 05 777777 00 03 040506 070809 0A0B0C 02 789ABC 00 00 07 1D1E1F 06 212223 00 01")
    image = p.rle_decode(stream, 16, 2, complete=False)
    line1 = ["040506"] * 3 + ["777777"] * 5 + ["040506", "070809", "0A0B0C"] + ["789ABC"] * 2 + ["000000"] * 3
    assert [bytes(px).hex().upper() for px in image[0]] == line1
    assert [bytes(px).hex().upper() for px in image[1, :13]] == ["1D1E1F"] * 7 + ["212223"] * 6


def _golden(name):
    blob = (GOLDEN / f"{name}.splash").read_bytes()
    stored = np.load(GOLDEN / f"{name}_patterns.npz")
    patterns = np.unpackbits(stored["patterns"], axis=-1, count=int(stored["shape"][-1])).astype(bool)
    assert patterns.shape == tuple(stored["shape"])
    return blob, patterns


@pytest.mark.parametrize("name", GOLDEN_NAMES)
def test_golden_streams_decode_to_exactly_their_patterns(name):
    blob, patterns = _golden(name)
    image = p.parse_splash(blob)
    assert np.array_equal(p.unpack_patterns(image, patterns.shape[0]), patterns)
    assert not p.unpack_patterns(image)[patterns.shape[0]:].any()  # unused bits are dark


@pytest.mark.parametrize("name", GOLDEN_NAMES)
def test_our_encoding_of_the_golden_patterns_decodes_back_and_is_no_larger(name):
    blob, patterns = _golden(name)
    ours = p.splash_image(p.pack_patterns(patterns))
    assert np.array_equal(p.unpack_patterns(p.parse_splash(ours), patterns.shape[0]), patterns)
    assert len(ours) <= len(blob)
    # and the independent stream, re-encoded by us, carries the same bytes per pixel
    assert np.array_equal(p.parse_splash(ours), p.parse_splash(blob))


def test_streams_without_end_of_line_codes_decode():
    # TI's SDK and mcSIM write lines that end when their width is reached (no 0x00 0x00)
    stream = _hex("04 000001 00 01 04 00 01 00")  # line 1: four pixels of pattern 0; line 2: copy
    image = p.erle_decode(stream, 4, 2)
    assert image[..., 2].tolist() == [[1, 1, 1, 1], [1, 1, 1, 1]]
    with_eol = _hex("04 000001 00 00 00 01 04 00 00 00 01 00")
    assert np.array_equal(p.erle_decode(with_eol, 4, 2), image)


def test_uncompressed_runs_beat_repeats_on_random_pixels():
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (37, 61, 3), dtype=np.uint8)
    encoded = p.erle_encode(image)
    assert np.array_equal(p.erle_decode(encoded, 61, 37), image)
    # a pixel as a repeat of one costs 4 bytes; in an uncompressed run 3 plus the run's 3-byte code
    assert len(encoded) <= 37 * (3 + 61 * 3) + 3


@pytest.mark.parametrize("kind", ["random", "blocks", "blank", "stripes", "shifted"])
def test_erle_round_trip(kind):
    rng = np.random.default_rng(1)
    if kind == "random":
        frames = rng.random((24, 40, 300)) > 0.5
    elif kind == "blocks":
        frames = np.kron(rng.random((24, 4, 15)) > 0.5, np.ones((10, 20))).astype(bool)
    elif kind == "blank":
        frames = np.zeros((3, 40, 300), bool)
    elif kind == "stripes":
        frames = np.tile(np.arange(300) % 7 == 0, (5, 40, 1))
    else:  # lines that repeat the line above in part: the copy code's case
        base = rng.random((1, 1, 300)) > 0.5
        frames = np.repeat(base, 40, axis=1)
        frames[0, ::3, 100:140] = ~frames[0, ::3, 100:140]
    image = p.pack_patterns(frames)
    encoded = p.erle_encode(image)
    assert np.array_equal(p.erle_decode(encoded, 300, 40), image)
    if kind == "blank":
        # one repeat of 300 (two-byte count + pixel), 39 whole-line copies (0x00 0x01 + two-byte count), end
        assert len(encoded) == 5 + 39 * 4 + 3


def test_corrupt_streams_are_clear_errors():
    image = p.pack_patterns(np.ones((1, 6, 200), bool))
    blob = p.splash_image(image)
    with pytest.raises(ValueError, match="signature"):
        p.parse_splash(b"Splc" + blob[4:])  # the first version's signature
    with pytest.raises(ValueError, match="truncated|ends before"):
        p.parse_splash(blob[:60])
    with pytest.raises(ValueError, match="compression"):
        p.parse_splash(blob[:25] + b"\x07" + blob[26:])
    with pytest.raises(ValueError, match="ends before"):
        p.erle_decode(p.erle_encode(image)[:-3], 200, 6)
    with pytest.raises(ValueError, match="overflows"):
        p.erle_decode(_hex("09 000001 00 01 00"), 8, 1)
    with pytest.raises(ValueError, match="first line"):
        p.erle_decode(_hex("00 01 04 00 01 00"), 4, 1)
