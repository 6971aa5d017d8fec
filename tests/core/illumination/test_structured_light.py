import numpy as np
import pytest

from napari_vlfe.core.illumination.structured_light import (
    Misalignment,
    capture_patterns,
    decode_calibration,
    fit_misalignment,
    gray_code_patterns,
    illumination_to_imaging,
    imaging_to_illumination,
    simulate_mirror_transport,
)
from napari_vlfe.core.optics.presets import paper_60x_setup
from napari_vlfe.core.optics.rays import RayBundle


@pytest.fixture(scope="module")
def bundles():
    setup = paper_60x_setup()
    return RayBundle(setup.illumination, 8, 10, 12), RayBundle(setup.imaging, 10, 14, 16)


def _calibrate(ill, img, misalignment):
    true = simulate_mirror_transport(ill, img, misalignment)
    patterns, order = gray_code_patterns(ill)
    captured = capture_patterns(true, patterns, noise=misalignment.noise)
    return true, decode_calibration(captured, order, ill, img)


def test_gray_code_pattern_set(bundles):
    ill, _ = bundles
    patterns, order = gray_code_patterns(ill)
    assert patterns.shape == (1 + 2 * len(order),) + ill.shape
    assert len(order) == 4 + 4 + 3 + 3  # ceil(log2) of 12, 10, 8, 8
    assert np.all(patterns[1::2] ^ patterns[2::2])  # every pattern comes with its inverse


def test_identical_sides_give_identity_after_angular_inversion():
    setup = paper_60x_setup()
    rays = RayBundle(setup.illumination, 6, 8, 9)
    _, cal = _calibrate(rays, rays, Misalignment())
    T = cal.matrix.toarray()
    assert np.allclose(T, np.diag(np.diag(T))) and np.all(np.diag(T) > 0)
    # what the camera saw was the mirrored ray: (v, u) -> (V-1-v, U-1-u)
    j = np.arange(rays.n_rays).reshape(rays.shape)
    assert np.array_equal(cal.decoded.reshape(rays.shape), j[::-1, ::-1])


def test_recovers_a_known_misalignment(bundles):
    ill, img = bundles
    known = Misalignment(shift_um=(3.0, -2.0), rotation_deg=2.0, scale=1.03, blur_lenslets=0.3, noise=0.01)
    true, cal = _calibrate(ill, img, known)
    found = fit_misalignment(cal)
    assert found.shift_um == pytest.approx(known.shift_um, abs=0.3)
    assert found.rotation_deg == pytest.approx(known.rotation_deg, abs=0.3)
    assert found.scale == pytest.approx(known.scale, abs=0.01)
    dominant = np.asarray(true.argmax(axis=1)).ravel()
    strong = np.asarray(true.max(axis=1).todense()).ravel() > 0.1 * true.max()
    ok = (cal.decoded >= 0) & strong
    assert np.mean(cal.decoded[ok] == dominant[ok]) > 0.95
    # different pitches: several imaging rays see one illumination ray (multi-mappings are kept)
    assert np.max(np.asarray((cal.matrix > 0).sum(axis=0)).ravel()) > 1


def test_masks_map_between_ray_spaces(bundles):
    ill, img = bundles
    true, cal = _calibrate(ill, img, Misalignment(shift_um=(1.0, 0.0)))
    ones = np.ones(img.shape, np.float32)
    mapped = imaging_to_illumination(ones, cal)
    seen = np.asarray(cal.matrix.sum(axis=0)).ravel().reshape(ill.shape) > 0
    assert np.allclose(mapped[seen], 1.0) and np.all(mapped[~seen] == 0)
    back = illumination_to_imaging(mapped, cal)
    assert back.shape == img.shape and back.min() >= 0
    # every imaging ray that decoded receives, through T, the light the true mirror transport gives it
    # with the whole DMD on (computed from the simulated optics, not from T)
    all_on = true @ np.ones(ill.n_rays)
    assert back.sum() == pytest.approx(all_on[cal.decoded >= 0].sum(), rel=1e-9)
    assert np.count_nonzero(back) == np.count_nonzero(cal.decoded >= 0)
    with pytest.raises(ValueError, match="rays"):
        imaging_to_illumination(np.ones(5), cal)


def test_bad_captures(bundles):
    ill, img = bundles
    _, order = gray_code_patterns(ill)
    with pytest.raises(ValueError, match="patterns"):
        decode_calibration(np.zeros((3, img.n_rays)), order, ill, img)
    bad = np.zeros((1 + 2 * len(order), img.n_rays))
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        decode_calibration(bad, order, ill, img)
