"""Dose masks on the mirrors: grey levels that keep the budgets and meet the doses, rays no mirror
shows left out of the plan, headroom, and the plan checked in the simulator. Budgets and doses are
checked with a dense numpy product here, not the project's metrics; integer feasibility against
scipy's MILP (HiGHS branch and bound)."""

import numpy as np
import pytest
from scipy import optimize

from napari_vlfe.core.illumination.dose import dose_mask, open_field_dose
from napari_vlfe.core.illumination.quantised import quantise_dose_mask
from napari_vlfe.core.illumination.transport import transport_matrix
from napari_vlfe.core.labels import LABEL_E, LABEL_N
from napari_vlfe.core.optics.mla2 import Mla2Geometry, frame_to_mask
from napari_vlfe.core.simulation.engine import simulated_dose
from napari_vlfe.core.simulation.samples import random_sphere_labels
from napari_vlfe.device.frames import mask_to_bitplanes

DOSE, BUDGET = 0.1, 0.02


def _dense_check(B, r, dose=DOSE, budget=BUDGET):
    """(doses met, all budgets kept) from B as a dense float64 array."""
    v = B.matrix.toarray().astype(np.float64) @ np.asarray(r, np.float64).ravel()
    unit = open_field_dose(B.grid, B.rays)
    e, n = B.row_class == LABEL_E, B.row_class == LABEL_N
    return int(np.count_nonzero(v[e] >= dose * unit * (1 - 1e-6))), bool(np.all(v[n] <= budget * unit * (1 + 1e-9)))


@pytest.fixture(scope="module")
def planned(small_illumination):
    side, rays, grid = small_illumination
    labels = random_sphere_labels(grid, 0.04, seed=2)
    B = transport_matrix(labels, grid, rays, alpha=0.8)
    return B, labels, dose_mask(B, DOSE, BUDGET, method="exact")


@pytest.mark.parametrize("levels", [1, 3, 63])
def test_rounded_down_and_repaired_masks_keep_budgets_and_meet_doses(planned, levels):
    B, _, result = planned
    n_e = int(np.count_nonzero(B.row_class == LABEL_E))
    assert _dense_check(B, result.mask) == (n_e, True)  # the continuous plan
    down = quantise_dose_mask(B, result.mask, levels, DOSE, BUDGET, repair=False)
    repaired = quantise_dose_mask(B, result.mask, levels, DOSE, BUDGET)
    met_down, kept_down = _dense_check(B, down.mask)
    assert kept_down and met_down < n_e  # rounding down keeps budgets, loses doses
    assert np.allclose(repaired.mask * levels, np.rint(repaired.mask * levels))  # on the levels
    assert _dense_check(B, repaired.mask) == (n_e, True)
    assert repaired.metrics.feasible and repaired.raised > 0


def test_repair_never_breaks_a_budget_even_where_the_doses_cannot_be_met(small_illumination):
    """E behind N with a budget of 0: the doses behind N are out of reach; the repair raises no ray
    through N and the MILP agrees that no integer mask meets every dose."""
    side, rays, grid = small_illumination
    labels = random_sphere_labels(grid, 0.06, seed=4)
    B = transport_matrix(labels, grid, rays, alpha=0.5)
    result = dose_mask(B, DOSE, 0.0, method="exact")
    repaired = quantise_dose_mask(B, result.mask, 3, DOSE, 0.0)
    met, kept = _dense_check(B, repaired.mask, budget=0.0)
    assert kept
    n_e = int(np.count_nonzero(B.row_class == LABEL_E))
    if met < n_e:
        dense = B.matrix.toarray().astype(np.float64) / 3
        unit = open_field_dose(grid, rays)
        e, n = B.row_class == LABEL_E, B.row_class == LABEL_N
        constraints = [optimize.LinearConstraint(dense[e], DOSE * unit, np.inf),
                       optimize.LinearConstraint(dense[n], -np.inf, 0.0)]
        milp = optimize.milp(np.zeros(dense.shape[1]), constraints=constraints, integrality=np.ones(dense.shape[1]),
                             bounds=optimize.Bounds(0, 3 * rays.pupil().repeat(rays.n_t * rays.n_s).astype(float)))
        assert milp.status != 0  # infeasible: the repair is not what fails


def test_greedy_repair_meets_the_doses_wherever_an_integer_mask_exists(small_illumination):
    """Against scipy's MILP on scenes small enough to solve exactly: one level (binary frames)."""
    side, rays, grid = small_illumination
    for seed in range(3):
        labels = random_sphere_labels(grid, 0.02, seed=10 + seed)
        B = transport_matrix(labels, grid, rays, alpha=0.8)
        result = dose_mask(B, DOSE, BUDGET, method="exact")
        repaired = quantise_dose_mask(B, result.mask, 1, DOSE, BUDGET)
        n_e = int(np.count_nonzero(B.row_class == LABEL_E))
        met, kept = _dense_check(B, repaired.mask)
        assert kept
        if met == n_e:
            continue
        dense = B.matrix.toarray().astype(np.float64)
        unit = open_field_dose(grid, rays)
        e, n = B.row_class == LABEL_E, B.row_class == LABEL_N
        milp = optimize.milp(np.zeros(dense.shape[1]), integrality=np.ones(dense.shape[1]),
                             constraints=[optimize.LinearConstraint(dense[e], DOSE * unit, np.inf),
                                          optimize.LinearConstraint(dense[n], -np.inf, BUDGET * unit)],
                             bounds=optimize.Bounds(0, 1), options={"time_limit": 30})
        assert milp.status != 0, f"seed {seed}: an integer mask exists but the repair met {met}/{n_e}"


def test_rays_no_mirror_shows_are_not_planned(small_illumination):
    """A geometry whose lenslets span 8.6 mirrors for 9 directions leaves rays without a pixel: the
    plan keeps them dark, so what the frames show is what was planned."""
    side, rays, grid = small_illumination
    labels = random_sphere_labels(grid, 0.04, seed=2)
    B = transport_matrix(labels, grid, rays, alpha=0.8)
    geometry = Mla2Geometry(rays, (side.device.height_px, side.device.width_px), 8.6)
    pixels = np.bincount(geometry.pixel_rays()[geometry.pixel_rays() >= 0], minlength=rays.n_rays).reshape(rays.shape)
    dark = (pixels == 0) & rays.pupil()[:, :, None, None]
    assert dark.sum() > 0
    free = dose_mask(B, DOSE, BUDGET, method="exact", mirrors=None)
    assert free.mask[dark].max() > 0  # the unconstrained plan uses some of them
    on_mirrors = dose_mask(B, DOSE, BUDGET, method="exact", mirrors=geometry)
    assert on_mirrors.mask[dark].max() == 0
    assert on_mirrors.info["rays_without_pixel"] == int((pixels == 0).sum())
    repaired = quantise_dose_mask(B, on_mirrors.mask, 255, DOSE, BUDGET, mirrors=geometry)
    planes, weights = mask_to_bitplanes(repaired.mask, geometry, 8, "down")
    index = geometry.pixel_rays()
    shown = sum(w * frame_to_mask(p, geometry, index)[0].astype(np.float64) for p, w in zip(planes, weights))
    n_e = int(np.count_nonzero(B.row_class == LABEL_E))
    assert _dense_check(B, shown) == (n_e, True)
    with pytest.raises(ValueError, match="mirrors"):
        dose_mask(B, DOSE, BUDGET, mirrors="measured")


def test_margin_asks_for_more_and_is_checked(planned):
    B, _, _ = planned
    result = dose_mask(B, DOSE, BUDGET, method="exact", margin=0.05)
    met_with_margin, kept = _dense_check(B, result.mask, dose=DOSE * 1.05)
    assert kept and met_with_margin == int(np.count_nonzero(B.row_class == LABEL_E))
    for bad in (-0.1, 1.0, True):
        with pytest.raises(ValueError, match="margin"):
            dose_mask(B, DOSE, BUDGET, margin=bad)


def test_a_beam_plan_is_met_in_the_simulator_and_a_line_plan_is_not(small_illumination):
    """The simulator with attenuation + diffraction at the plan's quadrature gives the beam plan its
    doses exactly; the thin-line plan of the same scene is short there."""
    side, rays, grid = small_illumination
    labels = random_sphere_labels(grid, 0.04, seed=2)
    beam = transport_matrix(labels, grid, rays, alpha=0.8, model="beam", directions_per_pixel=4)
    line = transport_matrix(labels, grid, rays, alpha=0.8)
    n_e = int(np.count_nonzero(beam.row_class == LABEL_E))
    beam_plan = dose_mask(beam, DOSE, BUDGET, method="exact").mask
    line_plan = dose_mask(line, DOSE, BUDGET, method="exact").mask
    in_sim = simulated_dose(beam, beam_plan, DOSE, BUDGET, labels=labels, alpha=0.8, directions_per_pixel=4)
    assert in_sim.doses_met == n_e and in_sim.budgets_met
    line_in_sim = simulated_dose(beam, line_plan, DOSE, BUDGET, labels=labels, alpha=0.8, directions_per_pixel=4)
    assert line_in_sim.doses_met < n_e


def test_bad_arguments_are_refused_with_their_names(planned):
    from napari_vlfe.core.illumination.dose import showable_rays
    from napari_vlfe.core.illumination.robust import robust_transport

    B, labels, result = planned
    for levels in (0, 1.5, True, 70000):
        with pytest.raises(ValueError, match="levels"):
            quantise_dose_mask(B, result.mask, levels)
    with pytest.raises(ValueError, match="mask has shape"):
        quantise_dose_mask(B, result.mask[:1], 3)
    with pytest.raises(ValueError, match="in \\[0, 1\\]"):
        quantise_dose_mask(B, result.mask + 2.0, 3)
    with pytest.raises(ValueError, match="transport"):
        quantise_dose_mask(B.matrix, result.mask, 3)
    with pytest.raises(ValueError, match="margin"):
        quantise_dose_mask(B, result.mask, 3, margin=-0.5)
    with pytest.raises(ValueError, match="mirrors as an array"):
        showable_rays(B.rays, np.ones(B.rays.shape, np.float32))
    with pytest.raises(ValueError, match="shifts_um"):
        robust_transport(labels, B.grid, B.rays, 0.8, shifts_um=[[np.nan, 0.0]])
