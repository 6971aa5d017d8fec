"""Dose masks robust to the calibration's error: every N budget kept for every shift of T within
its uncertainty.

The calibration T says where each DMD ray lands in the sample; a residual error shifts the whole
illumination light field laterally (the closed loop's ``misalignment``: rays land at
``x + shift``). A ray landing ``shift`` away from its nominal place meets the voxels a nominal ray
would meet at ``x - shift``: B under a shift is B of the same labels on a grid moved by ``-shift``.
:func:`robust_transport` stacks, under the nominal B, the N rows of B at every shift of a grid
spanning the uncertainty; :func:`~napari_vlfe.core.illumination.dose.dose_mask` on it plans doses
on the nominal rows and keeps every budget at every shift of the grid. The price, a lower E dose or
more light, is what the user weighs (``docs/dose_masks.md``).
"""

from __future__ import annotations

import numpy as np
from scipy import sparse

from napari_vlfe.core.grid import VolumeGrid
from napari_vlfe.core.illumination.transport import TransportMatrix, transport_matrix
from napari_vlfe.core.labels import LABEL_N, check_labels
from napari_vlfe.core.optics.rays import RayBundle

__all__ = ["calibration_shifts", "robust_transport"]


def calibration_shifts(uncertainty_um: float, steps: int = 5) -> np.ndarray:
    """The lateral shifts (dx, dy) um of a square grid of ``steps`` x ``steps`` over
    ``[-uncertainty, +uncertainty]`` per axis (the nominal (0, 0) included for odd ``steps``)."""
    if not (np.isfinite(uncertainty_um) and uncertainty_um >= 0):
        raise ValueError(f"uncertainty_um must be a finite length >= 0, got {uncertainty_um!r}")
    if isinstance(steps, bool) or int(steps) != steps or steps < 1:
        raise ValueError(f"steps must be a positive integer, got {steps!r}")
    axis = np.linspace(-uncertainty_um, uncertainty_um, int(steps)) if steps > 1 else np.zeros(1)
    dx, dy = np.meshgrid(axis, axis, indexing="xy")
    return np.column_stack([dx.ravel(), dy.ravel()])


def robust_transport(labels, grid: VolumeGrid, rays: RayBundle, alpha: float = 0.9, *, shifts_um,
                     **transport_options) -> TransportMatrix:
    """B with the N rows of every shifted B stacked under it, for a dose mask that keeps every
    budget at every shift.

    Parameters
    ----------
    labels, grid, rays, alpha
        As in :func:`~napari_vlfe.core.illumination.transport.transport_matrix`.
    shifts_um : array (K, 2)
        Lateral shifts (dx, dy) um of the illumination rays against the nominal T
        (:func:`calibration_shifts`; e.g. the calibration's residual, or +-1 lenslet in the sample).
    **transport_options
        ``model``, ``directions_per_pixel``, ... of ``transport_matrix``.

    Returns
    -------
    TransportMatrix
        Rows: the nominal E and N rows, then for each shift the N rows (class N, their voxels
        repeated in ``voxel_index``); doses are asked on the nominal E rows only.

    Notes
    -----
    Under a shift s, ray j lands where the nominal ray meets the voxels at ``p - s``:
    ``B_s = B(labels, grid moved by -s)``. The robust LP keeps ``B_s,N r <= b`` for every s of the
    grid; between grid points the budget holds to the extent the light varies linearly with s
    (a step of d / 4 or finer keeps the error small: tested against the simulator's misalignment).
    """
    labels = check_labels(labels, grid)
    shifts = np.asarray(shifts_um, dtype=np.float64).reshape(-1, 2)
    if not np.all(np.isfinite(shifts)):
        raise ValueError("shifts_um must be finite (dx, dy) pairs in um")
    nominal = transport_matrix(labels, grid, rays, alpha, **transport_options)
    is_n = nominal.row_class == LABEL_N
    blocks, voxels = [nominal.matrix], [nominal.voxel_index]
    z0, y0, x0 = grid.origin_um
    for dx, dy in shifts:
        if dx == 0 and dy == 0:
            continue  # the nominal rows are there already
        moved = VolumeGrid(grid.shape, grid.spacing_um, (z0, y0 - dy, x0 - dx))
        shifted = transport_matrix(labels, moved, rays, alpha, **transport_options)
        blocks.append(sparse.csr_matrix(shifted.matrix)[np.flatnonzero(is_n)])
        voxels.append(nominal.voxel_index[is_n])
    matrix = sparse.vstack(blocks, format="csc")
    row_class = np.concatenate([nominal.row_class] + [nominal.row_class[is_n]] * (len(blocks) - 1))
    return TransportMatrix(matrix.astype(np.float32), np.concatenate(voxels), row_class, rays, grid, nominal.model,
                           nominal.directions_per_pixel)
