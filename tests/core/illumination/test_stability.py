"""Hard cases of the illumination side: every result finite, in range, and obeying its law.

Each test's docstring is its row in ``docs/stability.md`` (``python -m benchmarks.stability``): the
first line names the case, the rest says what is checked.
"""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from napari_vlfe.core.grid import VolumeGrid
from napari_vlfe.core.illumination.metrics import mask_metrics
from napari_vlfe.core.illumination.raycast import raycast_masks
from napari_vlfe.core.illumination.solvers import projected_fista, sart
from napari_vlfe.core.illumination.transport import transport_matrix
from napari_vlfe.core.optics.rays import RayBundle
from napari_vlfe.core.optics.sampling import MicrolensArray, Objective, OpticalSide, PixelDevice

SIDE = OpticalSide(Objective(40, 0.95, 1.0), MicrolensArray(125, 2631), PixelDevice(13.7, 100, 100, "dmd"), 470,
                   name="illumination")


def _column(n_planes, classes, spacing=0.1):
    """One axial ray through a column of voxels of the given classes (1 E, 2 N)."""
    rays = RayBundle(SIDE, 1, 1, 1)
    grid = VolumeGrid((n_planes, 1, 1), (spacing, 1.0, 1.0), (0.0, 0.0, 0.0))
    labels = np.asarray(classes, np.uint8).reshape(n_planes, 1, 1)
    return labels, grid, rays


def _scene(shape=(12, 10, 10), seed=0, fraction=0.3):
    rng = np.random.default_rng(seed)
    rays = RayBundle(SIDE, 5, 6, 6)
    d = SIDE.lateral_sample_spacing_um
    grid = VolumeGrid.centred(np.linspace(-6, 6, shape[0]), shape[1], shape[2], d * 0.7, d * 0.7)
    labels = np.where(rng.random(shape) < fraction, rng.integers(1, 3, shape), 0).astype(np.uint8)
    return labels, grid, rays


def _solve_and_check(labels, grid, rays, alpha, n_iter=40):
    B = transport_matrix(labels, grid, rays, alpha)
    # an entry is a transmission (<= 1) times the chord over dz, at most the cell's diagonal over dz
    longest = np.sqrt(np.sum(np.square(grid.spacing_um))) / grid.spacing_um[0]
    assert np.all(np.isfinite(B.matrix.data)) and B.matrix.data.min(initial=0) >= 0
    assert B.matrix.data.max(initial=0) <= longest * (1 + 1e-6)
    results = {"SART": sart(B, n_iter=n_iter), "FISTA": projected_fista(B, n_iter=n_iter)}
    for name, result in results.items():
        assert np.all(np.isfinite(result.r)) and result.r.min() >= 0 and result.r.max() <= 1, name
        residuals = np.asarray(result.residuals)
        assert np.all(np.isfinite(residuals)), name
        assert np.all(np.diff(residuals) <= 1e-9 * max(residuals[0], 1.0)), (name, residuals)
    return B, results


@pytest.mark.parametrize("alpha", [0.0, 1.0, 1e-12, 1 - 1e-12])
def test_transmission_extremes(alpha):
    """alpha 0 (opaque), 1 (transparent), 1e-12, 1 - 1e-12.

    B finite, >= 0 and at most a voxel's diagonal over dz; SART and FISTA finite, in [0, 1], residual never rising."""
    _solve_and_check(*_scene(seed=1), alpha)


def test_opaque_path_stops_the_light():
    """Opaque voxel on a path: nothing after it.

    alpha 0: only the first voxel of the ray has an entry in B."""
    labels, grid, rays = _column(20, [2] * 20)
    B = transport_matrix(labels, grid, rays, 0.0)
    assert B.matrix.nnz == 1 and B.matrix.data[0] == 1.0


def test_a_150_voxel_path():
    """150-voxel path (alpha 0.5).

    Transmissions 0.5^k to float32's precision (B's storage); solvers finite."""
    labels, grid, rays = _column(150, [1] + [2] * 149)
    B, _ = _solve_and_check(labels, grid, rays, 0.5)
    beta = B.matrix.toarray()[:, 0]
    assert np.allclose(beta, 0.5 ** np.arange(150), rtol=1e-6, atol=np.finfo(np.float32).tiny)


def test_a_10000_voxel_path():
    """10,000-voxel path (alpha 0.9 and 0.5).

    No NaN: transmissions underflow to exact zeros, never denormal garbage; SART's row and column
    weights ignore sums below float32's smallest normal number (the first version returned r = [nan])."""
    labels, grid, rays = _column(10_000, [1] * 10_000)
    for alpha in (0.9, 0.5):
        B, results = _solve_and_check(labels, grid, rays, alpha, n_iter=20)
        assert results["SART"].r[0] > 0  # the one ray still lights the first voxels


def test_e_behind_n():
    """E behind N on every ray.

    S2 and S3 dark, S1 lit; solvers finite and keep the residual from rising."""
    labels, grid, rays = _scene(seed=2, fraction=0.0)
    labels[6:8] = 2  # a whole-plane layer right in front of E: every ray to E crosses it inside the grid
    labels[8:10, 3:7, 3:7] = 1
    masks = raycast_masks(labels, grid, rays)
    assert masks["S1"].sum() > 0 and masks["S2"].sum() == 0 and masks["S3"].sum() == 0
    _solve_and_check(labels, grid, rays, 0.9)


def test_n_in_front_of_e_over_200_planes():
    """N in front of E over 200 planes.

    Monotone SART and FISTA never raise the residual (plain SART's rose on such a scene in an outside
    review) and put no more light on N than S1 does."""
    labels, grid, rays = _scene(shape=(210, 8, 8), seed=3, fraction=0.0)
    labels[:200] = 2
    labels[205:, 3:5, 3:5] = 1
    B, results = _solve_and_check(labels, grid, rays, 0.9, n_iter=60)
    s1 = raycast_masks(labels, grid, rays)["S1"]
    n_light_s1 = mask_metrics(B, s1).mean_n
    for result in results.values():
        assert mask_metrics(B, result.r).mean_n <= n_light_s1 + 1e-12


def test_plain_sart_can_rise_where_monotone_sart_does_not():
    """Plain SART (the paper's) against the monotone default, 40 planes half full, alpha 1e-12.

    Plain SART's residual rises (as the review found: light goes onto N); the default's never does
    and ends lower; plain SART is kept as an option and stays finite."""
    labels, grid, rays = _scene(shape=(40, 8, 8), seed=4, fraction=0.5)
    B = transport_matrix(labels, grid, rays, 1e-12)
    plain = sart(B, n_iter=50, monotone=False)
    monotone = sart(B, n_iter=50)
    assert np.all(np.isfinite(plain.r)) and np.all(np.isfinite(plain.residuals))
    assert np.any(np.diff(plain.residuals) > 1e-3 * plain.residuals[0])  # it rises here
    assert np.all(np.diff(monotone.residuals) <= 1e-12) and monotone.residuals[-1] < plain.residuals[-1]


def test_empty_e():
    """No E voxel at all.

    Masks dark with a warning; solvers return r = 0 (nothing to excite) and finite metrics."""
    labels, grid, rays = _scene(seed=5, fraction=0.0)
    labels[5, 4:6, 4:6] = 2
    with pytest.warns(UserWarning, match="no E"):
        masks = raycast_masks(labels, grid, rays)
    assert all(m.sum() == 0 for m in masks.values())
    B, results = _solve_and_check(labels, grid, rays, 0.9)
    assert all(np.all(r.r == 0) for r in results.values())
    assert mask_metrics(B, results["SART"].r).contrast == 0.0


def test_all_e():
    """Every voxel E.

    S1 = S2 = S3; solvers finite; no N row in B."""
    labels, grid, rays = _scene(seed=6, fraction=0.0)
    labels[:] = 1
    masks = raycast_masks(labels, grid, rays)
    assert np.array_equal(masks["S1"], masks["S2"]) and np.array_equal(masks["S2"], masks["S3"])
    B, _ = _solve_and_check(labels, grid, rays, 0.9)
    assert np.all(B.row_class == 1)


def test_one_voxel():
    """A single labelled voxel.

    B has one row; both solvers bring it to v = 1 within 1e-6."""
    labels, grid, rays = _scene(seed=7, fraction=0.0)
    labels[6, 5, 5] = 1
    B, results = _solve_and_check(labels, grid, rays, 0.9, n_iter=200)
    assert B.matrix.shape[0] == 1
    for result in results.values():
        assert abs((B.matrix @ result.r)[0] - 1.0) < 1e-6


def test_labels_on_every_border():
    """Labels on every face of the volume.

    No index leaves the grid; results finite."""
    labels, grid, rays = _scene(seed=8, fraction=0.0)
    labels[0], labels[-1], labels[:, 0], labels[:, -1], labels[:, :, 0], labels[:, :, -1] = 1, 2, 1, 2, 1, 2
    raycast_masks(labels, grid, rays)
    _solve_and_check(labels, grid, rays, 0.7)


def test_rays_that_hit_nothing():
    """Rays that hit nothing (labels far off the optical axis).

    Empty columns of B are dropped; those rays stay dark."""
    rays = RayBundle(SIDE, 5, 6, 6)
    grid = VolumeGrid((6, 40, 40), (2.0, 3.0, 3.0), (-6.0, -60.0, -60.0))
    labels = np.zeros(grid.shape, np.uint8)
    labels[3, 2, 2] = 1  # near the corner, outside most rays
    B, results = _solve_and_check(labels, grid, rays, 0.9)
    untouched = np.diff(B.matrix.indptr) == 0
    assert untouched.any() and all(np.all(r.r[untouched] == 0) for r in results.values())


def test_float32_against_float64():
    """float32 against float64 masks and metrics.

    The metrics of a float32 mask equal those of its float64 copy to 1e-6."""
    labels, grid, rays = _scene(seed=9)
    B = transport_matrix(labels, grid, rays, 0.8)
    r64 = sart(B, n_iter=30).r
    m32, m64 = mask_metrics(B, r64.astype(np.float32)), mask_metrics(B, r64)
    assert m32.mean_e == pytest.approx(m64.mean_e, rel=1e-6) and m32.residual == pytest.approx(m64.residual, rel=1e-6)


def test_ten_thousand_iterations():
    """10,000 iterations.

    SART and FISTA stay finite and in [0, 1]; the residual never rises."""
    labels, grid, rays = _scene(shape=(6, 6, 6), seed=10)
    _solve_and_check(labels, grid, rays, 0.5, n_iter=10_000)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10**6), alpha=st.sampled_from([0.0, 1e-12, 0.3, 0.9, 1 - 1e-12, 1.0]),
       fraction=st.floats(0.0, 1.0), depth=st.integers(1, 30))
def test_random_extreme_scenes(seed, alpha, fraction, depth):
    """Random extreme scenes (hypothesis, 40 per run).

    Random depth, fill and transmission: masks finite and in [0, 1], residuals never rising, light on
    N never above S1's."""
    labels, grid, rays = _scene(shape=(depth, 8, 8), seed=seed, fraction=fraction)
    if not labels.any():
        return
    B, results = _solve_and_check(labels, grid, rays, alpha, n_iter=25)
    if np.any(labels == 1):
        s1 = raycast_masks(labels, grid, rays)["S1"]
        n_light_s1 = mask_metrics(B, s1).mean_n
        for result in results.values():
            assert mask_metrics(B, result.r).mean_n <= n_light_s1 * (1 + 1e-9) + 1e-12
