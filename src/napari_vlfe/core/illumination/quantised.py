"""Dose masks on the mirrors' grey levels: rounded so that every budget holds, then repaired so
that every dose the levels allow is met.

A DMD shows a continuous mask r in [0, 1] as L + 1 grey levels (L = 2^K - 1 for K binary-weighted
bit planes, L = K for K equal frames). Rounding to the nearest level can put an N voxel over its
budget; rounding down keeps every budget (B >= 0) but takes up to 1 / L of each ray's light, so an E
voxel planned exactly at its dose falls short of it. The repair raises rays one level at a time
where that helps a short E voxel and every N voxel the ray reaches has room for one more level of
it, the rays in the order of the dose they add per light at N (their "sensitivity"), until no dose
is short or no ray can be raised. Every step keeps every budget, so the result does; whether every
dose is met is measured (:func:`~napari_vlfe.core.illumination.dose.dose_metrics`) and reported.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numba
import numpy as np
from scipy import sparse

from napari_vlfe.core.illumination.dose import (
    DOSE_TOLERANCE,
    DoseMetrics,
    _b_full,
    _d_full,
    _per_row,
    dose_metrics,
    open_field_dose,
    showable_rays,
)
from napari_vlfe.core.illumination.solvers import segment_sums
from napari_vlfe.core.illumination.transport import TransportMatrix
from napari_vlfe.core.labels import LABEL_E, LABEL_N
from napari_vlfe.core.optics.mla2 import levels_down

__all__ = ["QuantisedMask", "quantise_dose_mask"]

# the budgets are kept with this relative margin against float32 coefficients and summation order
BUDGET_MARGIN = 1e-6

@dataclass
class QuantisedMask:
    """A mask on ``levels + 1`` grey levels: ``mask`` (V, U, T, S) float64 multiples of 1 / levels,
    ``level`` int (V, U, T, S) its levels, its metrics (B r afresh), the rays raised by the repair
    and how long it took."""

    mask: np.ndarray
    level: np.ndarray
    levels: int
    metrics: DoseMetrics
    raised: int
    time_s: float


@numba.njit(cache=True, nogil=True)
def _repair(order, indptr, indices, data, level, levels, deficit, slack, is_e, max_passes):
    """Raise rays one level at a time, in ``order``, where it helps a short E row and fits every N row's
    slack. ``deficit`` (E rows: dose still missing) and ``slack`` (N rows: room under the budget) are
    updated in place; returns how many levels were added."""
    step = 1.0 / levels
    raised = 0
    for _ in range(max_passes):
        added = 0
        for j in order:
            if level[j] >= levels:
                continue
            helps = False
            fits = True
            for p in range(indptr[j], indptr[j + 1]):
                row = indices[p]
                if is_e[row]:
                    if deficit[row] > 0.0:
                        helps = True
                elif data[p] * step > slack[row]:
                    fits = False
                    break
            if not (helps and fits):
                continue
            level[j] += 1
            added += 1
            for p in range(indptr[j], indptr[j + 1]):
                row = indices[p]
                if is_e[row]:
                    deficit[row] -= data[p] * step
                else:
                    slack[row] -= data[p] * step
        raised += added
        if added == 0:
            break
        short = False
        for row in range(deficit.shape[0]):
            if is_e[row] and deficit[row] > 0.0:
                short = True
                break
        if not short:
            break
    return raised


def quantise_dose_mask(transport: TransportMatrix, mask, levels: int, dose=0.3, budget=0.05, *,
                       repair: bool = True, margin: float = 0.0, mirrors="nominal",
                       max_passes: int = 64) -> QuantisedMask:
    """A dose mask on ``levels + 1`` grey levels that keeps every N budget and meets every dose the
    levels allow.

    Parameters
    ----------
    transport : TransportMatrix
        The B the mask was planned with (line or beam model).
    mask : array (V, U, T, S) in [0, 1]
        The continuous mask (e.g. :func:`~napari_vlfe.core.illumination.dose.dose_mask`'s).
    levels : int
        L: the mask's values become multiples of 1 / L (2^K - 1 for K bit planes, K for K equal frames).
    dose, budget : float or array
        As in :func:`~napari_vlfe.core.illumination.dose.dose_mask` (fractions of the open-field dose).
    repair : bool
        After rounding down, raise rays level by level where a dose is short and the budgets allow
        (default); False: rounding down alone.
    margin : float
        The repair aims at ``(1 + margin)`` times each dose, the plan's headroom
        (:func:`~napari_vlfe.core.illumination.dose.dose_mask`'s ``margin``); the metrics judge against the dose.
    mirrors : "nominal", Mla2Geometry, bool array or None
        The rays the DMD shows (:func:`~napari_vlfe.core.illumination.dose.showable_rays`): the others
        are set dark and never raised, so the result is what the frames show.
    max_passes : int
        Passes over the rays; each raises every ray that helps and fits by at most one level.

    Returns
    -------
    QuantisedMask
        Budgets hold in every case (each step is checked against every N voxel's remaining room,
        with a relative margin of 1e-6); ``metrics`` say how many doses are met.

    Notes
    -----
    Rounding down, ``r_j -> floor(L r_j) / L``, lowers no ray, so ``B_N r <= b`` still holds. A short
    E voxel i (``(B_E r)_i < d_i``) is then helped by raising a ray j through it by 1 / L, allowed where
    ``B_kj / L <= b_k - (B_N r)_k`` for every N voxel k it reaches. Rays are tried in decreasing order of
    ``sum_E B_ij / (1 + sum_N B_kj / b_k)``: the dose a ray adds per share of the budgets it uses.
    """
    if not isinstance(transport, TransportMatrix):
        raise ValueError(f"transport must be a TransportMatrix, got {type(transport).__name__}")
    if isinstance(levels, bool) or int(levels) != levels or not 1 <= levels <= 65535:
        raise ValueError(f"levels must be an integer in [1, 65535], got {levels!r}")
    levels = int(levels)
    if isinstance(margin, bool) or not isinstance(margin, (int, float)) or not 0 <= margin < 1:
        raise ValueError(f"margin must be a fraction in [0, 1), got {margin!r}")
    mask = np.asarray(mask, dtype=np.float64)
    if mask.shape != transport.rays.shape:
        raise ValueError(f"mask has shape {mask.shape}; B's rays are {transport.rays.shape}")
    if not np.all(np.isfinite(mask)) or mask.min(initial=0) < 0 or mask.max(initial=0) > 1:
        raise ValueError("mask values must be finite and in [0, 1]")
    start = time.perf_counter()
    d = _d_full(transport, _per_row("dose", dose, transport, LABEL_E, allow_inf=False))
    b = _b_full(transport, _per_row("budget", budget, transport, LABEL_N, allow_inf=True))
    unit = open_field_dose(transport.grid, transport.rays)
    level = levels_down(mask.ravel(), levels)  # as the DMD frames round it
    showable = showable_rays(transport.rays, mirrors)
    if showable is not None:
        level[~showable] = 0  # no mirror shows these rays: what the frames show has them dark
    raised = 0
    if repair and transport.matrix.nnz:
        B = sparse.csc_matrix(transport.matrix)
        B.sort_indices()
        light = B @ (level / levels)
        is_e = transport.row_class == LABEL_E
        deficit = np.where(is_e, d * unit * (1 + float(margin) + DOSE_TOLERANCE) - light, 0.0)
        budget_abs = np.where(np.isfinite(b), b * unit, np.inf)
        slack = np.where(is_e, np.inf, budget_abs * (1 - BUDGET_MARGIN) - light)
        slack = np.maximum(slack, 0.0)
        data = B.data.astype(np.float64)
        on_e = is_e[B.indices]
        gain = segment_sums(B.indptr, np.where(on_e, data, 0.0))
        used = segment_sums(B.indptr, np.where(on_e, 0.0, data / np.maximum(budget_abs[B.indices], 1e-300)))
        score = gain / (1.0 + used)
        order = np.flatnonzero((gain > 0) & (level < levels) & (True if showable is None else showable))
        order = order[np.argsort(-score[order], kind="stable")]
        if order.size and (deficit > 0).any():
            raised = int(_repair(order.astype(np.int64), B.indptr.astype(np.int64), B.indices.astype(np.int64), data,
                                 level, levels, deficit, slack, is_e.astype(np.uint8), int(max_passes)))
    quantised = (level / levels).reshape(transport.rays.shape)
    metrics = dose_metrics(transport, quantised, d, b)
    return QuantisedMask(quantised, level.reshape(transport.rays.shape), levels, metrics, raised,
                         time.perf_counter() - start)
