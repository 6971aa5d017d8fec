import math

import numpy as np
import pytest

from napari_vlfe.core.metrics import contrast_ratio, format_contrast


def test_one_rule_for_unlit_cases():
    assert contrast_ratio(2.0, 0.5) == 4.0
    assert contrast_ratio(1.0, 0.0) == math.inf  # E lit, N dark
    assert contrast_ratio(0.0, 0.0) == 0.0  # nothing lit: no contrast, not infinite
    assert contrast_ratio(0.0, 3.0) == 0.0
    assert format_contrast(math.inf) == "inf (N dark)" and format_contrast(0.0) == "0 (E dark)"
    assert format_contrast(4.0) == "4.000"


@pytest.mark.parametrize("e, n", [(float("nan"), 1.0), (1.0, float("inf")), (-1.0, 1.0), (1.0, -0.5)])
def test_not_amounts_of_light_are_refused(e, n):
    with pytest.raises(ValueError, match="finite and >= 0"):
        contrast_ratio(e, n)


def _ring_plane(radius_um, membrane_fwhm_um, dx_um=0.2, size=161):
    yy, xx = (np.indices((size, size)) - (size - 1) / 2) * dx_um
    r = np.hypot(yy, xx)
    sigma = membrane_fwhm_um / 2.3548
    return np.exp(-((r - radius_um) ** 2) / (2 * sigma**2)) + 0.05


def test_membrane_fwhm_of_a_gaussian_ring():
    from napari_vlfe.core.metrics import membrane_fwhm, ring_centre_radius

    plane = _ring_plane(10.0, 1.5)
    centre, radius = ring_centre_radius(plane, 0.2)
    assert centre == pytest.approx((80, 80), abs=0.5)
    assert radius == pytest.approx(10.0, abs=0.2)
    assert membrane_fwhm(plane, 0.2, centre, radius) == pytest.approx(1.5, rel=0.05)
    # an empty window (no membrane) gives NaN, not a number made up
    assert np.isnan(membrane_fwhm(np.ones((50, 50)), 0.2, (25, 25), 3.0))


def test_axial_spot_length_of_gaussian_spots():
    from napari_vlfe.core.metrics import axial_spot_length

    z, y, x = np.indices((41, 60, 60)).astype(float)
    volume = np.zeros((41, 60, 60))
    fwhm_z_um, dz = 3.0, 0.25
    sigma_z = fwhm_z_um / 2.3548 / dz
    for cz, cy, cx, b in [(20, 15, 15, 1.0), (18, 40, 20, 0.8), (23, 30, 45, 0.9)]:
        volume += b * np.exp(-((z - cz) ** 2) / (2 * sigma_z**2) - ((y - cy) ** 2 + (x - cx) ** 2) / 8.0)
    assert axial_spot_length(volume, (dz, 0.3, 0.3), n_spots=3) == pytest.approx(fwhm_z_um, rel=0.05)


def test_lattice_artefact_sees_only_the_lattice():
    from napari_vlfe.core.metrics import lattice_artefact

    yy, xx = np.indices((84, 84))
    lattice = np.cos(2 * np.pi * xx / 3) + np.cos(2 * np.pi * yy / 3)
    assert lattice_artefact(lattice + 5, 3) == pytest.approx(1.0, abs=1e-9)
    blob = np.exp(-((yy - 40) ** 2 + (xx - 44) ** 2) / 50.0)
    assert lattice_artefact(blob, 3) < 1e-3
    mixed = blob + 0.1 * lattice
    assert 0 < lattice_artefact(mixed, 3) < 1
    with pytest.raises(ValueError, match="voxels_per_lenslet"):
        lattice_artefact(blob, 1)


def test_projection_correlation_registers_and_resamples():
    from scipy import ndimage

    from napari_vlfe.core.metrics import projection_correlation

    rng = np.random.default_rng(1)
    reference = ndimage.gaussian_filter(rng.random((4, 90, 96)), (0, 3, 3))
    # ours: the same scene on voxels 1.5x larger, shifted by 4 voxels of the reference
    ours = ndimage.zoom(np.roll(reference, (7, -5), axis=(1, 2)), (1, 1 / 1.5, 1 / 1.5), order=1)
    assert projection_correlation(ours, 0.6, reference, 0.4) > 0.9
    unrelated = ndimage.gaussian_filter(rng.random((4, 60, 64)), (0, 2, 2))
    assert abs(projection_correlation(unrelated, 0.6, reference, 0.4)) < 0.5


def test_thinnest_membrane_of_a_volume():
    from napari_vlfe.core.metrics import thinnest_membrane_fwhm

    volume = np.stack([_ring_plane(10.0, w) for w in (3.0, 1.2, 2.0)])
    assert thinnest_membrane_fwhm(volume, (1.0, 0.2, 0.2)) == pytest.approx(1.2, rel=0.05)
    with pytest.raises(ValueError, match="volume"):
        thinnest_membrane_fwhm(volume[0], (0.2, 0.2))
