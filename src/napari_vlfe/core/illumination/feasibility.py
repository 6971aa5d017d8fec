"""Per E object, what the N budgets allow it: the share of its dose reachable, and the budget its whole
dose needs (exact LPs, HiGHS), beside what S2 gives it."""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
from scipy import ndimage, optimize, sparse

from napari_vlfe.core.illumination.dose import DOSE_TOLERANCE, _per_row, open_field_dose
from napari_vlfe.core.illumination.metrics import mask_rays
from napari_vlfe.core.illumination.transport import TransportMatrix
from napari_vlfe.core.labels import LABEL_E, LABEL_N
from napari_vlfe.core.progress import ProgressCallback, report
from napari_vlfe.core.threads import current_threads

__all__ = ["TargetFeasibility", "TARGET_HEADER", "target_feasibility"]


@dataclass
class TargetFeasibility:
    """One E object: what it can get within the N budgets, and what it would take."""

    label: int
    n_voxels: int
    dose: float  # required (the smallest over its voxels), fraction of F
    reachable_fraction: float  # largest t with every voxel >= t * its dose within the budgets (alone)
    budget_needed: float  # smallest uniform N budget (fraction of F) that gives it its full dose; inf: none does
    s2_fraction: float  # what the S2 mask gives its weakest voxel, over its dose (nan: not given)

    @property
    def reachable(self) -> bool:
        return self.reachable_fraction >= 1 - DOSE_TOLERANCE

    def as_row(self) -> list[str]:
        return [str(self.label), str(self.n_voxels), f"{self.dose:.3f}", f"{self.reachable_fraction:.3f}",
                "yes" if self.reachable else "no",
                "unreachable" if math.isinf(self.budget_needed) else f"{self.budget_needed:.4f}",
                "-" if math.isnan(self.s2_fraction) else f"{self.s2_fraction:.3f}",
                "-" if math.isnan(self.s2_fraction) else ("dropped" if self.s2_fraction <= 0 else "lit")]


#: the column names of :meth:`TargetFeasibility.as_row`
TARGET_HEADER = ["object", "voxels", "dose", "reachable share of dose", "reachable", "N budget needed",
                 "S2 share of dose", "S2"]


def target_feasibility(transport: TransportMatrix, dose=0.3, budget=0.05, objects=None, s2_mask=None,
                       progress: ProgressCallback = None) -> list[TargetFeasibility]:
    """For each E object alone: the largest share of its dose reachable within the N budgets, and
    the N budget it needs for its whole dose (exact LPs, HiGHS).

    Parameters
    ----------
    objects : (Z, Y, X) int array, optional
        Object ids (0 = none) on the labels' grid; default the connected components of E
        (face-connected).
    s2_mask : (V, U, T, S) array, optional
        The S2 mask, to show which objects S2 leaves dark.

    Notes
    -----
    For object k with rows E_k, dose d and the rays R_k that reach it (no other ray can help it):
    reachable share = max t s.t. B_{E_k,R_k} r >= t d, B_{N,R_k} r <= b, 0 <= r <= 1 (capped at
    what every ray on gives); N budget needed = min z s.t. B_{E_k,R_k} r >= d, B_{N,R_k} r <= z,
    0 <= r <= 1, inf when even z = inf leaves it short (an opaque path, too few rays). Each object
    is taken alone: objects that share N voxels compete for their budget, which
    :func:`dose_mask` settles jointly.
    """
    d = _per_row("dose", dose, transport, LABEL_E, allow_inf=False)
    b = _per_row("budget", budget, transport, LABEL_N, allow_inf=True)
    unit = open_field_dose(transport.grid, transport.rays)
    grid_shape = transport.grid.shape
    e_rows = np.flatnonzero(transport.row_class == LABEL_E)
    n_rows = np.flatnonzero(transport.row_class == LABEL_N)
    if objects is None:
        e_volume = np.zeros(grid_shape, dtype=bool)
        e_volume.ravel()[transport.voxel_index[e_rows]] = True
        objects, _ = ndimage.label(e_volume)
    objects = np.asarray(objects)
    if objects.shape != grid_shape:
        raise ValueError(f"objects must be on the labels' grid {grid_shape}, got shape {objects.shape}")
    ids = objects.ravel()[transport.voxel_index[e_rows]]
    B = sparse.csr_matrix(transport.matrix)
    B_n_all = B[n_rows].tocsc()
    s2_dose = None
    if s2_mask is not None:
        s2_dose = (B[e_rows] @ mask_rays(transport, s2_mask, "s2_mask")) / unit
    labels = [int(i) for i in np.unique(ids) if i != 0]

    def one(label: int) -> TargetFeasibility:
        mine = ids == label
        wanted = mine & (d > 0)
        rows_k = e_rows[wanted]
        d_k = d[wanted] * unit
        B_k = B[rows_k].tocsc()
        rays = np.flatnonzero(np.diff(B_k.indptr) > 0)
        s2 = math.nan
        if s2_dose is not None and wanted.any():
            s2 = float(np.min(s2_dose[wanted] / d[wanted]))
        if rays.size == 0 or rows_k.size == 0:
            return TargetFeasibility(label, int(mine.sum()), float(d[mine].min()) if mine.any() else 0.0,
                                     0.0 if rows_k.size else math.inf, math.inf if rows_k.size else 0.0, s2)
        A_e = B_k[:, rays].tocsr()
        A_n = B_n_all[:, rays].tocsr()
        reached = np.diff(A_n.indptr) > 0
        A_n, b_k = A_n[reached], b[reached] * unit
        finite = np.isfinite(b_k)
        n = rays.size
        t_max = float(np.min(np.asarray(A_e.sum(axis=1)).ravel() / d_k))
        # reachable share: max t
        A_ub = sparse.vstack([sparse.hstack([-A_e, d_k[:, None]]),
                              sparse.hstack([A_n[finite], sparse.csr_matrix((int(finite.sum()), 1))])]).tocsr()
        res = optimize.linprog(np.r_[np.zeros(n), -1.0], A_ub=A_ub, b_ub=np.r_[np.zeros(rows_k.size), b_k[finite]],
                               bounds=np.column_stack([np.zeros(n + 1), np.r_[np.ones(n), t_max]]), method="highs")
        share = float(res.x[-1]) if res.status == 0 else 0.0
        # budget needed: min z, infeasible when all rays on still leave it short
        if t_max < 1 - DOSE_TOLERANCE:
            needed = math.inf
        elif A_n.shape[0] == 0:
            needed = 0.0
        else:
            A_ub = sparse.vstack([sparse.hstack([-A_e, sparse.csr_matrix((rows_k.size, 1))]),
                                  sparse.hstack([A_n, -np.ones((A_n.shape[0], 1))])]).tocsr()
            res = optimize.linprog(np.r_[np.zeros(n), 1.0], A_ub=A_ub, b_ub=np.r_[-d_k, np.zeros(A_n.shape[0])],
                                   bounds=np.column_stack([np.zeros(n + 1), np.r_[np.ones(n), np.inf]]),
                                   method="highs")
            needed = float(res.x[-1]) / unit if res.status == 0 else math.inf
        return TargetFeasibility(label, int(mine.sum()), float(d[wanted].min()), min(share, t_max), needed, s2)

    # the objects' LPs side by side on the step's threads (HiGHS releases the GIL), in object order
    table: list[TargetFeasibility] = []
    workers = max(1, min(current_threads(), len(labels)))
    pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="napari-vlfe feasibility")
    try:
        for count, row in enumerate(pool.map(one, labels)):
            table.append(row)
            report(progress, count + 1, len(labels), "target feasibility")
    finally:
        # a cancel (the report raising) leaves the LPs not yet begun unbegun
        pool.shutdown(wait=False, cancel_futures=True)
    return table
