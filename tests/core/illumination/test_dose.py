"""Dose-constrained masks held to analytic laws, hand-solved LPs and a brute-force forward model."""

import math

import numpy as np
import pytest
from scipy import sparse

from napari_vlfe.core.grid import VolumeGrid
from napari_vlfe.core.illumination.dose import dose_mask, dose_metrics, open_field_dose, row_values, scale_to_budgets
from napari_vlfe.core.illumination.feasibility import target_feasibility
from napari_vlfe.core.illumination.raycast import raycast_masks
from napari_vlfe.core.illumination.transport import TransportMatrix, transport_matrix
from napari_vlfe.core.labels import LABEL_E, LABEL_N
from napari_vlfe.core.optics.mla2 import Mla2Geometry, frame_to_mask
from napari_vlfe.core.optics.rays import RayBundle
from napari_vlfe.core.optics.sampling import MicrolensArray, Objective, OpticalSide, PixelDevice
from napari_vlfe.core.simulation.samples import random_sphere_labels
from napari_vlfe.device.frames import mask_to_bitplanes, mask_to_equal_frames

from .reference_geometry import direction_slopes, in_pupil, reference_transport


def test_open_field_dose_is_what_a_transparent_voxel_receives(small_illumination):
    """F = (dy dx / d^2) sum_k sec(theta_k): with voxels exactly one lenslet spacing wide, the rays
    of one direction tile the voxel's footprint, so every voxel well inside the field receives
    exactly F with every ray on (sec theta from spherical angles in the test)."""
    side, rays, _ = small_illumination
    d = rays.lenslet_spacing_um
    # a thin slab at the focal plane, laterally in the middle of a field of 32 x 27 lenslets; the
    # voxel edges sit a third of a lenslet from the rays at z = 0
    grid = VolumeGrid((3, 6, 6), (0.4, d, d), (-0.4, -3 * d + d / 3, -3 * d + d / 3))
    labels = np.full(grid.shape, LABEL_E, np.uint8)
    B = transport_matrix(labels, grid, rays, alpha=1.0)
    secants = [1 / math.cos(math.atan(math.hypot(*direction_slopes(rays, v, u))))
               for v in range(rays.n_directions) for u in range(rays.n_directions) if in_pupil(rays, v, u)]
    expected = grid.spacing_um[1] * grid.spacing_um[2] / d**2 * sum(secants)
    assert open_field_dose(grid, rays) == pytest.approx(expected, rel=1e-9)
    received = np.asarray(B.matrix.sum(axis=1)).ravel()
    assert np.allclose(received, expected, rtol=1e-5)


def _hand_made_transport():
    """Three voxels (E1, E2, N) and four rays with B = F * M, M chosen by hand:

    ray 0 reaches E1 only; rays 1 and 2 reach E2 and N (E2 is reachable only through N); ray 3
    reaches N only."""
    side = OpticalSide(Objective(40, 0.95, 1.0), MicrolensArray(125, 2631), PixelDevice(13.7, 10, 10, "dmd"), 470)
    rays = RayBundle(side, 1, 2, 2)
    grid = VolumeGrid((3, 1, 1), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    unit = open_field_dose(grid, rays)
    M = np.array([[0.5, 0.0, 0.0, 0.0],
                  [0.0, 0.4, 0.4, 0.0],
                  [0.0, 0.5, 0.25, 1.0]])
    # float32 values, as transport_matrix stores B
    B = TransportMatrix(sparse.csc_matrix((M * unit).astype(np.float32)), np.arange(3), np.array([LABEL_E, LABEL_E, LABEL_N]), rays, grid)
    return B, M


@pytest.mark.parametrize("method", ["exact", "pdhg"])
def test_hand_solved_lp(method):
    """Dose 0.3 at both E voxels, budget 0.1 at N, solved on paper: E1 needs r0 = 0.6; E2 gets at
    most 0.4 (r1 + r2) within 0.5 r1 + 0.25 r2 <= 0.1, i.e. 0.16 with r2 = 0.4 (ray 2 gives more E
    per unit of N); ray 3 stays off."""
    B, _ = _hand_made_transport()
    light = dose_mask(B, 0.3, 0.1, objective="light", method=method, tol=1e-6)
    assert np.allclose(light.mask.ravel(), [0.6, 0.0, 0.4, 0.0], atol=1e-4)
    assert light.metrics.budgets_met and light.metrics.doses_met == 1 and not light.metrics.feasible
    weakest = dose_mask(B, 0.3, 0.1, objective="weakest", method=method, tol=1e-6)
    assert weakest.objective_value == pytest.approx(0.16 / 0.3, rel=1e-4)
    assert weakest.metrics.max_dose_n <= 0.1 * (1 + 1e-9)
    assert weakest.mask.ravel()[3] == 0


def test_feasibility_table_on_a_target_reachable_only_through_n():
    B, _ = _hand_made_transport()
    s2 = np.array([1.0, 0.0, 0.0, 0.0])  # S2 by its definition: the rays through E and no N
    table = target_feasibility(B, 0.3, 0.1, objects=np.array([1, 2, 0]).reshape(3, 1, 1), s2_mask=s2)
    e1, e2 = table
    assert (e1.label, e2.label) == (1, 2)
    # E1 alone: every ray on gives 0.5 = 5/3 of its dose, no N on its ray
    assert e1.reachable and e1.reachable_fraction == pytest.approx(0.5 / 0.3) and e1.budget_needed == 0
    assert e1.s2_fraction == pytest.approx(0.5 / 0.3)
    # E2: 0.16 of 0.3 within the budget; its dose 0.3 needs r2 = 0.75: N receives 0.25 * 0.75
    assert not e2.reachable and e2.reachable_fraction == pytest.approx(0.16 / 0.3, rel=1e-6)
    assert e2.budget_needed == pytest.approx(0.1875, rel=1e-6)
    assert e2.s2_fraction == 0 and e2.as_row()[-1] == "dropped"


@pytest.fixture(scope="module")
def shelled(small_illumination):
    """An E sphere inside a shell of N (every ray to it crosses N: S2 leaves it dark), and a free
    E sphere beside it."""
    _, rays, grid = small_illumination
    z, y, x = np.meshgrid(grid.z_um, grid.y_um, grid.x_um, indexing="ij")
    labels = np.zeros(grid.shape, np.uint8)
    r1 = np.sqrt(z**2 + (y + 4) ** 2 + (x + 4) ** 2)
    labels[r1 < 7] = LABEL_N
    labels[r1 < 3.5] = LABEL_E
    labels[np.sqrt(z**2 + (y - 6) ** 2 + (x - 7) ** 2) < 3] = LABEL_E
    return transport_matrix(labels, grid, rays, alpha=0.9), labels, rays, grid


def test_feasibility_table_on_a_shelled_target(shelled):
    B, labels, rays, grid = shelled
    s2 = raycast_masks(labels, grid, rays)["S2"]
    table = target_feasibility(B, 0.2, 0.01, s2_mask=s2)
    assert len(table) == 2
    inner = min(table, key=lambda row: row.s2_fraction)
    assert inner.s2_fraction == 0  # S2 drops it
    assert 0 < inner.reachable_fraction < 1 and inner.budget_needed > 0.01
    # the LP is homogeneous while no mirror is fully on: half the budget, half the dose
    half = target_feasibility(B, 0.2, 0.005)
    assert [row.label for row in half] == [row.label for row in table]
    inner_half = next(row for row in half if row.label == inner.label)
    assert inner_half.reachable_fraction == pytest.approx(inner.reachable_fraction / 2, rel=1e-5)
    # the two LPs agree: with every budget at the budget it needs, the target reaches its dose
    at_need = target_feasibility(B, 0.2, inner.budget_needed)
    assert next(row for row in at_need if row.label == inner.label).reachable_fraction == pytest.approx(1, rel=1e-5)


@pytest.mark.parametrize("alpha", [1.0, 0.9, 0.0])
@pytest.mark.parametrize("objective", ["light", "weakest"])
def test_dose_masks_keep_their_budgets_in_a_brute_force_forward_model(small_illumination, alpha, objective):
    """Budgets and doses checked with B written out ray by ray in the test (exact segment-box
    chords, the product of transmissions before each voxel) and F from spherical angles; PDHG
    agrees with HiGHS to its certified gap."""
    side, _, grid = small_illumination
    rays = RayBundle(side, 5, 9, 10)  # few enough rays for a Python loop
    labels = random_sphere_labels(grid, 0.2, radius_range_um=(2, 5), seed=7)
    B = transport_matrix(labels, grid, rays, alpha)
    reference = reference_transport(labels, grid, rays, alpha, alpha)
    secants = [1 / math.cos(math.atan(math.hypot(*direction_slopes(rays, v, u))))
               for v in range(rays.n_directions) for u in range(rays.n_directions) if in_pupil(rays, v, u)]
    unit = grid.spacing_um[1] * grid.spacing_um[2] / rays.lenslet_spacing_um**2 * sum(secants)
    is_e, is_n = B.row_class == LABEL_E, B.row_class == LABEL_N
    dose, budget = 0.05, 0.01
    results = {method: dose_mask(B, dose, budget, objective=objective, method=method, tol=1e-4)
               for method in ("exact", "pdhg")}
    for result in results.values():
        r = result.mask.ravel()
        assert np.all(np.isfinite(r)) and r.min() >= 0 and r.max() <= 1
        v = reference @ r / unit
        assert v[is_n].max(initial=0) <= budget * (1 + 1e-5)
        assert result.metrics.budgets_met
        # float32 B against the float64 reference: a voxel within 1e-5 of its dose may count either way
        met = result.metrics.doses_met
        assert np.count_nonzero(v[is_e] >= dose * (1 + 1e-5)) <= met <= np.count_nonzero(v[is_e] >= dose * (1 - 1e-5))
    exact, pdhg = results["exact"].objective_value, results["pdhg"].objective_value
    assert results["pdhg"].info["certified_gap"] <= 1e-4 or not results["pdhg"].converged
    # "light": total light + dose_priority * missing dose, the LP's objective; "weakest": min share
    assert pdhg == pytest.approx(exact, rel=1e-3, abs=1e-9)


def test_hard_cases_stay_finite(small_illumination):
    side, rays, grid = small_illumination
    empty = transport_matrix(np.zeros(grid.shape, np.uint8), grid, rays)
    result = dose_mask(empty, 0.3, 0.05)  # no E, no N: nothing to light
    assert result.mask.shape == rays.shape and not result.mask.any() and result.metrics.feasible
    only_n = np.zeros(grid.shape, np.uint8)
    only_n[5:9, 8:14, 8:14] = LABEL_N
    result = dose_mask(transport_matrix(only_n, grid, rays), 0.3, 0.0)
    assert not result.mask.any() and result.metrics.budgets_met
    labels = random_sphere_labels(grid, 0.12, radius_range_um=(2, 5), seed=0)
    B = transport_matrix(labels, grid, rays, alpha=0.9)
    # zero budget: no light on N at all, every lit ray misses N
    zero = dose_mask(B, 0.05, 0.0, method="exact")
    v = B.matrix @ zero.mask.ravel()
    assert np.all(v[B.row_class == LABEL_N] == 0) and zero.metrics.budgets_met
    # no budget: every dose that the rays can give is met
    free = dose_mask(B, 0.05, np.inf, method="exact")
    assert free.metrics.feasible
    # opaque: voxels behind the first labelled one receive nothing; HiGHS still solves (their
    # missing dose is exactly 1, not a violation by float32 rounding) and reports them short
    opaque = transport_matrix(labels, grid, rays, alpha=0.0)
    result = dose_mask(opaque, 0.05, 0.01, method="exact")
    reached = np.diff(sparse.csr_matrix(opaque.matrix).indptr) > 0
    assert result.metrics.budgets_met and (~reached[opaque.row_class == LABEL_E]).any()
    assert result.metrics.doses_met <= np.count_nonzero(reached[opaque.row_class == LABEL_E])
    # dose 0: the empty mask
    assert not dose_mask(B, 0.0, 0.05).mask.any()
    # a float32 mask gives float64 metrics equal to the float64 mask's
    m32 = dose_metrics(B, free.mask.astype(np.float32), 0.05, np.inf)
    assert m32.min_dose_e == pytest.approx(free.metrics.min_dose_e, rel=1e-6)


def test_per_object_doses_and_scaled_comparison(shelled):
    B, labels, rays, grid = shelled
    objects = np.zeros(grid.shape, np.int32)
    objects[labels == LABEL_E] = 1
    objects[(labels == LABEL_E) & (np.arange(grid.shape[2]) > grid.shape[2] // 2)[None, None, :]] = 2
    dose = row_values(B, {1: 0.0, 2: 0.1, "default": 0.0}, 0.02, objects)
    result = dose_mask(B, dose, 0.02, method="exact")
    e_rows = np.flatnonzero(B.row_class == LABEL_E)
    v = (B.matrix @ result.mask.ravel()) / open_field_dose(grid, rays)
    second = objects.ravel()[B.voxel_index[e_rows]] == 2
    assert np.all(v[e_rows[second]] >= 0.1 * (1 - 1e-6))
    # S1 dimmed until its brightest N voxel is at the budget
    s1 = scale_to_budgets(B, raycast_masks(labels, grid, rays)["S1"], 0.02)
    metrics = dose_metrics(B, s1, 0.1, 0.02)
    assert metrics.worst_budget_fraction == pytest.approx(1.0, rel=1e-9) or s1.max() == pytest.approx(1.0)
    with pytest.raises(ValueError, match="budget"):
        dose_mask(B, 0.1, -1.0)
    with pytest.raises(ValueError, match="dose"):
        dose_mask(B, np.nan, 0.1)
    with pytest.raises(ValueError, match="objective"):
        dose_mask(B, 0.1, 0.1, objective="brightest")


@pytest.mark.parametrize("rounding", ["nearest", "down"])
def test_dose_mask_on_the_mirrors(shelled, rounding):
    """A dose mask as K frames of equal exposure and as bit planes: each ray's time average, read
    back from the frames through the MLA2 geometry, is its grey level; rounding down keeps every
    budget on the mirrors, and the dose error shrinks as 1/K."""
    B, labels, rays, grid = shelled
    result = dose_mask(B, 0.1, 0.02, method="exact")
    geometry = Mla2Geometry.nominal(rays)
    errors = []
    for k in (2, 4, 8, 16):
        frames = mask_to_equal_frames(result.mask, geometry, k, rounding)
        shown = np.mean([frame_to_mask(frame, geometry)[0] for frame in frames], axis=0)
        # down: a value within float32's precision of a level (4 epsilons) is that level
        level = np.floor(result.mask * k * (1 + 4 * 2.0**-23) + 1e-9) if rounding == "down" else np.rint(result.mask * k)
        assert np.allclose(shown, level / k, atol=1e-6)
        metrics = dose_metrics(B, shown, 0.1, 0.02)
        if rounding == "down":
            assert metrics.budgets_met
        errors.append(np.abs(B.matrix @ (shown.ravel() - result.mask.ravel())).max())
    assert errors[-1] < errors[0] / 4
    planes, weights = mask_to_bitplanes(result.mask, geometry, 4, rounding)
    shown = sum(w * frame_to_mask(p, geometry)[0] for p, w in zip(planes, weights))
    assert np.abs(shown - result.mask).max() <= (1 / 15 if rounding == "down" else 1 / 30) + 1e-6


def test_every_dose_missing_is_a_feasible_point_of_the_light_lp(small_illumination):
    """r = 0 with every dose missing (s = 1) meets every row of the "light" LP exactly, in the
    float32 values K holds: otherwise a voxel no ray reaches makes HiGHS call the LP infeasible (it
    did on the opaque benchmark scene, by 5.6e-7)."""
    from napari_vlfe.core.illumination.dose import _build_lp

    _, rays, grid = small_illumination
    labels = random_sphere_labels(grid, 0.12, radius_range_um=(2, 5), seed=0)
    B = transport_matrix(labels, grid, rays, alpha=0.0)
    n_e, n_n = np.count_nonzero(B.row_class == LABEL_E), np.count_nonzero(B.row_class == LABEL_N)
    doses = np.random.default_rng(1).uniform(10, 1000, n_e)  # values float32 cannot hold exactly
    lp = _build_lp(B, doses, np.full(n_n, 3.0), "light", None)
    x = np.r_[np.zeros(lp.n_rays), np.ones(lp.m_e)]
    assert np.all(lp.matrix().astype(np.float64) @ x - lp.q >= 0)


def test_the_light_objective_on_an_unreachable_dose_does_what_its_docstring_says():
    """One ray that gives 83 % of one E voxel's dose (an outside check: r = 0 came back). By hand:
    r = 0 costs w (the whole dose missing), r = 1 costs 1 + 0.17 w, so the ray is lit exactly when
    w > 1 / 0.83. At dose_priority = 1 it stays off, as documented; the default priority lights it."""
    side = OpticalSide(Objective(40, 0.95, 1.0), MicrolensArray(125, 2631), PixelDevice(13.7, 10, 10, "dmd"), 470)
    rays = RayBundle(side, 1, 1, 1)
    grid = VolumeGrid((1, 1, 1), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    unit = open_field_dose(grid, rays)
    B = TransportMatrix(sparse.csc_matrix(np.array([[0.83 * 0.1 * unit]], np.float32)), np.arange(1),
                        np.array([LABEL_E]), rays, grid)
    off = dose_mask(B, 0.1, 0.02, method="exact", dose_priority=1.0, mirrors=None)
    assert off.mask.max() == 0.0 and off.metrics.missing_dose == pytest.approx(1.0)
    for method in ("exact", "pdhg"):
        lit = dose_mask(B, 0.1, 0.02, method=method, mirrors=None)
        assert lit.mask.max() == pytest.approx(1.0, rel=1e-3), method
        assert lit.metrics.weakest_fraction == pytest.approx(0.83, rel=1e-3)
        assert lit.info["dose_priority"] > 1 / 0.83


def test_auto_tries_highs_above_the_exact_limit_and_falls_back_to_pdhg(small_illumination, monkeypatch):
    """Above EXACT_NNZ_LIMIT, "auto" gives HiGHS a bounded first try where rows x non-zeros says it
    should finish (on the microsphere sample PDHG's 4,000 iterations left 21 doses short where HiGHS
    met all in 8 s), and hands what is left to PDHG when HiGHS does not finish. The limits are
    lowered here so that a small LP takes each branch; the optimum is scipy's linprog on the LP
    written out in the test."""
    from scipy.optimize import linprog

    from napari_vlfe.core.illumination import dose as dose_module

    side, rays, grid = small_illumination
    labels = random_sphere_labels(grid, 0.12, radius_range_um=(2, 5), seed=0)
    B = transport_matrix(labels, grid, rays, alpha=0.9)
    unit = open_field_dose(grid, rays)
    dose, budget = 0.05, 0.01
    # the "light" LP without slack (every dose reachable here): min sum r, B_E r >= d F, B_N r <= b F
    is_e, is_n = B.row_class == LABEL_E, B.row_class == LABEL_N
    matrix = sparse.csr_matrix(B.matrix, dtype=np.float64)
    optimum = linprog(np.ones(B.matrix.shape[1]), A_ub=sparse.vstack([-matrix[is_e], matrix[is_n]]),
                      b_ub=np.r_[np.full(is_e.sum(), -dose * unit), np.full(is_n.sum(), budget * unit)],
                      bounds=(0, 1), method="highs")
    assert optimum.status == 0
    monkeypatch.setattr(dose_module, "EXACT_NNZ_LIMIT", 0)
    tried = dose_mask(B, dose, budget, mirrors=None)
    assert tried.method == "exact" and "exact_attempt_s" not in tried.info
    assert tried.metrics.doses_met == tried.metrics.n_e and tried.metrics.budgets_met
    assert tried.metrics.total_light == pytest.approx(optimum.fun, rel=1e-6)
    monkeypatch.setattr(dose_module, "EXACT_ATTEMPT_S", 1e-9)  # HiGHS stops at once: PDHG takes over
    fallen_back = dose_mask(B, dose, budget, mirrors=None, tol=0.02)
    assert fallen_back.method == "pdhg" and 0 < fallen_back.info["exact_attempt_s"] < 5
    assert fallen_back.metrics.budgets_met and fallen_back.info["certified_gap"] <= 0.02
    assert fallen_back.metrics.total_light <= optimum.fun * (1 + 0.02)
    monkeypatch.setattr(dose_module, "EXACT_WORK_LIMIT", 0.0)  # too large an LP to try: PDHG alone
    alone = dose_mask(B, dose, budget, mirrors=None, tol=0.02)
    assert alone.method == "pdhg" and "exact_attempt_s" not in alone.info


def test_a_cancel_returns_at_once_while_highs_solves(small_illumination, monkeypatch):
    """HiGHS takes no callback through scipy, so "auto"'s timed attempt runs in a thread of its own
    and is watched: a cancel (the progress callback raising) returns within a quarter second
    instead of when HiGHS ends. The solve here is HiGHS itself, held 3 s longer after it finished (a
    stand-in for a large LP); without a cancel the same call still returns HiGHS's optimum."""
    import threading
    import time

    from napari_vlfe.core.illumination import dose as dose_module
    from napari_vlfe.core.progress import Cancelled

    side, rays, grid = small_illumination
    labels = random_sphere_labels(grid, 0.12, radius_range_um=(2, 5), seed=0)
    B = transport_matrix(labels, grid, rays, alpha=0.9)
    solve = dose_module._solve_exact
    finished = threading.Event()

    def slow(lp, time_limit_s=None):
        result = solve(lp, time_limit_s)
        time.sleep(3.0)
        finished.set()
        return result

    monkeypatch.setattr(dose_module, "_solve_exact", slow)
    monkeypatch.setattr(dose_module, "EXACT_NNZ_LIMIT", 0)  # "auto" makes its timed attempt
    seen = []

    def cancel_after_half_a_second(done, total, message):
        seen.append(message)
        if "HiGHS" in message and time.perf_counter() - start > 0.5:
            raise Cancelled()

    start = time.perf_counter()
    with pytest.raises(Cancelled):
        dose_mask(B, 0.05, 0.01, mirrors=None, progress=cancel_after_half_a_second)
    assert time.perf_counter() - start < 1.5 and not finished.is_set()
    assert any(m.startswith("dose mask (exact, HiGHS):") for m in seen)
    finished.wait(10)
    done = dose_mask(B, 0.05, 0.01, mirrors=None, progress=lambda *a: None)
    assert done.method == "exact" and done.metrics.budgets_met and done.metrics.doses_met == done.metrics.n_e


def test_a_cancelled_feasibility_table_leaves_the_objects_not_begun(small_illumination, monkeypatch):
    """The objects' LPs run side by side on the step's threads; a cancel at the first object's report
    stops there: the LPs of objects not yet begun never run. The table itself equals the one solved
    object by object in this test (each object's LPs written out afresh with scipy)."""
    import time

    from scipy import ndimage, optimize

    from napari_vlfe.core.illumination import feasibility as feasibility_module
    from napari_vlfe.core.progress import Cancelled
    from napari_vlfe.core.threads import thread_limits

    side, rays, grid = small_illumination
    labels = random_sphere_labels(grid, 0.12, radius_range_um=(1, 2), seed=3)
    B = transport_matrix(labels, grid, rays, alpha=0.9)
    n_objects = ndimage.label(labels == LABEL_E)[1]
    assert n_objects >= 8
    calls = []
    linprog = optimize.linprog

    def counted(*args, **kwargs):  # HiGHS, slowed to the pace of a large object's LP
        calls.append(1)
        time.sleep(0.2)
        return linprog(*args, **kwargs)

    monkeypatch.setattr(feasibility_module.optimize, "linprog", counted)

    def cancel(done, total, message):
        raise Cancelled()

    with thread_limits(2), pytest.raises(Cancelled):
        target_feasibility(B, 0.05, 0.01, progress=cancel)
    time.sleep(1.5)  # the LPs begun when the cancel came have ended by now
    begun = len(calls)
    # two LPs per object: the one reported, the one beside it, and the two the freed workers began
    # before the report came; not all 8 or more
    assert begun <= 2 * 4 < 2 * n_objects
    monkeypatch.setattr(feasibility_module.optimize, "linprog", linprog)
    with thread_limits(2):
        table = target_feasibility(B, 0.05, 0.01)
    assert len(table) == n_objects
    # the reachable share of each object alone, from its own LP written here
    unit = open_field_dose(grid, rays)
    objects = ndimage.label(labels == LABEL_E)[0].ravel()[B.voxel_index]
    matrix = sparse.csr_matrix(B.matrix, dtype=np.float64)
    n_rows = matrix[B.row_class == LABEL_N]
    for row in table[:3]:
        mine = matrix[(B.row_class == LABEL_E) & (objects == row.label)]
        rays_k = np.flatnonzero(np.asarray(abs(mine).sum(axis=0)).ravel() > 0)
        e_k, n_k = mine[:, rays_k], n_rows[:, rays_k]
        t_max = float(np.min(np.asarray(e_k.sum(axis=1)).ravel() / (0.05 * unit)))
        res = linprog(np.r_[np.zeros(rays_k.size), -1.0],
                      A_ub=sparse.vstack([sparse.hstack([-e_k, np.full((e_k.shape[0], 1), 0.05 * unit)]),
                                          sparse.hstack([n_k, np.zeros((n_k.shape[0], 1))])]),
                      b_ub=np.r_[np.zeros(e_k.shape[0]), np.full(n_k.shape[0], 0.01 * unit)],
                      bounds=[(0, 1)] * rays_k.size + [(0, t_max)], method="highs")
        assert res.status == 0 and row.reachable_fraction == pytest.approx(res.x[-1], rel=1e-6, abs=1e-9)
