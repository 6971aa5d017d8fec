"""The wave-mode operator against a brute-force sum of shifted PSFs, and Richardson-Lucy with it."""

import numpy as np
import pytest

from napari_vlfe.core.imaging.lightfield import LightField
from napari_vlfe.core.imaging.wave_deconvolution import WaveLightFieldModel, wave_richardson_lucy
from napari_vlfe.core.imaging.wave_psf import wave_lightfield_psf
from napari_vlfe.core.metrics import scaled_relative_error
from napari_vlfe.core.optics.rays import pupil_mask
from napari_vlfe.core.optics.setup_io import load_setup


@pytest.fixture(scope="module")
def small_psf(guv_dir):
    side = load_setup(guv_dir / "setup.json").imaging
    return wave_lightfield_psf(side, 7, [-2.0, -0.5, 1.0], supersample=2)


def _brute_force_sensor(psf, volume, n_lenslets, margin):
    """Sum, voxel by voxel, of the PSF placed with its source lenslet at the voxel's: the sensor
    (T N, S N) of the field of view, written without the polyphase/FFT machinery."""
    n, k, ss = psf.n_pixels, psf.n_lenslets, psf.supersample
    t_fov, s_fov = n_lenslets
    sensor = np.zeros((t_fov * n, s_fov * n))
    n_z = volume.shape[0]
    for z in range(n_z):
        for iy in range(volume.shape[1]):
            for ix in range(volume.shape[2]):
                value = volume[z, iy, ix]
                if value == 0:
                    continue
                t_src, a = divmod(iy, ss)
                s_src, b = divmod(ix, ss)
                # source lenslet in field-of-view coordinates; the PSF's first lenslet row
                top = (t_src - margin - k // 2) * n
                left = (s_src - margin - k // 2) * n
                image = psf.data[z, a, b].astype(np.float64)
                y0, x0 = max(top, 0), max(left, 0)
                y1, x1 = min(top + k * n, t_fov * n), min(left + k * n, s_fov * n)
                if y0 >= y1 or x0 >= x1:
                    continue
                sensor[y0:y1, x0:x1] += value * image[y0 - top:y1 - top, x0 - left:x1 - left]
    return sensor


@pytest.mark.parametrize("extend", [True, False])
def test_forward_equals_the_sum_of_shifted_psfs(small_psf, extend):
    n = small_psf.n_pixels
    observed = pupil_mask(n, n)
    model = WaveLightFieldModel(small_psf, (5, 6), observed, extend=extend, white_corrected=False)
    rng = np.random.default_rng(3)
    volume = rng.random(model.volume_shape).astype(np.float32)
    volume[rng.random(volume.shape) < 0.6] = 0
    sensor = _brute_force_sensor(small_psf, volume, (5, 6), model.margin)
    expected = sensor.reshape(5, n, 6, n).transpose(1, 3, 0, 2)[observed]
    got = model.forward(volume)
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-5 * expected.max())


def test_adjoint_is_the_transpose(small_psf):
    n = small_psf.n_pixels
    model = WaveLightFieldModel(small_psf, (4, 5), pupil_mask(n, n))
    rng = np.random.default_rng(0)
    x = rng.random(model.volume_shape).astype(np.float32)
    y = rng.random((model.n_obs, 4, 5)).astype(np.float32)
    lhs = float(np.vdot(model.forward(x).astype(np.float64), y))
    rhs = float(np.vdot(x.astype(np.float64), model.adjoint(y)))
    assert lhs == pytest.approx(rhs, rel=1e-5)


def test_white_correction_divides_by_the_models_own_white(small_psf):
    n = small_psf.n_pixels
    observed = pupil_mask(n, n)
    raw = WaveLightFieldModel(small_psf, (6, 6), observed, white_corrected=False)
    corrected = WaveLightFieldModel(small_psf, (6, 6), observed)
    # a uniform in-focus plane through the corrected model is flat over the pixels under a lenslet
    z0 = int(np.argmin(np.abs(small_psf.depths_um)))
    plane = np.zeros(raw.volume_shape, dtype=np.float32)
    plane[z0] = 1.0
    interior = corrected.forward(plane)[:, 2:4, 2:4]
    assert interior.std() / interior.mean() < 1e-3
    assert raw.forward(plane)[:, 2:4, 2:4].std() / raw.forward(plane)[:, 2:4, 2:4].mean() > 0.02


def _lightfield(model, values, side):
    n = model.psf.n_pixels
    data = np.zeros((n, n, *model.n_lenslets), dtype=np.float32)
    data[model.observed] = values
    return LightField(data=data, side=side, aperture=pupil_mask(n, n))


def test_richardson_lucy_recovers_points_rendered_with_a_finer_psf(guv_dir):
    """Truth on a twice finer lateral grid and a finer PSF (not the operator that inverts it):
    the error against the truth falls with the iterations and the points come back in place."""
    side = load_setup(guv_dir / "setup.json").imaging
    n, depths = 9, [-2.0, 0.0, 2.0]
    fine = wave_lightfield_psf(side, n, depths, supersample=4)
    coarse = wave_lightfield_psf(side, n, depths, supersample=2)
    lenslets = (8, 8)
    observed = pupil_mask(n, n)
    fine_model = WaveLightFieldModel(fine, lenslets, observed)
    truth_fine = np.zeros(fine_model.volume_shape, dtype=np.float32)
    m4 = fine_model.margin * 4
    points = [(0, 9, 13), (1, 20, 22), (2, 14, 26)]  # (z, y, x) in the fine field of view
    for z, y, x in points:
        truth_fine[z, m4 + y, m4 + x] = 1.0
    y_obs = fine_model.forward(truth_fine)
    lf = _lightfield(fine_model, y_obs, side)
    estimates = [wave_richardson_lucy(lf, coarse, it).data for it in (2, 10, 40)]
    truth = truth_fine[fine_model.fov].reshape(3, 16, 2, 16, 2).sum(axis=(2, 4))
    errors = [scaled_relative_error(e, truth) for e in estimates]
    assert errors[0] > errors[1] > errors[2]
    best = estimates[-1]
    for z, y, x in points:
        local = best[:, max(y // 2 - 1, 0):y // 2 + 2, max(x // 2 - 1, 0):x // 2 + 2]
        assert int(np.argmax(local.max(axis=(1, 2)))) == z
        assert local.sum() > 0.5 * best.sum() / len(points)


def test_uniform_background_has_no_bright_frame(small_psf):
    """A laterally unbounded uniform slab: the reconstruction's faces are not brighter than its interior."""
    n = small_psf.n_pixels
    model = WaveLightFieldModel(small_psf, (10, 10), pupil_mask(n, n))
    slab = np.ones(model.volume_shape, dtype=np.float32)  # fills the extension too: light from outside the view
    lf = _lightfield(model, model.forward(slab), small_psf.side)
    volume = wave_richardson_lucy(lf, small_psf, 20).data.sum(axis=0)
    edge = np.concatenate([volume[0], volume[-1], volume[:, 0], volume[:, -1]])
    interior = volume[4:-4, 4:-4]
    assert edge.mean() == pytest.approx(interior.mean(), rel=0.1)
    assert edge.max() <= 1.2 * interior.max()


def test_empty_and_degenerate_inputs(small_psf):
    n = small_psf.n_pixels
    model = WaveLightFieldModel(small_psf, (4, 4), pupil_mask(n, n))
    zero = _lightfield(model, np.zeros((model.n_obs, 4, 4), dtype=np.float32), small_psf.side)
    volume = wave_richardson_lucy(zero, small_psf, 5).data
    assert np.all(volume == 0)
    with pytest.raises(ValueError, match="n_pixels"):
        wave_richardson_lucy(LightField(np.zeros((5, 5, 4, 4), np.float32), small_psf.side, pupil_mask(5, 5)),
                             small_psf, 2)
    with pytest.raises(ValueError, match="observed"):
        WaveLightFieldModel(small_psf, (4, 4), np.zeros((n, n), bool))
    with pytest.raises(ValueError, match="n_iter"):
        wave_richardson_lucy(zero, small_psf, -1)


@pytest.mark.cluster
@pytest.mark.slow
def test_tiles_on_a_cluster_equal_the_whole_frame(guv_dir, dask_client):
    """Tiles exchanging their halos every iteration against the whole frame, on a real
    dask.distributed cluster (processes, so the PSF, models and tiles travel between processes)."""

    from napari_vlfe.core.imaging.wave_deconvolution import wave_richardson_lucy_dask

    side = load_setup(guv_dir / "setup.json").imaging
    n = 9
    psf = wave_lightfield_psf(side, n, [-2.0, 0.0, 2.0], supersample=2)
    model = WaveLightFieldModel(psf, (24, 24), pupil_mask(n, n))
    rng = np.random.default_rng(5)
    truth = np.zeros(model.volume_shape, dtype=np.float32)
    truth[rng.integers(0, 3, 60), rng.integers(0, model.volume_shape[1], 60), rng.integers(0, model.volume_shape[2], 60)] = 1
    lf = _lightfield(model, model.forward(truth), side)
    # six iterations: a halo that missed a neighbour's light would show in the first
    whole = wave_richardson_lucy(lf, psf, 6).data
    threaded = wave_richardson_lucy_dask(lf, psf, 6, tile_lenslets=(8, 8))
    # the lattice extended by K // 2 = 4 lenslets each side (32) in tiles of 8; the field of view cut from it
    assert threaded.data.chunks[1] == (8, 16, 16, 8)
    assert np.abs(threaded.data.compute() - whole).max() <= 1e-5 * whole.max()
    tiled = wave_richardson_lucy_dask(lf, psf, 6, tile_lenslets=(8, 8), client=dask_client)
    result = dask_client.compute(tiled.data).result()
    assert tiled.grid.shape == whole.shape
    assert np.abs(result - whole).max() <= 1e-5 * whole.max()


def test_tiles_and_lit_pixels_refuse_bad_parameters(small_psf):
    from napari_vlfe.core.imaging.wave_deconvolution import lit_pixels, wave_richardson_lucy_dask

    n = small_psf.n_pixels
    model = WaveLightFieldModel(small_psf, (4, 4), pupil_mask(n, n))
    lf = _lightfield(model, np.ones((model.n_obs, 4, 4), np.float32), small_psf.side)
    with pytest.raises(ValueError, match="tile_lenslets"):
        wave_richardson_lucy_dask(lf, small_psf, 2, tile_lenslets=(0, 4))
    with pytest.raises(ValueError, match="observed"):
        wave_richardson_lucy_dask(lf, small_psf, 2, observed=np.zeros((n, n), bool))
    with pytest.raises(ValueError, match="fraction"):
        lit_pixels(lf, fraction=1.5)
    dark = LightField(np.zeros_like(lf.data), small_psf.side, lf.aperture)
    with pytest.raises(ValueError, match="lights no pixel"):
        lit_pixels(dark)
