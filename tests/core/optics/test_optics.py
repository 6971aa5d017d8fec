"""The paper's sampling numbers (Discussion; Table 1) and the laws behind them."""

import numpy as np
import pytest

from napari_vlfe.core.optics.rays import ray_direction_sines
from napari_vlfe.core.optics.sampling import MicrolensArray, Objective, OpticalSide, PixelDevice


def test_paper_fig4_sampling_m125(paper_40x_side):
    s = paper_40x_side(125.0).sampling()
    assert s.sparrow_spot_um == pytest.approx(9.3, abs=0.01)
    assert s.directions == pytest.approx(9.12, abs=0.005)
    assert s.directions_limited_by == "pixel pitch p"
    assert s.depth_of_field_um == pytest.approx(2.9, abs=0.01)
    assert s.focusable_range_um == pytest.approx(22.2, abs=0.05)


def test_paper_sampling_m150(paper_40x_side):
    s = paper_40x_side(150.0).sampling()
    assert s.directions == pytest.approx(10.9, abs=0.06)
    assert s.depth_of_field_um == pytest.approx(3.37, abs=0.01)
    assert s.focusable_range_um == pytest.approx(31.74, abs=0.05)


@pytest.mark.parametrize(
    "mag, na, n, wavelength, d_table, s_table, f_table",
    [
        (20, 0.75, 1.0, 540, 22, 11.7, 235),  # Table 1, illumination, 20x/0.75 NA dry
        (60, 1.2, 1.33, 470, 22, 5.2, 105),  # Table 1, illumination, 60x/1.2 NA water
    ],
)
def test_table1_illumination_columns_within_3_percent(mag, na, n, wavelength, d_table, s_table, f_table):
    side = OpticalSide(
        Objective(mag, na, n), MicrolensArray(300, 300 * mag / (2 * na)), PixelDevice(13.7, 1024, 768, "dmd"),
        wavelength, name="illumination",
    )
    s = side.sampling()
    assert s.directions == pytest.approx(d_table, rel=0.03)
    assert s.depth_of_field_um == pytest.approx(s_table, rel=0.03)
    assert s.focusable_range_um == pytest.approx(f_table, rel=0.03)


def test_directions_switch_from_pixel_to_diffraction_limit():
    # A pixel pitch below the Sparrow spot: D is the diffraction limit m/o, not m/p.
    side = OpticalSide(Objective(60, 1.2, 1.33), MicrolensArray(250, 6250), PixelDevice(7.4, 2048, 2048), 505)
    s = side.sampling()
    assert s.directions == pytest.approx(250 / s.sparrow_spot_um)
    assert s.directions < s.pixels_per_lenslet
    assert s.directions_limited_by.startswith("diffraction")


def test_focusable_range_grows_with_square_of_directions(paper_40x_side):
    side = paper_40x_side()
    # F - S = D (D - 1) lambda n / (2 NA^2): the difference law of the two formulas.
    d = side.directions
    lam_n_over = side.wavelength_um * side.objective.immersion_index / (2 * side.objective.numerical_aperture**2)
    assert side.focusable_range_um() - side.depth_of_field_um() == pytest.approx(d * (d - 1) * lam_n_over)


def test_lateral_spacing_fov_and_matching_f_number():
    side = OpticalSide(Objective(60, 1.2, 1.35), MicrolensArray(100, 2500), PixelDevice(6.5, 436, 436), 593)
    s = side.sampling()
    assert s.lateral_sample_spacing_um == pytest.approx(100 / 60)
    assert s.field_of_view_um == pytest.approx((436 * 6.5 / 60, 436 * 6.5 / 60))
    assert s.lenslets == (28, 28)
    # The GUV microlenses (f/25) match the objective's image-side f-number M / (2 NA) = 25.
    assert s.objective_f_number == pytest.approx(25.0)
    assert s.microlens_f_number == pytest.approx(s.objective_f_number)
    assert s.matching_microlens_focal_length_um == pytest.approx(2500.0)


def test_ray_direction_sines_symmetric_and_inside_na():
    sines = ray_direction_sines(15, 1.2, 1.35)
    assert np.allclose(sines, -sines[::-1])
    assert np.all(np.abs(sines) < 1.2 / 1.35)
    assert sines[7] == 0.0
    # The outermost sample centre sits half a sample inside the pupil edge.
    assert sines[-1] == pytest.approx((1 - 1 / 15) * 1.2 / 1.35)


def test_default_depths_span_focusable_range_at_spacing_s(paper_40x_side):
    side = paper_40x_side()
    z = side.default_depths_um()
    assert np.allclose(np.diff(z), side.depth_of_field_um())
    assert z[-1] <= side.focusable_range_um() / 2 + 1e-9
    assert np.isclose(z.mean(), 0.0)


@pytest.mark.parametrize(
    "make, field",
    [
        (lambda: Objective(40, 1.0, 1.0), "numerical_aperture"),
        (lambda: Objective(40, 1.4, 1.33), "numerical_aperture"),
        (lambda: Objective(-40, 0.95, 1.0), "magnification"),
        (lambda: MicrolensArray(0, 100), "pitch_um"),
        (lambda: MicrolensArray(100, -1), "focal_length_um"),
        (lambda: PixelDevice(-6.5, 100, 100), "pixel_pitch_um"),
        (lambda: PixelDevice(6.5, 0, 100), "width_px"),
        (lambda: OpticalSide(Objective(40, 0.95), MicrolensArray(125, 2600), PixelDevice(13.7, 1024, 768), 0), "wavelength_nm"),
        (lambda: OpticalSide(Objective(40, 0.95), MicrolensArray(125, 2600), PixelDevice(13.7, 1024, 768), 0.47), "wavelength_nm"),
        (lambda: OpticalSide(Objective(40, 0.95), MicrolensArray(125, 2600), PixelDevice(13.7, 8, 768), 470), "device"),
    ],
)
def test_bad_optics_name_the_field(make, field):
    with pytest.raises(ValueError, match=field):
        make()


def test_ray_geometry_primitives_and_their_inverses():
    from napari_vlfe.core.optics.rays import (
        direction_index,
        lenslet_index,
        lenslet_offsets,
        pupil_coordinates,
        ray_direction_sines,
    )

    # DESIGN.md: 4 directions span the pupil symmetrically at its sample centres
    assert np.allclose(pupil_coordinates(4), [-0.75, -0.25, 0.25, 0.75])
    assert np.allclose(ray_direction_sines(4, 1.2, 1.33), np.array([-0.75, -0.25, 0.25, 0.75]) * 1.2 / 1.33)
    assert np.allclose(direction_index(ray_direction_sines(7, 0.95, 1.0), 7, 0.95, 1.0), np.arange(7))
    assert np.allclose(lenslet_offsets(3, 2.5), [-2.5, 0.0, 2.5])
    assert np.allclose(lenslet_index(lenslet_offsets(6, 1.7), 6, 1.7), np.arange(6))
    with pytest.raises(ValueError, match="n_directions"):
        pupil_coordinates(0)


def test_ray_slopes_follow_the_2d_sine_condition():
    """DESIGN.md: dx/dz = kx / sqrt(1 - kx^2 - ky^2). Written here from spherical angles: sin(theta)
    is the length of (kx, ky), phi its azimuth, the lateral shift per um of depth tan(theta) along
    phi. The per-axis form kx / sqrt(1 - kx^2) is far off inside the NA."""
    from napari_vlfe.core.optics.rays import pupil_mask, ray_slopes

    n, na, n_imm = 22, 1.2, 1.33
    slope_y, slope_x = ray_slopes(n, n, na, n_imm)
    k = ((np.arange(n) + 0.5) / n * 2 - 1) * na / n_imm
    ky, kx = np.meshgrid(k, k, indexing="ij")
    inside = pupil_mask(n, n)
    theta = np.arcsin(np.where(inside, np.hypot(kx, ky), 0.0))  # corners outside the pupil exceed 1
    phi = np.arctan2(ky, kx)
    assert np.allclose(slope_x[inside], (np.tan(theta) * np.cos(phi))[inside], rtol=1e-12)
    assert np.allclose(slope_y[inside], (np.tan(theta) * np.sin(phi))[inside], rtol=1e-12)
    assert np.all(slope_x[~inside] == 0) and np.all(slope_y[~inside] == 0)
    per_axis = kx / np.sqrt(1 - kx**2)
    error = np.abs(per_axis - slope_x)[inside & (kx != 0)] / np.abs(slope_x[inside & (kx != 0)])
    assert np.median(error) > 0.05 and error.max() > 0.4  # 9.5 % median, 52 % at most at 60x/1.2 W, U = 22
