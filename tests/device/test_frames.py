import numpy as np
import pytest

from napari_vlfe.core.illumination.structured_light import gray_code_patterns
from napari_vlfe.core.optics.mla2 import Mla2Geometry, frame_to_mask, mask_to_frame, pattern_frames
from napari_vlfe.core.optics.presets import paper_60x_setup
from napari_vlfe.core.optics.rays import RayBundle
from napari_vlfe.device.frames import mask_to_bitplanes


@pytest.fixture(scope="module")
def geometry():
    ill = paper_60x_setup().illumination
    rays = RayBundle(ill, 22, 12, 16)
    return Mla2Geometry(rays, (12 * 22 + 10, 16 * 22 + 6), 22.0)  # integer pitch: every ray owns pixels


def test_round_trip_is_exact_on_the_lenslet_grid(geometry):
    rng = np.random.default_rng(0)
    mask = (rng.random(geometry.rays.shape) > 0.5).astype(np.float32)
    frame = mask_to_frame(mask, geometry)
    back, counts = frame_to_mask(frame, geometry)
    assert np.all(counts == 1)
    assert np.array_equal(back, mask)


def test_lenslet_inverts_directions(geometry):
    mask = np.zeros(geometry.rays.shape, np.float32)
    mask[:, 0] = 1  # direction u = 0 (towards -x)
    frame = mask_to_frame(mask, geometry)
    lit_columns = np.flatnonzero(frame.any(axis=0))
    centre = (frame.shape[1] - 1) / 2
    # u = 0 is lit by the right-most pixel column of every lenslet
    first_lenslet_right_edge = centre - (geometry.rays.n_s / 2 - 1) * 22
    assert lit_columns[0] == pytest.approx(first_lenslet_right_edge, abs=1.0)


def test_non_integer_pitch_and_rotation_stay_consistent():
    ill = paper_60x_setup().illumination
    rays = RayBundle.from_side(ill)
    geometry = Mla2Geometry(rays, (1080, 1920), ill.lenslet_pitch_px, rotation_deg=0.3)
    mask = np.zeros(rays.shape, np.float32)
    mask[10, 11, 17, 23] = 1
    frame = mask_to_frame(mask, geometry)
    back, counts = frame_to_mask(frame, geometry)
    owned = counts > 0
    assert np.array_equal(back[owned] > 0.5, mask[owned] > 0.5)


def test_bitplanes_reproduce_grey_levels(geometry):
    rng = np.random.default_rng(1)
    mask = rng.random(geometry.rays.shape).astype(np.float32)
    frames, weights = mask_to_bitplanes(mask, geometry, 6)
    shown = sum(w * frame_to_mask(f, geometry)[0] for f, w in zip(frames, weights))
    assert np.abs(shown - mask).max() <= 0.5 / 63 + 1e-6


def test_structured_light_patterns_as_frames(geometry):
    patterns, order = gray_code_patterns(geometry.rays)
    frames = pattern_frames(patterns[:3], geometry)
    assert frames.shape == (3,) + tuple(geometry.dmd_shape) and frames.dtype == bool


def test_bad_masks(geometry):
    with pytest.raises(ValueError, match="illumination light field"):
        mask_to_frame(np.zeros((2, 2, 2, 2)), geometry)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        mask_to_bitplanes(np.full(geometry.rays.shape, 2.0), geometry)
    with pytest.raises(ValueError, match="pitch_px"):
        Mla2Geometry(geometry.rays, (10, 10), 0.0)


def test_one_rule_from_mask_to_dmd_frames():
    from napari_vlfe.device.frames import mask_to_dmd_frames

    rays = RayBundle.from_side(paper_60x_setup().illumination)
    binary = np.zeros(rays.shape, np.float32)
    binary[:, :, 5, 7] = 1
    frames, exposures = mask_to_dmd_frames(binary, rays, exposure_us=2000)
    assert frames.shape == (1, 768, 1024) and exposures.tolist() == [2000]  # the set-up's DMD by default
    grey = binary * 0.5
    grey[0, 0, 5, 7] = 1.0
    frames, exposures = mask_to_dmd_frames(grey, rays, (1080, 1920), exposure_us=15 * 200, bit_depth=4)
    assert frames.shape == (4, 1080, 1920)
    assert exposures.tolist() == [200, 400, 800, 1600]  # binary-weighted, integer microseconds
    with pytest.raises(ValueError, match="least significant bit plane of 67 us.*>= 1568"):
        mask_to_dmd_frames(grey, rays, exposure_us=1000, bit_depth=4)  # round(1000 / 15) < 105 us
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        mask_to_dmd_frames(binary * 2, rays)
    with pytest.raises(ValueError, match="NaN"):
        mask_to_dmd_frames(np.full(rays.shape, np.nan, np.float32), rays)


def _light_by_hand(plane_us, level):
    """Microseconds a mirror at grey ``level`` is on: the exposures of the planes whose bit is set."""
    total = 0
    for b, duration in enumerate(plane_us):
        if (level >> b) & 1:
            total += int(duration)
    return total


def _sweep_exposures(bits):
    """Exposures that are not multiples of 2^bits - 1 (and a few that are), from the shortest the
    1-bit minimum allows (105 us least plane) up: 10,000 (the default), 6,677 and 27,029 (the
    outside check's cases), primes, and random ones."""
    levels = (1 << bits) - 1
    shortest = levels * 105 - levels // 2
    values = {shortest, shortest + 1, 10_000, 6_677, 27_029, 16_381, 65_537, 1_000_003, levels * 200}
    values |= set(np.random.default_rng(bits).integers(shortest, 200_000, 40).tolist())
    return sorted(v for v in values if v >= shortest)


@pytest.mark.parametrize("bits", [2, 4, 6, 8])
def test_grey_levels_get_their_share_of_any_exposure(bits):
    """For any exposure the planes add up to it (a fully-on mirror gets all of it), every grey level
    g gets g E / (2^B - 1) to within ceil(B / 2) us, and a mask value m shown at its nearest level is
    within half a level (LSB = E / (2^B - 1)) plus that rounding of m E, integrated by hand here."""
    from napari_vlfe.device.frames import bitplane_exposures_us

    levels = (1 << bits) - 1
    rounding_us = -(-bits // 2)
    values = np.concatenate([np.random.default_rng(7).random(2000), (np.arange(levels) + 0.5) / levels, [0.0, 1.0]])
    worst = 0.0
    for exposure in _sweep_exposures(bits):
        planes = bitplane_exposures_us(exposure, bits)
        assert planes.dtype.kind == "i" and len(planes) == bits and int(planes.sum()) == exposure
        assert planes.min() >= 105  # the controller's 1-bit minimum, from the shortest exposure up
        lsb = exposure / levels
        for level in range(levels + 1):
            assert abs(_light_by_hand(planes, level) - level * lsb) <= rounding_us
        for m in values:
            level = int(np.floor(m * levels + 0.5))
            error = abs(_light_by_hand(planes, level) - m * exposure)
            worst = max(worst, error / lsb)
            assert error <= 0.5 * lsb + rounding_us
    assert worst <= 0.5 + rounding_us / 105
    # the rule this replaces (lsb = E // (2^B - 1), planes lsb 2^b) fails the same check at 10,000 us:
    # its levels fall short in proportion, so a value just under a half level misses by more
    old = (10_000 // levels) * 2 ** np.arange(bits)
    old_worst = max(abs(_light_by_hand(old, int(np.floor(m * levels + 0.5))) - m * 10_000) for m in values)
    assert bits < 4 or old_worst > 0.5 * 10_000 / levels + rounding_us


def test_grey_mask_on_the_virtual_dmd_integrates_to_its_grey_levels():
    """The LUT read back from the controller carries exposures that add up to the asked 10,000 us
    (not a multiple of 63), each about E 2^k / 63, and each mirror's time-integrated light (summed
    over the frames the controller shows, weighted by the exposures it holds) is the mask's value
    times the full exposure within half a level plus 3 us of integer rounding."""
    from napari_vlfe.device import DLPC900Driver, VirtualBackend, VirtualDLPC900
    from napari_vlfe.device.frames import mask_to_dmd_frames

    rays = RayBundle.from_side(paper_60x_setup().illumination)
    mask = np.random.default_rng(3).random(rays.shape).astype(np.float32)
    device = VirtualDLPC900()
    full = 10_000
    with DLPC900Driver(backend=VirtualBackend(device)) as driver:
        frames, exposures = mask_to_dmd_frames(mask, rays, driver.dmd_shape, exposure_us=full, bit_depth=6)
        driver.upload_sequence(frames, exposure_us=exposures.tolist())
        driver.start()
        lut = [e.exposure_us for e in device.lut_entries()]
        shown = device.displayed_sequence()
    assert sum(lut) == full
    assert all(abs(e - full * 2**k / 63) <= 1 for k, e in enumerate(lut))
    geometry = Mla2Geometry.nominal(rays, (1080, 1920))
    light = sum(frame_to_mask(f, geometry)[0].astype(np.float64) * e for f, e in zip(shown, lut))
    seen = frame_to_mask(shown[0], geometry)[1] > 0
    assert seen.mean() > 0.5
    assert np.max(np.abs(light[seen] - mask[seen].astype(np.float64) * full)) <= 0.5 * full / 63 + 3


def test_shown_mask_weights_the_frames_by_their_exposure(geometry):
    """Two frames, the second a third of the exposure: each ray shows 2/3, 1/3, 1 or 0 by hand."""
    from napari_vlfe.core.optics.mla2 import shown_mask

    rays = geometry.rays
    a = np.zeros(rays.shape, np.float32)
    b = np.zeros(rays.shape, np.float32)
    a[3, 4, 2, 5] = a[5, 5, 1, 1] = 1.0
    b[5, 5, 1, 1] = b[6, 7, 3, 3] = 1.0
    frames = np.stack([mask_to_frame(a, geometry), mask_to_frame(b, geometry)])
    shown = shown_mask(frames, [2 / 3, 1 / 3], geometry)
    assert shown[3, 4, 2, 5] == pytest.approx(2 / 3) and shown[5, 5, 1, 1] == pytest.approx(1.0)
    assert shown[6, 7, 3, 3] == pytest.approx(1 / 3) and np.count_nonzero(shown) == 3
    with pytest.raises(ValueError, match="one weight each"):
        shown_mask(frames, [1.0], geometry)
    with pytest.raises(ValueError, match="one weight each"):
        shown_mask(frames[0], [1.0], geometry)
