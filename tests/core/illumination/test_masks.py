"""compute_mask: one call per strategy, judged against B and ray states written out in the test."""

import numpy as np
import pytest
from scipy import sparse
from scipy.optimize import lsq_linear

from napari_vlfe.core.illumination.masks import MASK_STRATEGIES, compare_strategies, compute_mask
from napari_vlfe.core.illumination.raycast import STRATEGIES
from napari_vlfe.core.illumination.transport import transport_matrix
from napari_vlfe.core.optics.rays import RayBundle
from napari_vlfe.core.simulation.samples import random_sphere_labels

from .reference_geometry import reference_states, reference_transport


@pytest.fixture(scope="module")
def small_scene(small_illumination):
    """Few enough rays for the Python references: (labels, grid, rays)."""
    side, _, grid = small_illumination
    rays = RayBundle(side, 5, 9, 10)
    return random_sphere_labels(grid, 0.2, radius_range_um=(2, 5), seed=7), grid, rays


def test_the_ray_casts_light_the_rays_the_definitions_name(small_scene):
    """S1: every ray whose line enters an E cell; S2: and no N cell; S3: no N cell before its first E
    (the paper's three strategies), from ray states by exact segment-box intersections."""
    labels, grid, rays = small_scene
    states = reference_states(labels, grid, rays)
    hit_e, hit_n, n_first = (states & 1) > 0, (states & 2) > 0, (states & 4) > 0
    expected = {"S1": hit_e, "S2": hit_e & ~hit_n, "S3": hit_e & ~n_first}
    for name in STRATEGIES:
        result = compute_mask(labels, grid, rays, name, alpha=0.8)
        assert result.mask.dtype == np.float32 and result.mask.shape == rays.shape
        assert np.array_equal(result.mask > 0, expected[name]), name
        assert result.rounding == "nearest" and result.solver is None


def test_predicted_light_is_b_times_the_mask_from_its_definition(small_scene):
    """v = B r (Eq. 1) with B written out ray by ray in the test; 0 on O voxels; metrics from that v."""
    labels, grid, rays = small_scene
    B = reference_transport(labels, grid, rays, 0.8, 0.8)
    flat = np.flatnonzero(labels.ravel())
    for name in ("S1", "S2", "SART"):
        result = compute_mask(labels, grid, rays, name, alpha=0.8, n_iter=20)
        v = B @ result.mask.ravel().astype(np.float64)
        light = np.zeros(labels.size)
        light[flat] = v
        assert np.allclose(result.illumination.ravel(), light, rtol=1e-5, atol=1e-6), name
        is_e, is_n = labels.ravel()[flat] == 1, labels.ravel()[flat] == 2
        assert result.metrics.mean_e == pytest.approx(v[is_e].mean(), rel=1e-5)
        assert result.metrics.mean_n == pytest.approx(v[is_n].mean(), rel=1e-5, abs=1e-9)
    # S2 lights no ray through N: exactly no light there, an infinite contrast
    s2 = compute_mask(labels, grid, rays, "S2", alpha=0.8)
    assert s2.metrics.n_leakage_zero and s2.metrics.contrast == float("inf")
    assert compute_mask(labels, grid, rays, "S1", alpha=0.8).metrics.coverage_vs_s1 == pytest.approx(1.0)


def test_fista_reaches_the_bounded_least_squares_optimum(small_scene):
    """FISTA against scipy's bounded least squares (lsq_linear) on the written-out B: the same residual."""
    labels, grid, rays = small_scene
    B = reference_transport(labels, grid, rays, 0.8, 0.8)
    v = (labels.ravel()[np.flatnonzero(labels.ravel())] == 1).astype(float)
    reached = B[:, np.abs(B).sum(axis=0) > 0]  # rays that reach nothing change nothing
    optimum = lsq_linear(sparse.csr_matrix(reached), v, bounds=(0, 1), tol=1e-10, lsmr_tol="auto", max_iter=5000)
    result = compute_mask(labels, grid, rays, "FISTA", alpha=0.8, n_iter=3000)
    assert result.metrics.residual <= np.linalg.norm(reached @ optimum.x - v) * 1.002
    assert result.solver.iterations > 0 and 0 <= result.mask.min() and result.mask.max() <= 1


def test_dose_masks_keep_every_budget_and_round_down(small_scene):
    labels, grid, rays = small_scene
    result = compute_mask(labels, grid, rays, "dose", alpha=0.8, dose=0.1, budget=0.02, feasibility=True)
    assert result.rounding == "down"
    assert result.solver.metrics.budgets_met
    assert result.targets
    for row in result.targets:
        # the two per-object LPs agree: its whole dose is within the budget exactly when the budget
        # it needs is at most the one given
        assert row.reachable_fraction >= 0
        assert row.reachable == (row.budget_needed <= 0.02 * (1 + 1e-3)), row


def test_a_given_transport_is_used_and_its_time_is_not_counted(small_scene):
    labels, grid, rays = small_scene
    B = transport_matrix(labels, grid, rays, 0.8)
    result = compute_mask(labels, grid, rays, "SART", n_iter=5, transport=B)
    assert result.transport is B and result.timings.transport_s == 0.0
    built = compute_mask(labels, grid, rays, "SART", alpha=0.8, n_iter=5)
    assert built.timings.transport_s > 0 and built.timings.total_s >= built.timings.mask_s
    assert np.array_equal(result.mask, built.mask)
    # a ray cast without prediction builds no B
    alone = compute_mask(labels, grid, rays, "S2", predict=False)
    assert alone.transport is None and alone.metrics is None and alone.illumination is None


def test_compare_strategies_times_each_alone(small_scene):
    labels, grid, rays = small_scene
    points = compare_strategies(labels, grid, rays, alpha=0.8, sart_iterations=(1, 5))
    assert [p.name for p in points] == ["S1", "S2", "S3", "SART 1", "SART 5"]
    assert all(p.time_s >= 0 and np.isfinite(p.metrics.residual) for p in points)
    # SART improves its own objective with iterations; the casts' coverage is against S1
    assert points[4].metrics.residual <= points[3].metrics.residual
    assert points[0].metrics.coverage_vs_s1 == pytest.approx(1.0)
    B = transport_matrix(labels, grid, rays, 0.8)
    given = compare_strategies(labels, grid, rays, alpha=0.8, sart_iterations=(1,), transport=B, transport_s=100.0)
    assert given[-1].time_s >= 100.0 and given[0].time_s < 100.0


def test_the_cli_list_of_strategies_names_the_ray_casts():
    assert MASK_STRATEGIES[:3] == STRATEGIES


def test_bad_input_is_named(small_scene):
    labels, grid, rays = small_scene
    with pytest.raises(ValueError, match="strategy must be one of"):
        compute_mask(labels, grid, rays, "S4")
    with pytest.raises(ValueError, match="no E"):
        compute_mask(np.where(labels == 1, 0, labels).astype(np.uint8), grid, rays)
    with pytest.raises(ValueError, match="labels must be 0"):
        compute_mask(labels * 3, grid, rays)
    with pytest.raises(ValueError, match="rays must be a RayBundle"):
        compute_mask(labels, grid, "rays")
    with pytest.raises(ValueError, match="n_iter"):
        compute_mask(labels, grid, rays, "SART", n_iter=-1)
    with pytest.raises(ValueError, match="solver_options"):
        compute_mask(labels, grid, rays, "S2", solver_options={"tol": 1e-3})
    other = RayBundle(rays.side, 3, 9, 10)
    with pytest.raises(ValueError, match="transport was built for"):
        compute_mask(labels, grid, rays, "SART", transport=transport_matrix(labels, grid, other, 0.8))
    fewer = np.where(labels == 2, 0, labels).astype(np.uint8)
    with pytest.raises(ValueError, match="rows"):
        compute_mask(labels, grid, rays, "SART", transport=transport_matrix(fewer, grid, rays, 0.8))


@pytest.mark.parametrize("case", ["spheres", "all E", "random alpha 0.8"])
def test_sart_says_converged_only_at_the_bounded_least_squares_optimum(small_scene, case):
    """An outside check found monotone SART stopping 6-57 % above scipy's lsq_linear optimum while
    saying converged (after 1 iteration with a volume full of E). Now ``converged`` means the
    projected gradient is small: wherever SART says so its residual is the optimum's, and where it
    is not at the optimum it says not."""
    from napari_vlfe.core.illumination.solvers import OPTIMALITY_TOL, sart

    labels, grid, rays = small_scene
    if case == "all E":
        labels = np.ones_like(labels)
    elif case == "random alpha 0.8":
        labels = np.random.default_rng(3).choice([0, 1, 2], labels.shape, p=[0.6, 0.2, 0.2]).astype(np.uint8)
    B = transport_matrix(labels, grid, rays, alpha=0.8)
    v = B.target
    reached = sparse.csc_matrix(B.matrix)[:, np.flatnonzero(np.diff(sparse.csc_matrix(B.matrix).indptr))].astype(np.float64)
    optimum = lsq_linear(reached, v, bounds=(0, 1), tol=1e-12, lsmr_tol="auto", max_iter=10000)
    best = np.linalg.norm(reached @ optimum.x - v)
    for n_iter in (1, 50, 2000):
        result = sart(B, n_iter=n_iter)
        residual = np.linalg.norm(B.matrix @ result.r - v)
        assert result.stopped and np.isfinite(result.optimality)
        if result.converged:
            assert result.optimality <= OPTIMALITY_TOL
            assert residual <= best * 1.01 + 1e-9, (case, n_iter)
        if residual > best * 1.05 + 1e-6:
            assert not result.converged, (case, n_iter, residual, best)


def test_a_warm_start_never_lights_rays_outside_the_pupil(small_scene):
    from napari_vlfe.core.illumination.solvers import projected_fista, sart

    labels, grid, rays = small_scene
    B = transport_matrix(labels, grid, rays, alpha=0.8)
    outside = ~np.repeat(rays.pupil().ravel(), rays.n_t * rays.n_s)
    assert outside.any()
    for solver in (sart, projected_fista):
        result = solver(B, n_iter=3, x0=np.ones(rays.n_rays))
        assert result.r[outside].max() == 0.0, solver.__name__
