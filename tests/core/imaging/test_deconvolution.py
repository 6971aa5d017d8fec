import dask.array as da
import numpy as np
import pytest

from napari_vlfe.core.imaging.deconvolution import focal_stack_psf, richardson_lucy, richardson_lucy_dask
from napari_vlfe.core.imaging.forward import synthetic_microsphere_sample
from napari_vlfe.core.imaging.lightfield import decode_lightfield
from napari_vlfe.core.imaging.raw_io import correct_raw
from napari_vlfe.core.imaging.refocus import focal_stack


def _fwhm_planes(profile):
    profile = profile / profile.max()
    above = np.flatnonzero(profile >= 0.5)
    return above[-1] - above[0] + 1


@pytest.fixture(scope="module")
def point_stack(small_side):
    depths = small_side.default_depths_um()
    sample = synthetic_microsphere_sample(small_side, (20, 20), centres_um=[(depths[6], 0.0, 0.0)],
                                          radii_um=1.0, seed=0)
    lf = decode_lightfield(correct_raw(sample.raw, sample.dark, sample.white), sample.lenslet_grid, small_side)
    stack = focal_stack(lf)
    return lf, stack, focal_stack_psf(lf, stack.grid)


def test_psf_is_normalised_centred_and_symmetric(point_stack):
    _, stack, psf = point_stack
    assert psf.shape[0] == 2 * stack.data.shape[0] - 1
    assert psf.sum() == pytest.approx(1.0, rel=1e-5)
    assert np.unravel_index(np.argmax(psf), psf.shape) == tuple(n // 2 for n in psf.shape)
    assert np.allclose(psf, psf[::-1], atol=1e-7)  # defocus blur is symmetric about the focus
    assert np.allclose(psf, psf[:, ::-1, ::-1], atol=1e-7)


def test_deconvolution_narrows_the_axial_profile(point_stack):
    _, stack, psf = point_stack
    zstack = richardson_lucy(stack, psf, 30)
    before = _fwhm_planes(stack.data[:, 9:11, 9:11].mean(axis=(1, 2)))
    after = _fwhm_planes(zstack.data[:, 9:11, 9:11].mean(axis=(1, 2)))
    assert after < before
    assert np.argmax(zstack.data.max(axis=(1, 2))) == 6
    assert zstack.data.min() >= 0 and np.isfinite(zstack.data).all()


def test_flux_is_kept_and_error_decreases():
    truth = np.zeros((9, 40, 40))
    truth[4, 20, 20] = truth[2, 10, 30] = truth[6, 30, 8] = 1.0
    z, y, x = np.mgrid[-4:5, -6:7, -6:7]
    psf = np.exp(-(x**2 + y**2) / 4.0 - z**2 / 2.0)
    psf /= psf.sum()
    from scipy.signal import fftconvolve

    observed = fftconvolve(truth, psf, mode="same")
    errors = [np.abs(richardson_lucy(observed, psf, k) - truth).sum() for k in (1, 10, 50)]
    assert errors[0] > errors[1] > errors[2]
    assert richardson_lucy(observed, psf, 20).sum() == pytest.approx(observed.sum(), rel=0.02)


def test_dask_map_overlap_equals_in_memory(point_stack):
    _, stack, psf = point_stack
    reference = richardson_lucy(stack, psf, 8).data
    chunked = richardson_lucy_dask(stack, psf, 8, chunks=(7, 9)).data
    assert np.allclose(chunked, reference, rtol=1e-4, atol=1e-6 * reference.max())


@pytest.mark.cluster
def test_dask_on_local_cluster(point_stack, dask_client):
    _, stack, psf = point_stack
    reference = richardson_lucy(stack.data, psf, 3)
    result = richardson_lucy_dask(stack.data, psf, 3, chunks=(10, 10), client=dask_client)
    # a dask array persisted on the cluster: read while the cluster holds it
    assert isinstance(result, da.Array)
    result = np.asarray(result)
    assert np.allclose(result, reference, rtol=1e-4, atol=1e-6 * reference.max())


@pytest.mark.parametrize("boundary", ["lateral", "extended", "zero"])
def test_planes_as_chunks_equal_in_memory(point_stack, boundary):
    """The z direction summed plane by plane (lateral FFTs), in chunks of 3 planes, against the 3D
    FFT convolution of the in-memory version; an asymmetric PSF checks the mirrored kernel."""
    from napari_vlfe.core.imaging.deconvolution import richardson_lucy_planes_dask

    _, stack, psf = point_stack
    skewed = psf * np.linspace(0.5, 1.5, psf.shape[2])[None, None, :]
    for kernel in (psf, skewed):
        reference = richardson_lucy(stack, kernel, 8, boundary=boundary).data
        planes = richardson_lucy_planes_dask(stack, kernel, 8, planes_per_chunk=3, boundary=boundary).data
        np.testing.assert_allclose(planes, reference, rtol=0, atol=1e-5 * reference.max())


def test_planes_as_chunks_refuse_bad_parameters(point_stack):
    from napari_vlfe.core.imaging.deconvolution import richardson_lucy_planes_dask

    _, stack, psf = point_stack
    with pytest.raises(ValueError, match="planes_per_chunk"):
        richardson_lucy_planes_dask(stack, psf, 2, planes_per_chunk=0)
    with pytest.raises(ValueError, match="boundary"):
        richardson_lucy_planes_dask(stack, psf, 2, boundary="periodic")
    with pytest.raises(ValueError, match="n_iter"):
        richardson_lucy_planes_dask(stack, psf, -1)
    bad = stack.data.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        richardson_lucy_planes_dask(bad, psf, 2)


def test_zero_and_tiny_inputs_stay_finite():
    psf = np.ones((3, 3, 3)) / 27
    assert np.all(richardson_lucy(np.zeros((4, 5, 5)), psf, 5) == 0)
    tiny = np.full((4, 5, 5), 1e-30)
    assert np.isfinite(richardson_lucy(tiny, psf, 5)).all()


def test_bad_input():
    psf = np.ones((3, 3, 3)) / 27
    with pytest.raises(ValueError, match="NaN or inf"):
        richardson_lucy(np.full((3, 3, 3), np.nan), psf, 2)
    with pytest.raises(ValueError, match="3D"):
        richardson_lucy(np.ones((3, 3)), psf, 2)
    with pytest.raises(ValueError, match="n_iter"):
        richardson_lucy(np.ones((3, 3, 3)), psf, -1)
    with pytest.raises(ValueError, match="non-negative"):
        richardson_lucy(np.ones((3, 3, 3)), -psf, 2)


def test_factorised_psf_equals_projecting_and_refocusing_a_point(small_side, point_stack):
    from napari_vlfe.core.grid import Volume, VolumeGrid
    from napari_vlfe.core.imaging.forward import project_volume

    lf, stack, psf = point_stack
    n_z = 4
    grid = VolumeGrid.centred(stack.grid.z_um[:n_z], 5, 5, *stack.grid.spacing_um[1:])
    small_psf = focal_stack_psf(lf, grid)
    r = small_psf.shape[1] // 2
    n = 2 * (2 * r + 2) + 1  # wide enough that no shifted ray leaves the lenslet array
    depths = (np.arange(2 * n_z - 1) - (n_z - 1)) * grid.spacing_um[0]
    point_grid = VolumeGrid.centred(depths, n, n, lf.lenslet_spacing_um, lf.lenslet_spacing_um)
    point = np.zeros(point_grid.shape, np.float32)
    point[n_z - 1, n // 2, n // 2] = 1
    point_lf = project_volume(Volume(point, point_grid), small_side, (n, n), lf.data.shape[0])
    reference = focal_stack(point_lf, depths, allow_outside_range=True).data[:, n // 2 - r:n // 2 + r + 1, n // 2 - r:n // 2 + r + 1]
    reference = reference / reference.sum()
    assert np.allclose(small_psf, reference, atol=1e-6)


def test_float32_agrees_with_float64(point_stack):
    _, stack, psf = point_stack
    single = richardson_lucy(stack.data, psf, 20, precision="float32")
    double = richardson_lucy(stack.data, psf, 20, precision="float64")
    assert np.isfinite(single).all()
    # measured: 1.4e-7 of the maximum; float32 rounding over 20 iterations, with margin
    assert np.abs(single - double).max() <= 2e-6 * double.max()


def test_dask_float64_equals_in_memory_float64(point_stack):
    _, stack, psf = point_stack
    reference = richardson_lucy(stack.data, psf, 5, precision="float64")
    chunked = richardson_lucy_dask(stack.data, psf, 5, chunks=(8, 8), precision="float64")
    assert np.allclose(chunked, reference, rtol=1e-9, atol=1e-12 * reference.max())


@pytest.mark.slow
def test_no_bright_frame_on_a_uniform_background(point_stack):
    """A background that fills the field of view and continues past it (uniform in x and y, in the
    stack's depth range): its z-stack must not have a bright frame. Taking the object as zero beyond
    the lateral faces (boundary="zero") misplaces the light from outside (faces off by more than
    30 %); the laterally extended estimate normalised by H^T M (the default) keeps every plane's
    faces between 0.9 and 1.05 of its centre. The focal stack of the scene is computed by brute force here (convolution of the whole
    scene, cut to the field of view)."""
    from scipy.signal import fftconvolve

    _, stack, psf = point_stack
    n_z, n_y, n_x = stack.data.shape
    scene = np.zeros((n_z, n_y + psf.shape[1], n_x + psf.shape[2]))
    scene[2:-2] = 1.0  # a uniform slab, laterally unbounded
    full = fftconvolve(scene, psf, mode="same")
    cy, cx = (full.shape[1] - n_y) // 2, (full.shape[2] - n_x) // 2
    observed = full[:, cy:cy + n_y, cx:cx + n_x]
    zero = richardson_lucy(observed, psf, 30, boundary="zero")
    lateral = richardson_lucy(observed, psf, 30)

    def rim_over_centre(z):
        centre = z[:, n_y // 2 - 1:n_y // 2 + 2, n_x // 2 - 1:n_x // 2 + 2].mean(axis=(1, 2))
        rim = np.concatenate([z[:, [0, -1], :].reshape(n_z, -1), z[:, :, [0, -1]].reshape(n_z, -1)], axis=1)
        return rim / centre[:, None]

    assert np.abs(rim_over_centre(zero) - 1).max() > 0.3  # the zero boundary's faces are off
    ratio = rim_over_centre(lateral)[2:-2]  # the planes of the slab
    assert ratio.max() <= 1.05 and ratio.min() >= 0.9  # no frame: faces as bright as the centre
    # the dask twin with the same boundary, over fewer iterations (its tiles are many and small)
    on_dask = richardson_lucy_dask(observed, psf, 10, chunks=(8, 8))
    assert np.allclose(on_dask, richardson_lucy(observed, psf, 10), rtol=1e-4, atol=1e-5 * observed.max())


def test_psf_reports_each_plane_and_stops_when_its_callback_raises(point_stack):
    """The dock's cancel reaches the PSF between planes (issue 33: the PSF had no progress hook, so
    a cancel in step 2 waited for the whole PSF)."""
    from napari_vlfe.core.progress import Cancelled

    lf, stack, psf = point_stack
    seen = []
    again = focal_stack_psf(lf, stack.grid, progress=lambda done, total, message: seen.append((done, total)))
    n = psf.shape[0]
    assert seen == [(k + 1, n) for k in range(n)] and np.array_equal(again, psf)

    def cancel_at_two(done, total, message):
        if done == 2:
            raise Cancelled()
        seen.append(done)

    seen.clear()
    with pytest.raises(Cancelled):
        focal_stack_psf(lf, stack.grid, progress=cancel_at_two)
    assert seen == [1]
