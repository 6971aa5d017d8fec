"""Lenslet residuals measured honestly: lenslets cut by the exposed area and shaded ones named apart,
centres measured by their edges (independent of the centroid fit), with the measure's own bias on a
lattice of known centres."""

from __future__ import annotations

import numpy as np
import pytest

from napari_vlfe.core import paper_60x_setup
from napari_vlfe.core.imaging.calibration import calibrate_lenslet_grid, exposed_area
from napari_vlfe.core.imaging.forward import synthetic_microsphere_sample
from napari_vlfe.core.imaging.lenslet_residuals import lenslet_quality
from napari_vlfe.core.imaging.pipeline import open_raw_lightfield


@pytest.mark.parametrize("rotation_deg, pitch_px", [(0.0, None), (0.7, 21.3)])
def test_the_edge_measure_finds_known_centres(rotation_deg, pitch_px):
    """The forward model's white frame, its true lattice: every lenslet's edge-midpoint centre within
    0.1 px of the truth (the measure's own error: 0.03 px straight, 0.06 px at 0.7 deg)."""
    side = paper_60x_setup().imaging
    sample = synthetic_microsphere_sample(side, (20, 24), seed=None, rotation_deg=rotation_deg, lenslet_pitch_px=pitch_px)
    quality = lenslet_quality(sample.white, sample.lenslet_grid, sample.dark)
    assert quality.count("measured") == 20 * 24
    p99, worst = quality.edge_stats()
    assert worst <= 0.1
    # and the fitted grid, measured this way, is as close
    grid = calibrate_lenslet_grid(sample.white, sample.lenslet_grid.pitch_px, dark=sample.dark)
    assert lenslet_quality(sample.white, grid, sample.dark).edge_stats()[1] <= 0.15


@pytest.fixture(scope="module")
def guv():
    from napari_vlfe import sample_data_dir

    return open_raw_lightfield(sample_data_dir() / "guv" / "Lightfield_GUVExperim1.tif")


def test_black_borders_and_dust_are_named_and_left_out(guv):
    """The GUV white frame with 15 black columns on each side (as a camera wider than its image
    circle) and a dust speck: lenslets the borders cut are 'cut', the dusty one 'shaded', neither
    enters the fit's figures, and the report says so."""
    pitch = guv.setup.imaging.lenslet_pitch_px
    white, dark = guv.white.copy(), guv.dark
    clean = calibrate_lenslet_grid(white, pitch, dark=dark)
    white[:, :15], white[:, -15:] = dark[:, :15], dark[:, -15:]
    speck = (slice(200, 215), slice(200, 215))
    white[speck] = (dark[speck] + 0.3 * (white[speck].astype(float) - dark[speck])).astype(white.dtype)
    exposed = exposed_area(white, pitch, dark)
    assert not exposed[:, :8].any() and not exposed[:, -8:].any() and exposed[:, 30:-30].all()
    grid = calibrate_lenslet_grid(white, pitch, dark=dark)
    quality = lenslet_quality(white, grid, dark)
    assert quality.count("cut") == 2 * 28  # the first and last lenslet column
    assert quality.count("shaded") == 1
    assert grid.n_lenslets_fitted == quality.count("measured") == 784 - 57
    # the model is not pulled by the cut lenslets: the centres in the middle stay where they were
    inner = (slice(2, -2), slice(2, -2))
    assert np.abs(grid.centres_xy()[inner] - clean.centres_xy()[inner]).max() < 0.1
    summary = quality.summary()
    assert "56 cut by the exposed area" in summary and "1 shaded (dust)" in summary and "farthest at" in summary


def test_the_guv_grid_holds_by_its_edges(guv):
    grid = calibrate_lenslet_grid(guv.white, guv.setup.imaging.lenslet_pitch_px, dark=guv.dark)
    quality = lenslet_quality(guv.white, grid, guv.dark)
    p99, worst = quality.edge_stats()
    assert quality.count("measured") == 784 and worst <= 0.25 and p99 <= 0.2
    assert len(quality.worst(3)) == 3 and quality.worst(3)[0][4] == pytest.approx(worst)
    # the two centres of each lenslet image: the edge measure's deviation is their distance where the
    # model sits on the centroids
    apart = quality.disagreement_px()
    assert np.isfinite(apart).all() and apart.max() <= 0.3
    np.testing.assert_allclose(np.hypot(*(quality.edge_centres_xy - quality.centres_xy).transpose(2, 0, 1)),
                               quality.edge_deviation_px, atol=1e-9)


def test_hard_cases_stay_finite():
    side = paper_60x_setup().imaging
    sample = synthetic_microsphere_sample(side, (6, 6), seed=None)
    black = np.zeros_like(sample.white)
    quality = lenslet_quality(black, sample.lenslet_grid)
    assert quality.count("measured") == 0 and np.isnan(quality.edge_stats()).all()
    assert "0 lenslets measured" in quality.summary()
    with pytest.raises(ValueError, match="2D frame the grid was fitted on"):
        lenslet_quality(sample.white[:-3], sample.lenslet_grid)
