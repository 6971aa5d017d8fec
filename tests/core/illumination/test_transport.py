import numpy as np
import pytest
from scipy import sparse

from napari_vlfe.core.grid import VolumeGrid
from napari_vlfe.core.illumination.metrics import mask_metrics
from napari_vlfe.core.illumination.raycast import raycast_masks
from napari_vlfe.core.illumination.solvers import projected_fista, sart
from napari_vlfe.core.illumination.transport import transport_matrix
from napari_vlfe.core.optics.rays import RayBundle
from napari_vlfe.core.optics.sampling import MicrolensArray, Objective, OpticalSide, PixelDevice
from napari_vlfe.core.simulation.samples import random_sphere_labels

from .reference_geometry import reference_transport


@pytest.fixture(scope="module")
def scene(small_illumination):
    side, rays, grid = small_illumination
    return side, rays, grid, random_sphere_labels(grid, 0.12, radius_range_um=(2, 5), seed=0)


def _straight_ray(n_planes, labels_value=2):
    """One ray along the axis through a column of ``n_planes`` voxels."""
    side = OpticalSide(Objective(40, 0.95, 1.0), MicrolensArray(125, 2631), PixelDevice(13.7, 10, 10, "dmd"), 470)
    rays = RayBundle(side, 1, 1, 1)  # one direction: sin(theta) = 0
    grid = VolumeGrid((n_planes, 1, 1), (0.1, 1.0, 1.0), (0.0, 0.0, 0.0))
    return np.full(grid.shape, labels_value, np.uint8), grid, rays


def test_beta_is_the_product_of_alphas_before_the_voxel():
    labels, grid, rays = _straight_ray(12)
    B = transport_matrix(labels, grid, rays, alpha=0.7).matrix
    assert B.dtype == np.float32 and B.indices.dtype == np.int32
    assert np.allclose(B.toarray()[:, 0], 0.7 ** np.arange(12), rtol=1e-6)


def test_ten_thousand_voxels_no_garbage():
    labels, grid, rays = _straight_ray(10_000)
    beta = transport_matrix(labels, grid, rays, alpha=0.9).matrix.toarray()[:, 0]
    assert np.isfinite(beta).all() and beta.min() >= 0
    assert np.all(np.diff(beta) <= 0)
    exact = 0.9 ** np.arange(10_000)
    representable = exact > np.finfo(np.float32).tiny
    assert np.allclose(beta[representable], exact[representable], rtol=1e-5)
    # below float32's smallest normal the light is an exact zero, never a denormal garbage value
    assert np.all(beta[~representable] == 0.0) and (~representable).sum() > 9000


def test_opaque_and_transparent_extremes():
    labels, grid, rays = _straight_ray(20)
    opaque = transport_matrix(labels, grid, rays, alpha=0.0).matrix
    assert opaque.nnz == 1 and opaque[0, 0] == 1.0  # only the first voxel sees light
    transparent = transport_matrix(labels, grid, rays, alpha=1.0).matrix
    assert transparent.nnz == 20 and np.all(transparent.data == 1.0)


def test_class_transmissions(scene):
    labels, grid, rays = _straight_ray(4)
    labels[:] = [[[1]], [[2]], [[1]], [[2]]]
    beta = transport_matrix(labels, grid, rays, alpha=0.5, alpha_n=0.25).matrix.toarray()[:, 0]
    assert np.allclose(beta, [1, 0.5, 0.125, 0.0625])


def test_b_against_a_ray_by_ray_reference(small_illumination):
    """Every entry of B from the definition written out in the test: the cells each ray enters
    (exact segment-box intersections), the transmission alpha^(l / dz) of each labelled cell before,
    times the chord's weight l / dz."""
    side, _, grid = small_illumination
    rays = RayBundle(side, 5, 9, 10)  # few enough rays for a Python loop
    labels = random_sphere_labels(grid, 0.2, radius_range_um=(2, 5), seed=7)
    alpha_e, alpha_n = 0.8, 0.5
    B = transport_matrix(labels, grid, rays, alpha_e, alpha_n)
    assert np.array_equal(B.voxel_index, np.flatnonzero(labels.ravel()))
    expected = reference_transport(labels, grid, rays, alpha_e, alpha_n)
    assert np.count_nonzero(expected) > 100
    assert np.allclose(B.matrix.toarray(), expected, rtol=2e-6, atol=1e-7)


def test_chords_through_a_sphere_and_beer_lambert():
    """Analytic laws: the chords of the cells a ray enters in a voxelised sphere add up to the
    sphere's chord 2 sqrt(R^2 - b^2) (within the voxelisation), and through a slab of thickness H
    to the oblique path H sqrt(1 + sx^2 + sy^2)."""
    from napari_vlfe.core.illumination.traversal import ray_cells

    spacing = 0.25
    grid = VolumeGrid((81, 81, 81), (spacing,) * 3, (-10.0, -10.0, -10.0))
    z, y, x = np.meshgrid(grid.z_um, grid.y_um, grid.x_um, indexing="ij")
    ball = z**2 + y**2 + x**2 <= 8.0**2
    for b, (sy, sx) in ((0.0, (0.3, -0.2)), (3.0, (-0.5, 0.7)), (6.0, (1.1, 0.4))):
        # a line through the point at distance b from the centre, perpendicular to its direction
        direction = np.array([1.0, sy, sx]) / np.sqrt(1 + sy * sy + sx * sx)
        offset = np.cross(direction, [0.0, 0.0, 1.0])
        offset = b * offset / np.linalg.norm(offset)
        y0 = offset[1] - offset[0] * sy  # where the line crosses z = 0
        x0 = offset[2] - offset[0] * sx
        cells, chords = ray_cells(grid, y0, x0, sy, sx)
        inside = ball[tuple(cells.T)]
        assert chords[inside].sum() == pytest.approx(2 * np.sqrt(64 - b * b), abs=4 * spacing)
    # through a slab of 20 planes that fills the field, the chords add up to H sqrt(1 + sx^2 + sy^2):
    # the path Beer-Lambert's alpha^(path / dz) of B's weights integrates over
    slab = VolumeGrid((20, 30, 30), (0.5, 1.0, 1.0), (0.0, -14.5, -14.5))
    cells, chords = ray_cells(slab, 0.0, 0.0, 0.4, -0.3)
    assert chords.sum() == pytest.approx(20 * 0.5 * np.sqrt(1 + 0.4**2 + 0.3**2), rel=1e-12)
    assert len(cells) > 20  # every plane, plus the cells where the ray steps sideways


def test_pattern_of_b_is_the_ray_cast(scene):
    side, rays, grid, labels = scene
    B = transport_matrix(labels, grid, rays, alpha=1.0)
    s1 = raycast_masks(labels, grid, rays)["S1"].ravel()
    reaches_e = np.asarray(B.matrix[B.row_class == 1].getnnz(axis=0)).ravel() > 0
    assert np.array_equal(reaches_e, s1 > 0)


@pytest.mark.cluster
def test_dask_blocks_and_local_cluster_equal_direct(scene, dask_client):
    side, rays, grid, labels = scene
    direct = transport_matrix(labels, grid, rays, 0.8).matrix
    blocked = transport_matrix(labels, grid, rays, 0.8, chunk_directions=3).matrix
    assert (direct != blocked).nnz == 0
    on_cluster = transport_matrix(labels, grid, rays, 0.8, chunk_directions=4, client=dask_client).matrix
    assert (direct != on_cluster).nnz == 0


def test_sart_recovers_a_known_solution():
    rng = np.random.default_rng(0)
    B = sparse.random(300, 200, density=0.05, random_state=1, format="csc") + sparse.eye(300, 200, format="csc")
    truth = rng.uniform(0.1, 0.9, 200)
    result = sart(B.tocsc(), B @ truth, 2000, relaxation=1.5)
    assert result.residuals[-1] < 1e-3 * np.linalg.norm(B @ truth)
    assert np.allclose(result.r, truth, atol=0.02)


def test_sart_guards_zero_rows_and_columns():
    B = sparse.csc_matrix(np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.5, 0.0, 2.0]]))
    result = sart(B, np.array([1.0, 1.0, 0.0]), 50, x0=np.array([0.3, 0.7, 0.2]))
    assert np.isfinite(result.r).all() and result.r.min() >= 0 and result.r.max() <= 1
    assert result.r[1] == pytest.approx(0.7)  # a ray that reaches nothing keeps its start value


def test_solvers_stay_in_range_and_fista_matches_sart(scene):
    side, rays, grid, labels = scene
    for alpha in (0.0, 0.5, 1.0):
        B = transport_matrix(labels, grid, rays, alpha)
        s = sart(B, n_iter=200)
        f = projected_fista(B, n_iter=300, target_residual=s.residuals[-1])
        for r in (s.r, f.r):
            assert np.isfinite(r).all() and r.min() >= 0 and r.max() <= 1
        assert f.residuals[-1] <= s.residuals[-1] * 1.0001
        assert np.all(np.isfinite(s.residuals)) and np.all(np.isfinite(f.residuals))


def test_warm_start_from_s2(scene):
    side, rays, grid, labels = scene
    B = transport_matrix(labels, grid, rays, 0.7)
    s2 = raycast_masks(labels, grid, rays)["S2"]
    cold = sart(B, n_iter=20)
    warm = sart(B, n_iter=20, x0=s2 / max(mask_metrics(B, s2).mean_e, 1e-12))
    assert warm.residuals[0] < cold.residuals[0]


def test_float32_mask_gives_float64_metrics(scene):
    side, rays, grid, labels = scene
    B = transport_matrix(labels, grid, rays, 0.6)
    r = sart(B, n_iter=50).r
    m64 = mask_metrics(B, r)
    m32 = mask_metrics(B, r.astype(np.float32))
    assert m32.mean_e == pytest.approx(m64.mean_e, rel=1e-5)
    assert m32.contrast == pytest.approx(m64.contrast, rel=1e-4)


def test_bad_alpha_and_shapes(scene):
    side, rays, grid, labels = scene
    for alpha in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="alpha"):
            transport_matrix(labels, grid, rays, alpha)
    B = transport_matrix(labels, grid, rays, 0.5)
    with pytest.raises(ValueError, match="rays"):
        mask_metrics(B, np.zeros(10))
    with pytest.raises(ValueError, match="relaxation"):
        sart(B, relaxation=2.5)
    with pytest.raises(ValueError, match="x0"):
        sart(B, x0=np.zeros(3))


@pytest.mark.parametrize("alpha", [1.0, 0.6, 0.0])
def test_voxel_driven_and_ray_driven_b_agree(scene, alpha):
    """The two ways of finding B's (ray, voxel) pairs, from the voxels and along the rays, give the
    same matrix (opaque: the light stops at the first voxel on both)."""
    side, rays, grid, labels = scene
    by_voxel = transport_matrix(labels, grid, rays, alpha, path="voxel").matrix
    by_ray = transport_matrix(labels, grid, rays, alpha, path="ray").matrix
    assert by_voxel.nnz > 1000 and by_voxel.nnz == by_ray.nnz
    assert np.array_equal(by_voxel.indptr, by_ray.indptr) and np.array_equal(by_voxel.indices, by_ray.indices)
    assert np.allclose(by_voxel.data, by_ray.data, rtol=1e-6, atol=0)
