"""The rays mode: Richardson-Lucy on the light field with the ray model. Its operator pair, and that
it separates depths: on a synthetic thick sample with known depths, and on the real sea urchin."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from napari_vlfe.core import paper_60x_setup
from napari_vlfe.core.imaging.forward import project_volume, synthetic_microsphere_sample
from napari_vlfe.core.imaging.pipeline import open_raw_lightfield, reconstruct
from napari_vlfe.core.imaging.ray_deconvolution import RayLightFieldModel, ray_richardson_lucy

URCHIN = Path(__file__).resolve().parents[2] / "data" / "napari-lf-seaurchin" / "light_field.tif"


def _separation(volume: np.ndarray, border: float = 0.1) -> list[float]:
    """Correlation of every pair of planes two or more apart, a ``border`` share cut from each side."""
    z, y, x = volume.shape
    cy, cx = int(y * border), int(x * border)
    flat = volume[:, cy:y - cy, cx:x - cx].reshape(z, -1)
    return [float(np.corrcoef(flat[i], flat[j])[0, 1]) for i in range(z) for j in range(i + 2, z)]


def test_forward_and_back_projection_are_transposes():
    """<H x, r> = <x, H^T r> on random data: RL's update needs the true adjoint."""
    side = paper_60x_setup().imaging
    sample = synthetic_microsphere_sample(side, (9, 11), seed=None, n_directions=7)
    model = RayLightFieldModel(sample.lightfield, [-8.0, 0.0, 8.0])
    rng = np.random.default_rng(0)
    x = rng.random(model.volume_shape)
    r = rng.random((model.n_views, 9, 11))
    assert np.vdot(model.forward(x), r) == pytest.approx(np.vdot(x, model.adjoint(r)), rel=1e-6)  # float32 views
    # H is the forward model the simulator renders with (project_volume), restricted to the NA
    from napari_vlfe.core.grid import Volume

    rendered = project_volume(Volume(x.astype(np.float32), model.grid), side, (9, 11), 7)
    np.testing.assert_allclose(model.forward(x), rendered.data[model.aperture], rtol=1e-5, atol=1e-6)
    # and H^T M is the ray count refocusing divides by: at most the views inside the NA
    sensitivity = model.sensitivity()
    assert sensitivity.max() == pytest.approx(model.n_views, rel=1e-9)


def test_default_reconstruction_puts_objects_of_a_thick_sample_in_their_planes():
    """Spheres at five depths across the focusable range (+/-52 um), overlapping laterally, rendered on
    planes 2.5 um apart (finer than the reconstruction's 10 um) with Poisson and read noise: each
    sphere's peak lies in its own plane, and planes two or more apart correlate no more than 0.6."""
    side = paper_60x_setup().imaging
    objects = np.array([(-40, -12, -12), (-20, 10, -10), (0, 0, 12), (20, -10, 10), (40, 12, 0)], float)
    sample = synthetic_microsphere_sample(side, (32, 32), centres_um=objects, radii_um=8.0,
                                          depths_um=np.arange(-47.5, 47.6, 2.5), seed=1)
    planes = np.arange(-40.0, 40.1, 10.0)
    result = reconstruct(sample.raw, side, white=sample.white, dark=sample.dark, depths_um=planes)
    assert result.mode == "rays"
    zstack = result.zstack
    assert np.isfinite(zstack.data).all() and zstack.data.min() >= 0
    for z, y, x in objects:
        iy, ix = int(np.argmin(abs(zstack.grid.y_um - y))), int(np.argmin(abs(zstack.grid.x_um - x)))
        profile = zstack.data[:, iy - 1:iy + 2, ix - 1:ix + 2].max(axis=(1, 2))
        assert abs(planes[int(np.argmax(profile))] - z) <= 10.0, (z, profile)
    assert max(_separation(zstack.data, border=0.0)) <= 0.6


@pytest.mark.slow
def test_default_z_stack_of_the_sea_urchin_separates_depths():
    """napari-LF's sea-urchin frame (its metadata's 10 planes 5 um apart): planes two or more apart
    correlate 0.88 at most on average in the default (rays) mode; the paper's fast mode shows nearly
    the same picture on every plane (0.95 or more)."""
    sample = open_raw_lightfield(URCHIN)
    side = sample.setup.imaging
    rays = reconstruct(sample.raw, side, white=sample.white, dark=sample.dark, depths_um=sample.depths_um,
                       allow_outside_range=True)
    fast = reconstruct(sample.raw, side, white=sample.white, dark=sample.dark, depths_um=sample.depths_um,
                       lenslet_grid=rays.lenslet_grid, mode="fast", allow_outside_range=True)
    assert rays.mode == "rays" and np.isfinite(rays.zstack.data).all()
    assert np.mean(_separation(rays.zstack.data)) <= 0.88
    assert np.mean(_separation(fast.zstack.data)) >= 0.95


def test_hard_cases_stay_finite():
    """A dark light field, one plane, zero iterations, rays that see nothing: finite, non-negative."""
    side = paper_60x_setup().imaging
    sample = synthetic_microsphere_sample(side, (6, 6), seed=None, n_directions=5)
    lf = sample.lightfield
    dark = type(lf)(np.zeros_like(lf.data), lf.side, lf.aperture)
    for lightfield, depths, n_iter in ((dark, [0.0], 5), (lf, [0.0], 0), (lf, [-50.0, 50.0], 3),
                                       (lf, np.linspace(-40, 40, 9), 20)):
        volume = ray_richardson_lucy(lightfield, depths, n_iter, allow_outside_range=True)
        assert np.isfinite(volume.data).all() and volume.data.min() >= 0
    assert ray_richardson_lucy(dark, [0.0], 5).data.max() == 0
    float64 = ray_richardson_lucy(lf, [-5.0, 0.0, 5.0], 10).data
    float32 = ray_richardson_lucy(type(lf)(lf.data.astype(np.float64), lf.side, lf.aperture), [-5.0, 0.0, 5.0], 10).data
    np.testing.assert_allclose(float64, float32, rtol=1e-4, atol=1e-6 * float(float64.max()))
    with pytest.raises(ValueError, match="n_iter"):
        ray_richardson_lucy(lf, [0.0], -1)
    with pytest.raises(ValueError, match="supersample must be 1"):
        reconstruct(sample.raw, side, white=sample.white, dark=sample.dark, depths_um=[0.0], supersample=2)
