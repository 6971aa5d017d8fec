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
    grid = calibrate_lenslet_grid(sample.white)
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
