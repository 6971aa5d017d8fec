import numpy as np
import pytest

from napari_vlfe.device import protocol as p


def test_message_framing():
    message = p.build_message(0x1A1B, b"\x03", sequence=7)
    assert message[:6] == bytes([0x40, 7, 3, 0, 0x1B, 0x1A]) and message[6] == 3
    read = p.build_message(0x0100, read=True, sequence=255)
    assert read[0] & p.FLAG_READ and read[0] & p.FLAG_REPLY and read[1] == 255
    reports = p.split_reports(p.build_message(0x1A2B, bytes(504)))
    assert len(reports) == 8 and all(len(r) == 64 for r in reports)
    parsed = p.parse_message(b"".join(reports))
    assert parsed.command == 0x1A2B and len(parsed.data) == 504


def test_bad_framing():
    with pytest.raises(ValueError, match="16-bit"):
        p.build_message(0x1_0000)
    with pytest.raises(ValueError, match="one byte"):
        p.build_message(0x1A1B, sequence=256)
    with pytest.raises(ValueError, match="does not fit"):
        p.parse_message(bytes([0, 0, 50, 0, 0x1B, 0x1A]))


def test_pattern_entry_round_trip_and_units():
    entry = p.PatternEntry(index=5, exposure_us=100_000, dark_time_us=250, image_index=3, bit_position=17,
                           wait_for_trigger=True)
    data = entry.encode()
    assert len(data) == 12
    assert int.from_bytes(data[2:5], "little") == 100_000  # microseconds on the wire, not milliseconds
    assert p.PatternEntry.decode(data) == entry
    with pytest.raises(ValueError, match="exposure_us"):
        p.PatternEntry(index=0, exposure_us=0, dark_time_us=0, image_index=0, bit_position=0)
    with pytest.raises(ValueError, match="bit_position"):
        p.PatternEntry(index=0, exposure_us=500, dark_time_us=0, image_index=0, bit_position=24)


def test_pack_24_patterns_into_bits():
    rng = np.random.default_rng(0)
    patterns = rng.random((24, 8, 10)) > 0.5
    image = p.pack_patterns(patterns)
    assert image.shape == (8, 10, 3) and image.dtype == np.uint8
    assert np.array_equal(p.unpack_patterns(image), patterns)
    single = p.pack_patterns(patterns[:1])
    assert set(np.unique(single[..., 0])) <= {0, 1} and not single[..., 1:].any()
    with pytest.raises(ValueError, match="24"):
        p.pack_patterns(np.zeros((25, 2, 2)))


@pytest.mark.parametrize("kind", ["random", "blocks", "blank", "stripes"])
def test_erle_round_trip_and_reference(kind):
    rng = np.random.default_rng(1)
    if kind == "random":
        frames = rng.random((24, 40, 300)) > 0.5
    elif kind == "blocks":
        frames = np.kron(rng.random((24, 4, 15)) > 0.5, np.ones((10, 20))).astype(bool)
    elif kind == "blank":
        frames = np.zeros((3, 40, 300), bool)
    else:
        frames = np.tile(np.arange(300) % 7 == 0, (5, 40, 1))
    image = p.pack_patterns(frames)
    encoded = p.erle_encode(image)
    assert encoded == p._erle_encode_reference(image)
    assert np.array_equal(p.erle_decode(encoded, 300, 40), image)
    if kind == "blank":
        assert len(encoded) < 300  # one run, then copied lines


def test_splash_and_corrupt_streams():
    image = p.pack_patterns(np.ones((1, 6, 200), bool))
    blob = p.splash_image(image)
    assert blob[:4] == b"Splc" and np.array_equal(p.parse_splash(blob), image)
    with pytest.raises(ValueError, match="signature"):
        p.parse_splash(b"BM" + blob[2:])
    with pytest.raises(ValueError, match="truncated"):
        p.parse_splash(blob[:60])
    with pytest.raises(ValueError):
        p.erle_decode(p.erle_encode(image)[:-3], 200, 6)
