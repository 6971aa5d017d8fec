import numpy as np
import pytest

from napari_vlfe.core.grid import VolumeGrid
from napari_vlfe.core.illumination.metrics import mask_metrics
from napari_vlfe.core.illumination.raycast import ray_states, raycast_mask, raycast_masks
from napari_vlfe.core.illumination.transport import transport_matrix
from napari_vlfe.core.simulation.samples import random_sphere_labels, sphere_labels

from .reference_geometry import (
    direction_slopes,
    entered_cells,
    in_pupil,
    lenslet_centre,
    reference_states,
    sampled_cells,
)


@pytest.fixture(scope="module")
def scene(small_illumination):
    return small_illumination


def _reference_states(labels, grid, rays):
    return reference_states(labels, grid, rays)


@pytest.mark.parametrize("seed", [0, 1])
def test_states_follow_the_definition(scene, seed):
    side, rays, grid = scene
    labels = random_sphere_labels(grid, 0.15, radius_range_um=(2, 5), seed=seed)
    assert np.array_equal(ray_states(labels, grid, rays), _reference_states(labels, grid, rays))


def test_dense_kernel_for_coarse_voxels_agrees(scene):
    side, rays, _ = scene
    coarse = VolumeGrid.centred(np.linspace(-10, 10, 9), 6, 7, 12.0, 12.0)  # voxels wider than lenslets
    labels = random_sphere_labels(coarse, 0.2, radius_range_um=(8, 14), seed=3)
    assert np.array_equal(ray_states(labels, coarse, rays), _reference_states(labels, coarse, rays))


@pytest.mark.parametrize("seed", range(4))
def test_laws_on_random_scenes(scene, seed):
    side, rays, grid = scene
    labels = random_sphere_labels(grid, 0.1, radius_range_um=(2, 5), seed=seed)
    m = raycast_masks(labels, grid, rays)
    assert set(np.unique(m["S1"])) <= {0.0, 1.0} and m["S1"].dtype == np.float32
    # S2 is contained in S3, which is contained in S1: coverage S1 >= S3 >= S2
    assert np.all(m["S2"] <= m["S3"]) and np.all(m["S3"] <= m["S1"])
    for alpha in (1.0, 0.5):
        B = transport_matrix(labels, grid, rays, alpha)
        metrics = {k: mask_metrics(B, v, m["S1"]) for k, v in m.items()}
        assert metrics["S2"].n_leakage_zero and metrics["S2"].mean_n == 0.0  # exactly zero, geometrically
        assert metrics["S1"].mean_e >= metrics["S3"].mean_e >= metrics["S2"].mean_e
        assert metrics["S1"].coverage_vs_s1 == pytest.approx(1.0)


def test_e_entirely_behind_n(scene):
    side, rays, grid = scene
    labels = np.zeros(grid.shape, np.uint8)
    # an N layer covering the whole field, and E just behind it: near enough that even the most
    # oblique ray (slope 3.1 at 40x/0.95) reaching E crossed the layer inside the field (a ray may
    # enter the grid through its side, where no labels are)
    labels[6] = 2
    labels[8, 10:14, 10:14] = 1
    m = raycast_masks(labels, grid, rays)
    assert m["S1"].sum() > 0
    assert m["S2"].sum() == 0 and m["S3"].sum() == 0
    # in front of the layer, S3 would light it again
    labels[4, 10:14, 10:14] = 1
    m = raycast_masks(labels, grid, rays)
    assert m["S3"].sum() > 0 and m["S2"].sum() == 0


def test_rays_that_hit_nothing_stay_dark(scene):
    side, rays, grid = scene
    labels = np.zeros(grid.shape, np.uint8)
    labels[7, 12, 13] = 1  # one voxel near the axis
    m = raycast_mask(labels, grid, rays, "S1")
    # exactly the rays that enter that voxel, by the geometry written out in the test
    expected = np.zeros(rays.shape, np.float32)
    for v, u, t, s in np.ndindex(rays.shape):
        if in_pupil(rays, v, u):
            cells, _ = entered_cells(grid, *lenslet_centre(rays, t, s), *direction_slopes(rays, v, u), [(7, 12, 13)])
            expected[v, u, t, s] = len(cells) > 0
    assert expected.sum() > 0
    assert np.array_equal(m, expected)


@pytest.mark.parametrize("seed", [4, 5])
def test_voxel_driven_and_ray_driven_traversals_agree(scene, seed):
    side, rays, grid = scene
    labels = random_sphere_labels(grid, 0.15, radius_range_um=(2, 5), seed=seed)
    voxel = ray_states(labels, grid, rays, path="voxel")
    assert voxel.any() and np.array_equal(ray_states(labels, grid, rays, path="ray"), voxel)


def test_voxel_driven_walks_on_boundaries_blocks_and_axis_rays(scene):
    """The voxel-driven walks in their hardest cases: voxel edges on the lenslet lattice (every ray
    starts on a boundary), axis-parallel directions (slope 0 along y, x or both), and labels in
    large blocks of one class touching blocks of the other (the ray cast tests boxes that span many
    planes, lines and columns; B walks each plane's cells in the rays' own order). The states equal
    the brute-force definition and the ray walk; B equals the ray walk's, entry for entry."""
    side, rays, _ = scene
    d = rays.lenslet_spacing_um
    # y: 24 cells centred on 0 put edges at multiples of d, where the lenslet rows are; x: 25 cells
    # put them at half multiples, where the 32 lenslet columns are
    grid = VolumeGrid.centred(np.linspace(-12, 12, 13), 24, 25, d, d)
    slope_y, slope_x = rays.slopes()
    assert np.any(slope_y == 0.0) and np.any(slope_x == 0.0)
    labels = random_sphere_labels(grid, 0.05, radius_range_um=(3, 6), seed=7)
    labels[3:8, 5:12, 6:14] = 1  # a block of E
    labels[1:3, 5:12, 6:10] = 2  # N in front of part of it
    labels[3:8, 12:15, 6:14] = 2  # N touching it along y
    labels[5, 8:10, 14:17] = 2  # and along x, in one plane
    states = ray_states(labels, grid, rays, path="voxel")
    assert np.array_equal(states, _reference_states(labels, grid, rays))
    assert np.array_equal(states, ray_states(labels, grid, rays, path="ray"))
    for alpha in (0.7, 0.0):
        by_voxel = transport_matrix(labels, grid, rays, alpha, path="voxel").matrix
        by_ray = transport_matrix(labels, grid, rays, alpha, path="ray").matrix
        assert by_voxel.nnz > 1000
        assert np.array_equal(by_voxel.indptr, by_ray.indptr) and np.array_equal(by_voxel.indices, by_ray.indices)
        assert np.allclose(by_voxel.data, by_ray.data, rtol=1e-6, atol=0)


def test_one_sample_per_plane_misses_voxels_the_exact_traversal_enters(scene):
    """The outside review: S2 sampled once per plane lights rays that cross N (2.4 % of S2's rays at
    U = 9) and S1 lights fewer rays. With every cell entered, no S2-lit ray crosses an N voxel."""
    side, rays, grid = scene
    labels = random_sphere_labels(grid, 0.15, radius_range_um=(2, 5), seed=2)
    s2 = raycast_mask(labels, grid, rays, "S2")
    lit = np.argwhere(s2 > 0)
    n_cells = np.argwhere(labels == 2)
    assert len(lit) > 100
    for v, u, t, s in lit[:: max(1, len(lit) // 300)]:
        cells, _ = entered_cells(grid, *lenslet_centre(rays, t, s), *direction_slopes(rays, v, u), n_cells)
        assert len(cells) == 0
    # one nearest-voxel sample per plane (the old rule, written out here) finds fewer E rays
    n_old = 0
    for v, u, t, s in np.ndindex(rays.shape):
        if not in_pupil(rays, v, u):
            continue
        sy, sx = direction_slopes(rays, v, u)
        y0, x0 = lenslet_centre(rays, t, s)
        j = np.rint((y0 + sy * grid.z_um - grid.origin_um[1]) / grid.spacing_um[1]).astype(int)
        i = np.rint((x0 + sx * grid.z_um - grid.origin_um[2]) / grid.spacing_um[2]).astype(int)
        ok = (j >= 0) & (j < grid.shape[1]) & (i >= 0) & (i < grid.shape[2])
        n_old += bool(np.any(labels[np.flatnonzero(ok), j[ok], i[ok]] == 1))
    s1 = raycast_mask(labels, grid, rays, "S1")
    assert s1.sum() > n_old


def test_traversal_against_two_brute_forces(scene):
    """Every cell of a ray, in order: the exact segment-box reference gives the same cells and
    chords; dense point sampling finds no cell the traversal misses."""
    from napari_vlfe.core.illumination.traversal import ray_cells

    side, rays, grid = scene
    rng = np.random.default_rng(0)
    for _ in range(60):
        v, u = rng.integers(0, rays.n_directions, 2)
        if not in_pupil(rays, v, u):
            continue
        sy, sx = direction_slopes(rays, v, u)
        y0, x0 = rng.uniform(-30, 30, 2)
        cells, chords = ray_cells(grid, y0, x0, sy, sx)
        ref_cells, ref_chords = entered_cells(grid, y0, x0, sy, sx)
        assert np.array_equal(cells, ref_cells)
        assert np.allclose(chords, ref_chords, rtol=1e-9, atol=1e-12)
        assert sampled_cells(grid, y0, x0, sy, sx) <= {tuple(c) for c in cells}


def test_e_voxels_no_ray_reaches(scene):
    side, rays, _ = scene
    wide = VolumeGrid.centred(np.linspace(-10, 10, 5), 10, 400, 3.0, 3.0)  # far wider than the field of view
    labels = np.zeros(wide.shape, np.uint8)
    labels[2, 4:7, 199:202] = 1  # on the axis: reached
    labels[2, 5, 399] = 1  # 600 um off axis: no ray reaches it
    m = raycast_masks(labels, wide, rays)
    B = transport_matrix(labels, wide, rays, 0.8)
    far_row = int(np.flatnonzero(B.voxel_index == np.ravel_multi_index((2, 5, 399), wide.shape))[0])
    assert B.matrix.tocsr()[far_row].nnz == 0  # a voxel no ray reaches is an empty row
    metrics = mask_metrics(B, m["S1"], m["S1"])
    assert np.isfinite(metrics.mean_e) and metrics.mean_e > 0


def test_all_e_all_n_and_empty(scene):
    side, rays, grid = scene
    all_e = np.ones(grid.shape, np.uint8)
    m = raycast_masks(all_e, grid, rays)
    assert np.array_equal(m["S1"], m["S2"]) and np.array_equal(m["S1"], m["S3"])
    with pytest.warns(UserWarning, match="no E"):
        m = raycast_masks(np.full(grid.shape, 2, np.uint8), grid, rays)
    assert all(v.sum() == 0 for v in m.values())
    with pytest.warns(UserWarning, match="no E"):
        m = raycast_masks(np.zeros(grid.shape, np.uint8), grid, rays)
    assert all(v.sum() == 0 for v in m.values())


@pytest.mark.parametrize("labels, message", [
    (np.zeros((3, 3, 3), np.uint8), "expected the volume grid's shape"),
    (np.full((15, 24, 26), 3, np.uint8), "0 \\(O\\), 1 \\(E\\) or 2 \\(N\\)"),
    (np.full((15, 24, 26), 1.0), "integers"),
])
def test_bad_labels(scene, labels, message):
    side, rays, grid = scene
    with pytest.raises(ValueError, match=message):
        raycast_masks(labels, grid, rays)


def test_optics_that_miss_the_volume(scene):
    side, rays, _ = scene
    far = VolumeGrid((3, 4, 4), (1.0, 1.0, 1.0), (0.0, 5000.0, 5000.0))
    labels = np.ones(far.shape, np.uint8)
    with pytest.raises(ValueError, match="do not match the volume"):
        raycast_masks(labels, far, rays)


def test_unknown_strategy(scene):
    side, rays, grid = scene
    with pytest.raises(ValueError, match="strategy"):
        raycast_mask(np.zeros(grid.shape, np.uint8), grid, rays, "S4")


def test_sphere_labels_later_wins():
    grid = VolumeGrid((5, 5, 5), (1, 1, 1), (-2, -2, -2))
    labels = sphere_labels(grid, [(0, 0, 0), (0, 0, 0)], [2.0, 1.0], [1, 2])
    assert labels[2, 2, 2] == 2 and labels[2, 2, 0] == 1


def test_no_ray_outside_the_na_is_ever_lit_or_a_column_of_b(scene):
    """DESIGN.md: rays with kx^2 + ky^2 > (NA/n)^2 carry no light; an outside review counted 14.8 % of
    the rays outside the pupil at U = 9 and 20.7 % at U = 22."""
    from napari_vlfe.core.optics.rays import RayBundle

    side, rays, grid = scene
    for n, share in ((9, 0.148), (22, 0.207)):
        bundle = RayBundle(side, n, 2, 2)
        assert 1 - bundle.n_rays_in_pupil / bundle.n_rays == pytest.approx(share, abs=0.001)
    labels = np.ones(grid.shape, np.uint8)  # every voxel E: S1 lights every ray that meets the volume
    outside = ~rays.pupil()
    s1 = raycast_masks(labels, grid, rays)["S1"]
    assert s1[rays.pupil()].sum() > 0 and s1[outside].sum() == 0
    B = transport_matrix(labels, grid, rays, 0.9)
    columns = np.diff(B.matrix.indptr).reshape(rays.shape)
    assert columns[outside].sum() == 0 and columns[rays.pupil()].sum() > 0


def test_a_ray_through_a_known_cell_sequence():
    """Worked by hand: cells of 1 um, z in [0, 2), x in [0, 3); the ray x = 0.25 + z crosses x = 1 at
    z = 0.75, z = 1 at x = 1.25 and x = 2 at z = 1.75: four cells, chords 0.75, 0.25, 0.75, 0.25 times
    sqrt(2). A ray through a corner (x = z) skips the diagonal neighbours it only touches."""
    from napari_vlfe.core.illumination.traversal import ray_cells

    grid = VolumeGrid((2, 1, 3), (1.0, 1.0, 1.0), (0.5, 0.0, 0.5))
    cells, chords = ray_cells(grid, 0.0, 0.25, 0.0, 1.0)
    assert cells.tolist() == [[0, 0, 0], [0, 0, 1], [1, 0, 1], [1, 0, 2]]
    assert np.allclose(chords, np.array([0.75, 0.25, 0.75, 0.25]) * np.sqrt(2), rtol=1e-12)
    cells, chords = ray_cells(grid, 0.0, 0.0, 0.0, 1.0)  # through the corner (z, x) = (1, 1)
    assert cells.tolist() == [[0, 0, 0], [1, 0, 1]] and np.allclose(chords, np.sqrt(2))
    cells, _ = ray_cells(grid, 0.0, 5.0, 0.0, 0.0)  # beside the grid: nothing
    assert cells.shape == (0, 3)
