"""Dose masks robust to a calibration error, checked in the simulator with its misalignment effect
(the rays landing shifted against the geometry the mask was planned for)."""

import numpy as np
import pytest

from napari_vlfe.core.illumination.dose import dose_mask, open_field_dose
from napari_vlfe.core.illumination.robust import calibration_shifts, robust_transport
from napari_vlfe.core.illumination.transport import transport_matrix
from napari_vlfe.core.labels import LABEL_N
from napari_vlfe.core.simulation.engine import simulate
from napari_vlfe.core.simulation.samples import random_sphere_labels
from napari_vlfe.core.simulation.scene import Effect, Scene


def _worst_n(side, grid, labels, B, mask, shift_um, alpha):
    """Brightest N voxel over its budget when the rays land ``shift_um`` (dx, dy) off, simulated."""
    scene = Scene(grid, [], side, side, np.asarray(mask, np.float64),
                  [Effect("attenuation"), Effect("misalignment", {"shift_um": list(shift_um), "scale": 1.0})],
                  labels=labels, label_transmission=alpha)
    light = simulate(scene).illumination.astype(np.float64).ravel()[B.voxel_index]
    return float(light[B.row_class == LABEL_N].max() / (0.02 * open_field_dose(grid, B.rays)))


def test_a_robust_mask_keeps_the_budgets_of_every_shift_it_was_planned_for(small_illumination):
    """Half a lenslet of calibration error: the nominal mask puts N at several times its budget; the
    mask planned for a 5 x 5 grid of shifts keeps every budget at those shifts in the simulator and
    stays within 10 % between them, at the price of a weaker E dose (measured here: 0.32 -> 0.20 of
    the dose at the weakest E voxel)."""
    side, rays, grid = small_illumination
    d = rays.lenslet_spacing_um
    labels = random_sphere_labels(grid, 0.08, seed=4)
    B = transport_matrix(labels, grid, rays, alpha=0.8)
    nominal = dose_mask(B, 0.1, 0.02, method="exact")
    robust = robust_transport(labels, grid, rays, 0.8, shifts_um=calibration_shifts(d / 2, 5))
    planned = dose_mask(robust, 0.1, 0.02, method="exact")
    assert planned.metrics.budgets_met and planned.metrics.n_e == nominal.metrics.n_e
    assert planned.metrics.weakest_fraction <= nominal.metrics.weakest_fraction  # the price
    on_grid = [(d / 2, 0.0), (0.0, -d / 2), (d / 2, d / 2), (-d / 4, d / 4)]
    between = [(0.3 * d, -0.2 * d), (-0.37 * d, 0.41 * d)]
    assert max(_worst_n(side, grid, labels, B, nominal.mask, s, 0.8) for s in on_grid) > 2.0
    for shift in on_grid + [(0.0, 0.0)]:
        assert _worst_n(side, grid, labels, B, planned.mask, shift, 0.8) <= 1 + 1e-5, shift
    for shift in between:
        assert _worst_n(side, grid, labels, B, planned.mask, shift, 0.8) <= 1.1, shift


def test_calibration_shifts_and_arguments():
    shifts = calibration_shifts(2.0, 3)
    assert shifts.shape == (9, 2) and {tuple(s) for s in shifts} >= {(0.0, 0.0), (2.0, -2.0), (-2.0, 2.0)}
    assert calibration_shifts(0.0, 1).tolist() == [[0.0, 0.0]]
    for bad in (-1.0, np.nan):
        with pytest.raises(ValueError, match="uncertainty_um"):
            calibration_shifts(bad)
    with pytest.raises(ValueError, match="steps"):
        calibration_shifts(1.0, 0)
