"""The wave-optics light-field PSF against diffraction laws and the ray model's geometry."""

import math

import numpy as np
import pytest
from scipy import integrate, special

from napari_vlfe.core.imaging.wave_psf import (
    _sensor_image,
    _transfer_function,
    debye_field,
    debye_power,
    psf_extent_lenslets,
    wave_lightfield_psf,
)
from napari_vlfe.core.optics.rays import pupil_coordinates
from napari_vlfe.core.optics.setup_io import load_setup


@pytest.fixture(scope="module")
def guv_side(guv_dir):
    return load_setup(guv_dir / "setup.json").imaging


def test_debye_in_focus_is_airy_at_low_na():
    wavelength, na = 0.5, 0.1
    r = np.linspace(0.0, 12.0, 241)
    intensity = np.abs(debye_field(r, [0.0], na, 1.0, wavelength)[0]) ** 2
    intensity /= intensity[0]
    v = 2 * math.pi / wavelength * na * r
    airy = np.ones_like(v)
    airy[1:] = (2 * special.j1(v[1:]) / v[1:]) ** 2
    # sqrt(cos) differs from 1 by < 0.3 % at NA 0.1
    assert np.max(np.abs(intensity - airy)) < 3e-3
    # first dark ring at 0.61 lambda / NA
    first_zero = r[np.argmax(np.diff(intensity) > 0)]
    assert first_zero == pytest.approx(0.61 * wavelength / na, abs=r[1] - r[0])


def test_debye_on_axis_follows_the_sinc_law():
    # on axis, with uniform pupil weight: |U(0, z)|^2 ~ sinc^2(k z (1 - cos a) / 2); NA 0.1, n 1
    wavelength, na = 0.5, 0.1
    alpha = math.asin(na)
    k = 2 * math.pi / wavelength
    z = np.linspace(-150, 150, 301)
    intensity = np.abs(debye_field([0.0], z, na, 1.0, wavelength)[:, 0]) ** 2
    intensity /= intensity.max()
    arg = k * z * (1 - math.cos(alpha)) / 2
    law = np.sinc(arg / math.pi) ** 2
    assert np.max(np.abs(intensity - law)) < 5e-3
    # axial zeros at z = lambda / (1 - cos a)
    assert intensity[np.argmin(np.abs(z - wavelength / (1 - math.cos(alpha))))] < 5e-3


@pytest.mark.parametrize("z_um", [0.0, 2.0, -5.0])
def test_debye_power_is_the_same_through_every_plane(z_um):
    na, n, wavelength = 1.2, 1.35, 0.593
    r = np.linspace(0, 60, 24001)
    intensity = np.abs(debye_field(r, [z_um], na, n, wavelength)[0]) ** 2
    power = integrate.trapezoid(intensity * 2 * math.pi * r, r)
    # the Airy tails beyond 60 um carry < 0.5 %
    assert power == pytest.approx(debye_power(na, n, wavelength), rel=5e-3)


def test_psf_conserves_the_collected_light(guv_side):
    psf = wave_lightfield_psf(guv_side, 11, [-6.0, -2.0, 0.0, 3.0], supersample=2)
    totals = psf.data.sum(axis=(-1, -2), dtype=np.float64)
    assert np.all(psf.data >= 0) and np.all(np.isfinite(psf.data))
    # the angular spectrum step is unitary; the window clips only the far tails
    assert np.all((totals > 0.95) & (totals <= 1.0 + 1e-3))


def test_in_focus_point_lights_its_own_lenslet(guv_side):
    n = 15
    psf = wave_lightfield_psf(guv_side, n, [0.0], supersample=1)
    k = psf.n_lenslets
    image = psf.data[0, 0, 0].reshape(k, n, k, n)
    own = image[k // 2, :, k // 2, :]
    assert own.sum() / image.sum() > 0.85
    # the lenslet images the objective's pupil: the lit disk fills the lenslet (NA matched)
    lit = own > 0.1 * own.max()
    yy, xx = np.indices((n, n)) - (n - 1) / 2
    inside = np.hypot(yy, xx) <= n / 2 - 1
    assert lit[inside].mean() > 0.95


@pytest.mark.parametrize("z_um", [-6.0, 6.0])
def test_defocused_views_move_as_the_rays_do(guv_side, z_um):
    """Far from focus each pixel under a lenslet (one view) sees the point where its ray goes:
    lenslet index -z slope / d (the ray model's geometry, DESIGN.md): within 0.2 lenslet inside 70 %
    of the pupil, 0.5 out to 90 % (the pupil's edge diffracts, and edge pixels see part of it)."""
    n = 15
    psf = wave_lightfield_psf(guv_side, n, [z_um], supersample=1)
    k = psf.n_lenslets
    views = psf.data[0, 0, 0].reshape(k, n, k, n).transpose(1, 3, 0, 2)  # (v, u, t, s)
    slope_y, slope_x = guv_side.ray_slopes(n, n)
    d = guv_side.lateral_sample_spacing_um
    m = np.arange(k) - k // 2
    p = pupil_coordinates(n)
    rho = np.hypot(p[:, None], p[None, :])
    checked = 0
    for v in range(n):
        for u in range(n):
            view = views[v, u]
            if rho[v, u] > 0.9:
                continue
            t, s = np.unravel_index(int(np.argmax(view)), view.shape)
            # sub-lenslet peak by the centroid of the 3 x 3 lenslets around the brightest
            window = view[max(t - 1, 0):t + 2, max(s - 1, 0):s + 2]
            ty = m[max(t - 1, 0):t + 2]
            sx = m[max(s - 1, 0):s + 2]
            peak_y = (window.sum(axis=1) * ty).sum() / window.sum()
            peak_x = (window.sum(axis=0) * sx).sum() / window.sum()
            tolerance = 0.2 if rho[v, u] <= 0.7 else 0.5
            assert peak_y == pytest.approx(-z_um * slope_y[v, u] / d, abs=tolerance)
            assert peak_x == pytest.approx(-z_um * slope_x[v, u] / d, abs=tolerance)
            checked += 1
    assert checked > 100


def test_mirrored_offsets_equal_a_direct_computation(guv_side):
    """The PSFs of offsets derived by symmetry equal those computed for that offset directly."""
    n, s = 9, 3
    z = 2.5
    psf = wave_lightfield_psf(guv_side, n, [z], supersample=s)
    o = guv_side.objective
    h = int(psf_extent_lenslets(guv_side, [z])[0])
    q = psf.oversample
    step = guv_side.microlens_array.pitch_um / (n * q)
    width = (2 * h + 1) * n * q
    r_table = np.arange(0.0, math.sqrt(2) * (width * step / o.magnification) + 5, step / o.magnification / 4)
    field = debye_field(r_table, [z], o.numerical_aperture, o.immersion_index, guv_side.wavelength_um)[0]
    transfer = _transfer_function(width, step, guv_side.wavelength_um, guv_side.microlens_array.focal_length_um)
    d = guv_side.lateral_sample_spacing_um
    for a, b in [(2, 0), (1, 2), (2, 2)]:
        offset = ((a - 1) / s * d, (b - 1) / s * d)
        direct = _sensor_image(field, r_table, offset, h, guv_side, n, q, transfer)
        direct *= (step / o.magnification) ** 2 / debye_power(o.numerical_aperture, o.immersion_index,
                                                              guv_side.wavelength_um)
        derived = psf.data[0, a, b]
        pad = (derived.shape[0] - direct.shape[0]) // 2
        derived = derived[pad:derived.shape[0] - pad, pad:derived.shape[1] - pad]
        np.testing.assert_allclose(derived, direct, atol=2e-4 * direct.max(), rtol=2e-3)


def test_parameters_are_validated(guv_side):
    with pytest.raises(ValueError, match="n_pixels"):
        wave_lightfield_psf(guv_side, 0, [0.0])
    with pytest.raises(ValueError, match="supersample"):
        wave_lightfield_psf(guv_side, 9, [0.0], supersample=9)
    with pytest.raises(ValueError, match="depths_um"):
        wave_lightfield_psf(guv_side, 9, [np.nan])
    with pytest.raises(ValueError, match="numerical_aperture"):
        debye_field([0.0], [0.0], 1.5, 1.33, 0.5)
