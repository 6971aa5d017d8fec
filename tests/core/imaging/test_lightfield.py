import numpy as np
import pytest

from napari_vlfe.core.imaging.calibration import LensletGrid
from napari_vlfe.core.imaging.forward import synthetic_microsphere_sample
from napari_vlfe.core.imaging.lightfield import decode_lightfield, encode_raw, perspective_views
from napari_vlfe.core.imaging.raw_io import correct_raw
from napari_vlfe.core.optics.rays import pupil_mask


def test_guv_decodes_to_expected_shape(guv_lightfield):
    lf = guv_lightfield
    assert lf.shape == (15, 15, 28, 28)
    assert lf.data.dtype == np.float32 and np.isfinite(lf.data).all()
    # corners of the lenslet lie outside the NA: marked, and zero
    assert not lf.aperture[0, 0] and lf.aperture[7, 7]
    assert np.all(lf.data[~lf.aperture] == 0)


def test_perspective_views_mark_outside_na_as_nan(guv_lightfield):
    views = perspective_views(guv_lightfield)
    assert np.isnan(views[0, 0]).all()
    assert np.isfinite(views[7, 7]).all()
    assert np.isfinite(guv_lightfield.data).all()  # the light field itself is untouched


def test_pupil_is_circular_and_symmetric():
    mask = pupil_mask(15, 15)
    assert np.array_equal(mask, mask[::-1]) and np.array_equal(mask, mask.T)
    assert mask.sum() == pytest.approx(np.pi / 4 * 225, rel=0.1)


def test_decode_inverts_the_forward_geometry(small_side):
    sample = synthetic_microsphere_sample(small_side, (16, 16), centres_um=[(4.0, 3.0, -5.0)],
                                          radii_um=3.0, seed=None, rotation_deg=0.4)
    corrected = correct_raw(sample.raw, sample.dark, sample.white)
    lf = decode_lightfield(corrected, sample.lenslet_grid, small_side)
    truth = sample.lightfield.data * (corrected.max() / sample.lightfield.data.max())
    # the directions on the pupil's rim are partly clipped by the pupil edge in the white image
    from scipy.ndimage import binary_erosion

    inner = binary_erosion(lf.aperture)
    error = np.abs(lf.data - truth)[inner].mean() / truth[inner].mean()
    assert error < 0.1


def test_encode_conserves_light(small_side):
    sample = synthetic_microsphere_sample(small_side, (8, 8), seed=None)
    lf = sample.lightfield
    raw = encode_raw(lf, sample.lenslet_grid, sample.raw.shape)
    assert raw.sum() == pytest.approx(lf.data[lf.aperture].sum(), rel=1e-5)


def test_encode_is_the_adjoint_of_scipys_bilinear_sampling(small_side):
    """Splatting is the transpose of bilinear sampling: <encode(L), I> = <L, sample(I)>, with the
    sampling done by scipy's map_coordinates (order 1), not by this package. The sensor is cropped so
    that the last lenslets hang over its edges; the image is zero on a two-pixel rim, where scipy's
    edge rule and a dropped splat cannot differ."""
    from scipy import ndimage

    sample = synthetic_microsphere_sample(small_side, (6, 6), seed=None, rotation_deg=0.7)
    lf, grid = sample.lightfield, sample.lenslet_grid
    height, width = sample.raw.shape[0] - 5, sample.raw.shape[1] - 7
    rng = np.random.default_rng(3)
    values = rng.random(lf.data.shape) * lf.aperture[:, :, None, None]
    probe = rng.random((height, width))
    probe[:2], probe[-2:], probe[:, :2], probe[:, -2:] = 0, 0, 0, 0
    encoded = encode_raw(type(lf)(values.astype(np.float32), lf.side, lf.aperture), grid, (height, width))
    # every sample's sensor position: lenslet centre plus its pupil offset along the lattice vectors
    n_v, n_u = values.shape[:2]
    fu = (np.arange(n_u) - (n_u - 1) / 2) / n_u
    fv = (np.arange(n_v) - (n_v - 1) / 2) / n_v
    centres = grid.centres_xy()
    pos = (centres[None, None] + fv[:, None, None, None, None] * np.asarray(grid.step_t_xy)
           + fu[None, :, None, None, None] * np.asarray(grid.step_s_xy))
    sampled = ndimage.map_coordinates(probe, [pos[..., 1].ravel(), pos[..., 0].ravel()], order=1,
                                      mode="constant", cval=0.0).reshape(values.shape)
    assert (pos[..., 0].max() > width) and (pos[..., 1].max() > height)  # lenslets over the edges
    lhs = float((encoded.astype(np.float64) * probe).sum())
    rhs = float((values.astype(np.float32).astype(np.float64) * sampled).sum())
    assert lhs == pytest.approx(rhs, rel=1e-5)


def test_decode_rejects_frame_of_other_shape(guv_lightfield):
    with pytest.raises(ValueError, match="calibrated on a"):
        decode_lightfield(np.zeros((100, 100)), guv_lightfield.lenslet_grid, guv_lightfield.side)


def test_decode_rejects_nan(guv_lightfield):
    grid = LensletGrid.regular(15.4, (100, 100))
    image = np.zeros((100, 100))
    image[3, 3] = np.inf
    with pytest.raises(ValueError, match="NaN or inf"):
        decode_lightfield(image, grid, guv_lightfield.side)


def test_raw_to_sample_affine_is_pixel_size_times_the_lattice_rotation():
    """A straight lattice of pitch p = m / pixel pitch pixels, rotated by theta: a pixel is d / p um in
    the sample (pixel pitch / M) and the map turns back by the lattice's angle; lenslet (t, s) lands on
    ((t - (T - 1) / 2) d, (s - (S - 1) / 2) d), the centre of the volume grid's voxel (t, s)."""
    import math

    from napari_vlfe.core.imaging.calibration import LensletGrid
    from napari_vlfe.core.imaging.lightfield import raw_to_sample_affine

    pixel_pitch_um, magnification, pitch_um = 6.5, 60.0, 100.0
    p = pitch_um / pixel_pitch_um
    d = pitch_um / magnification
    theta = 1.5
    grid = LensletGrid.regular(p, (400, 380), rotation_deg=theta)
    affine = raw_to_sample_affine(grid, d)
    rad = math.radians(theta)
    # a step along a lenslet row moves (row, column) by p (sin, cos) and must move the sample by (0, d);
    # a step down a column moves it by p (cos, -sin) and must give (d, 0): the map undoes the lattice's turn
    rotation = np.array([[math.cos(rad), -math.sin(rad)], [math.sin(rad), math.cos(rad)]])
    np.testing.assert_allclose(affine[:2, :2], pixel_pitch_um / magnification * rotation, rtol=1e-9, atol=1e-12)
    centres = grid.centres_xy()[..., ::-1].reshape(-1, 2)
    mapped = centres @ affine[:2, :2].T + affine[:2, 2]
    t, s = np.meshgrid(np.arange(grid.n_t), np.arange(grid.n_s), indexing="ij")
    expected = np.stack([(t - (grid.n_t - 1) / 2) * d, (s - (grid.n_s - 1) / 2) * d], -1).reshape(-1, 2)
    np.testing.assert_allclose(mapped, expected, atol=1e-9)
    with pytest.raises(ValueError, match="lenslet_spacing_um"):
        raw_to_sample_affine(grid, 0.0)
    with pytest.raises(ValueError, match="lenslet_spacing_um"):
        raw_to_sample_affine(grid, float("nan"))
    one = LensletGrid.regular(p, (20, 20), n_lenslets=(1, 1))
    with pytest.raises(ValueError, match="at least 2 x 2 lenslets"):
        raw_to_sample_affine(one, d)
