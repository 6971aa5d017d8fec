from pathlib import Path

import numpy as np
import pytest

from napari_vlfe.core.imaging.calibration import (
    LensletGrid,
    calibrate_lenslet_grid,
    load_lenslet_grid,
    save_lenslet_grid,
)
from napari_vlfe.core.imaging.forward import synthetic_microsphere_sample
from napari_vlfe.core.imaging.raw_io import read_lfc


def test_guv_white_image_matches_napari_lf(guv_frames, guv_dir):
    grid = calibrate_lenslet_grid(guv_frames["white"], 100 / 6.5, dark=guv_frames["dark"])
    # napari-LF 0.1.7's own calibration of this white image: 15.40 px, -0.116 degrees
    assert grid.pitch_x_px == pytest.approx(15.40, abs=0.03)
    assert grid.pitch_y_px == pytest.approx(15.40, abs=0.03)
    assert grid.rotation_deg == pytest.approx(-0.12, abs=0.05)
    lfc = read_lfc(guv_dir / "Calibration_GUVExperim1-10.lfc")
    assert grid.pitch_x_px == pytest.approx(lfc.pitch_x_px, abs=0.03)
    assert grid.pitch_y_px == pytest.approx(lfc.pitch_y_px, abs=0.03)
    assert grid.rotation_deg == pytest.approx(lfc.rotation_deg, abs=0.02)
    assert grid.residual_px < 0.25
    assert grid.n_lenslets_fitted > 0.9 * grid.n_s * grid.n_t


def test_without_nominal_pitch_too(guv_frames):
    grid = calibrate_lenslet_grid(guv_frames["white"])
    assert grid.pitch_px == pytest.approx(15.40, abs=0.03)


@pytest.mark.parametrize("pitch, rotation", [(16.89, 0.3), (11.3, -1.5), (21.0, 0.0)])
def test_recovers_synthetic_lattice(small_side, pitch, rotation):
    sample = synthetic_microsphere_sample(small_side, (18, 18), lenslet_pitch_px=pitch, rotation_deg=rotation)
    # the lattice alone (this frame has no distortion; its lenslet images touch, which biases the
    # centroids of the array's outermost lenslets that a warp would follow)
    grid = calibrate_lenslet_grid(sample.white, distortion_degree=0, local_sigma=None)
    truth = sample.lenslet_grid
    assert grid.pitch_x_px == pytest.approx(pitch, abs=0.005)
    assert grid.rotation_deg == pytest.approx(rotation, abs=0.02)
    assert np.allclose(grid.centres_xy()[0, 0], truth.centres_xy()[0, 0], atol=0.05)
    assert (grid.n_t, grid.n_s) == (truth.n_t, truth.n_s)


def test_robust_to_vignetting_dim_edges_and_dead_lenslets(small_side):
    sample = synthetic_microsphere_sample(small_side, (20, 20), lenslet_pitch_px=15.4, rotation_deg=-0.12)
    white = sample.white.astype(np.float64) - 100
    h, w = white.shape
    yy, xx = np.mgrid[0:h, 0:w]
    white *= np.exp(-(((yy - h / 2) ** 2 + (xx - w / 2) ** 2) / (0.6 * w) ** 2))  # strong vignetting
    centres = sample.lenslet_grid.centres_xy().reshape(-1, 2)
    rng = np.random.default_rng(1)
    for cx, cy in centres[rng.choice(len(centres), 8, replace=False)]:  # 8 dead lenslets
        white[int(cy) - 7:int(cy) + 8, int(cx) - 7:int(cx) + 8] = 0
    white += rng.normal(0, 5, white.shape)
    grid = calibrate_lenslet_grid(white, 15.4)
    assert grid.pitch_px == pytest.approx(15.4, abs=0.01)
    assert grid.rotation_deg == pytest.approx(-0.12, abs=0.03)


def test_save_and_reload(tmp_path, guv_frames):
    grid = calibrate_lenslet_grid(guv_frames["white"], 15.38)
    path = save_lenslet_grid(grid, tmp_path / "grid.json")
    again = load_lenslet_grid(path)
    assert again == grid


def test_load_rejects_other_json(tmp_path):
    (tmp_path / "x.json").write_text('{"format": "other"}')
    with pytest.raises(ValueError, match="napari-vlfe/lenslet-grid"):
        load_lenslet_grid(tmp_path / "x.json")


def test_no_grid_in_noise():
    noise = np.random.default_rng(0).normal(100, 10, (300, 300))
    with pytest.raises(ValueError, match="no lenslet grid found"):
        calibrate_lenslet_grid(noise, 15.0)


@pytest.mark.parametrize("image, message", [
    (np.ones((200, 200)), "constant"),
    (np.ones((5, 5)), "too small"),
    (np.ones((10, 10, 3)), "2D image"),
])
def test_bad_white_images(image, message):
    with pytest.raises(ValueError, match=message):
        calibrate_lenslet_grid(image)


def test_nan_pixels_rejected(guv_frames):
    white = guv_frames["white"].astype(np.float32)
    white[10, 10] = np.nan
    with pytest.raises(ValueError, match="NaN or inf"):
        calibrate_lenslet_grid(white)


def test_dark_of_other_shape_rejected(guv_frames):
    with pytest.raises(ValueError, match="dark must have the white image's shape"):
        calibrate_lenslet_grid(guv_frames["white"], dark=np.zeros((10, 10)))


def test_regular_grid_is_whole_lenslets_only():
    grid = LensletGrid.regular(10.0, (100, 100))
    centres = grid.centres_xy()
    assert centres[..., 0].min() - 5 >= -0.5 and centres[..., 0].max() + 5 <= 99.5


def test_recovers_a_known_warp(small_side):
    """A white frame rendered through a lattice bent by a known cubic warp (up to 3.5 px at the
    corners, a fifth of a lenslet) and noise: every fitted centre within 0.05 px of the true one.
    Each lenslet's image is its pupil, 80 % of the lenslet wide, with dark gaps as in real arrays."""
    from dataclasses import replace

    from napari_vlfe.core.imaging.lightfield import LightField, encode_raw
    from napari_vlfe.core.optics.rays import pupil_mask

    pitch, n = 15.4, 30
    sample = synthetic_microsphere_sample(small_side, (n, n), lenslet_pitch_px=pitch, rotation_deg=0.3,
                                          image_shape=(int(n * pitch * 1.01) + 14, int(n * pitch * 1.01) + 14))
    # monomials a^i b^j in the order (0,0) (0,1) (0,2) (0,3) (1,0) (1,1) (1,2) (2,0) (2,1) (3,0)
    warp_x = (0.0, 0.3, 0.0, 0.0, 0.0, 0.0, 0.8, 0.0, 0.0, 1.5)  # 0.3 b + 0.8 a b^2 + 1.5 a^3
    warp_y = (0.0, 0.0, 0.0, 1.5, 0.0, 0.0, 0.0, 0.0, 0.8, 0.0)  # 1.5 b^3 + 0.8 a^2 b
    truth = replace(sample.lenslet_grid, warp_degree=3, warp_x=warp_x, warp_y=warp_y)
    shift = np.hypot(*truth.warp_table().reshape(-1, 2).T)
    assert 3.0 < shift.max() < 4.0
    m = max(1, int(round(pitch)))
    radius = np.hypot(*np.meshgrid((np.arange(m) + 0.5) / m * 2 - 1, (np.arange(m) + 0.5) / m * 2 - 1))
    disc = np.broadcast_to((radius <= 0.8)[:, :, None, None], (m, m, n, n)).astype(np.float32)
    white = encode_raw(LightField(disc, small_side, pupil_mask(m, m)), truth, sample.white.shape)
    white = 20000 * white / white.max() + np.random.default_rng(0).normal(0, 20, white.shape)
    straight = calibrate_lenslet_grid(white, pitch, distortion_degree=0, local_sigma=None)
    grid = calibrate_lenslet_grid(white, pitch)
    true_centres = truth.centres_xy().reshape(-1, 2)

    def worst(fitted):
        centres = fitted.centres_xy().reshape(-1, 2)
        nearest = np.min(np.hypot(*(centres[:, None, :] - true_centres[None, :, :]).transpose(2, 0, 1)), axis=1)
        return nearest.max()

    assert worst(straight) > 1.5  # one straight lattice misses the corners
    assert worst(grid) < 0.05
    assert grid.centroid_max_px < 0.1 and grid.n_lenslets_fitted >= 0.95 * n * n


def test_warp_survives_saving(tmp_path, guv_frames):
    grid = calibrate_lenslet_grid(guv_frames["white"], 15.38, dark=guv_frames["dark"])
    assert grid.has_warp and grid.centroid_max_px < 0.5
    back = load_lenslet_grid(save_lenslet_grid(grid, tmp_path / "grid.json"))
    assert np.allclose(back.centres_xy(), grid.centres_xy(), atol=1e-4)
    assert back.centroid_p99_px == pytest.approx(grid.centroid_p99_px)


SEA_URCHIN = Path(__file__).resolve().parents[2] / "data" / "napari-lf-seaurchin"


@pytest.fixture(scope="module")
def sea_urchin_frames():
    import tifffile

    return tifffile.imread(SEA_URCHIN / "radiometry_frame.tif"), tifffile.imread(SEA_URCHIN / "dark_frame.tif")


def test_sea_urchin_distortion(sea_urchin_frames):
    """napari-LF's distorted sea-urchin array (2048 x 2048, 17.2 px lenslets): pitch and rotation as
    napari-LF's calibration (17.20 px, 0.178 deg); a straight lattice leaves the centroids of whole,
    lit lenslets up to 2.5-2.8 px away; lattice + cubic warp + local correction brings the 99th
    percentile under the 0.3 px target. The largest deviation stays above the 0.5 px target: single
    lenslets up to 0.65 px off their smoothed neighbourhood, which no smooth warp follows."""
    white, dark = sea_urchin_frames
    straight = calibrate_lenslet_grid(white, 17.2, dark=dark, distortion_degree=0, local_sigma=None)
    grid = calibrate_lenslet_grid(white, 17.2, dark=dark)
    assert grid.pitch_px == pytest.approx(17.20, abs=0.01) and grid.rotation_deg == pytest.approx(0.178, abs=0.01)
    assert straight.centroid_max_px > 2.0 and straight.centroid_p99_px > 1.0
    assert grid.n_lenslets_fitted > 13_000
    assert grid.centroid_p99_px <= 0.3
    assert grid.centroid_max_px < 0.7


def test_guv_distortion_targets(guv_frames):
    """GUV (28 x 28 lenslets): 99th percentile <= 0.3 px and largest <= 0.5 px."""
    grid = calibrate_lenslet_grid(guv_frames["white"], 15.38, dark=guv_frames["dark"])
    assert grid.centroid_p99_px <= 0.3 and grid.centroid_max_px <= 0.5
