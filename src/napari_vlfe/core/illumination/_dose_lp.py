"""The dose LP of :func:`~napari_vlfe.core.illumination.dose.dose_mask` (its rows, bounds and objective
for both objectives, the budget repair after every solve) and its exact solution by HiGHS."""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from scipy import optimize, sparse

from napari_vlfe.core.illumination.solvers import _csr_matvec
from napari_vlfe.core.illumination.transport import TransportMatrix
from napari_vlfe.core.labels import LABEL_E, LABEL_N


@numba.njit(parallel=True, cache=True, nogil=True)
def _column_min(indptr, indices, row_factor, out):
    """For each column of a CSC matrix, the smallest ``row_factor`` over its rows (1 if none)."""
    for j in numba.prange(indptr.size - 1):
        smallest = 1.0
        for p in range(indptr[j], indptr[j + 1]):
            smallest = min(smallest, row_factor[indices[p]])
        out[j] = smallest


@dataclass
class _LP:
    """min c.x  s.t.  K x >= q,  lower <= x <= upper; x = (r over the active rays, extra).

    K is kept as its CSC arrays (``csc``) and its CSR arrays (``csr``): (indptr, indices, data)."""

    csc: tuple
    csr: tuple
    shape: tuple
    c: np.ndarray
    q: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    active: np.ndarray  # the rays (columns of B) of x[:n_rays]
    n_rays: int
    rows_e: np.ndarray  # rows of B in the E block of K
    rows_n: np.ndarray  # rows of B in the N block of K
    objective: str = "light"
    d: np.ndarray | None = None  # doses of the E rows (B's units)
    b: np.ndarray | None = None  # budgets of the N rows
    priority: float = 1.0

    @property
    def m_e(self) -> int:
        return int(self.rows_e.size)

    def doses(self, r: np.ndarray) -> np.ndarray:
        """K (r, 0): B_E r on the E rows, -B_N r on the N rows (parallel kernel, unscaled)."""
        x = np.zeros(self.shape[1])
        x[:self.n_rays] = r
        return _csr_matvec(*self.csr, x, np.empty(self.shape[0]))

    def feasible_objective(self, r: np.ndarray) -> tuple[np.ndarray, float]:
        """The budget-repaired r (over the active rays) and its objective in the LP's sense (min):
        a point every budget allows, so its value bounds the optimum from above.

        The repair dims the rays through over-budget N voxels: each ray through a voxel i over its
        budget is scaled by the smallest b_i / (B r)_i among the voxels it crosses. Then every voxel
        i receives at most b_i (each of its rays was scaled by at most b_i / (B r)_i) and no other
        dose rises (r >= 0, B >= 0). Exact in arithmetic; repeated (up to 4 times) with a margin of
        1e-9 against rounding."""
        r = np.clip(r, 0.0, 1.0)
        Kx = self.doses(r)
        for _ in range(4):
            v_n = -Kx[self.m_e:]
            over = v_n > self.b
            if not over.any():
                break
            row_factor = np.ones(self.shape[0])
            row_factor[self.m_e:][over] = self.b[over] / v_n[over] * (1 - 1e-9)
            ray_factor = np.empty(self.shape[1])
            _column_min(self.csc[0], self.csc[1], row_factor, ray_factor)
            r = r * ray_factor[:self.n_rays]
            Kx = self.doses(r)
        ratio = Kx[:self.m_e] / self.d
        if self.objective == "light":
            return r, float(r.sum() + self.priority * np.maximum(0.0, 1.0 - ratio).sum())
        return r, -float(ratio.min()) if ratio.size else 0.0

    @property
    def nnz(self) -> int:
        return int(self.csc[0][-1])

    def matrix(self) -> sparse.csc_matrix:
        return sparse.csc_matrix(self.csc[::-1], shape=self.shape)


def _build_lp(transport: TransportMatrix, d_abs: np.ndarray, b_abs: np.ndarray, objective: str,
              dose_priority: float | None, showable: np.ndarray | None = None) -> _LP:
    """The LP of ``objective`` over the rays that reach an E voxel with a dose (no other ray helps:
    it only adds light, and light on N), among the ``showable`` ones (flat bool over the rays,
    default all), and the N voxels with a finite budget.

    Built from B's CSC arrays by slicing, without general sparse indexing (which copies B several
    times at the paper's scale)."""
    B = sparse.csc_matrix(transport.matrix)
    n_rows_b = B.shape[0]
    e_all = np.flatnonzero(transport.row_class == LABEL_E)
    n_all = np.flatnonzero(transport.row_class == LABEL_N)
    rows_e = e_all[d_abs > 0]
    rows_n = n_all[np.isfinite(b_abs)]
    # K stores float32 values: the doses in q are rounded alike, or a voxel no ray reaches (s = 1
    # exactly) misses its row by the rounding, and HiGHS calls the LP infeasible (opaque scenes)
    d = d_abs[d_abs > 0].astype(np.float32).astype(np.float64)
    b = b_abs[np.isfinite(b_abs)]
    m_e, m_n = rows_e.size, rows_n.size
    # K's row of each row of B (E rows first, then N rows), -1 for rows that impose nothing
    new_row = np.full(n_rows_b, -1, dtype=np.int64)
    new_row[rows_e] = np.arange(m_e)
    new_row[rows_n] = m_e + np.arange(m_n)
    sign = np.zeros(n_rows_b, dtype=np.float32)
    sign[rows_e], sign[rows_n] = 1.0, -1.0
    is_dose_row = np.zeros(n_rows_b, dtype=bool)
    is_dose_row[rows_e] = True
    hits = np.append(is_dose_row[B.indices].astype(np.int64), 0)
    per_column = np.add.reduceat(hits, B.indptr[:-1]) if B.shape[1] else np.zeros(0, np.int64)
    per_column[np.diff(B.indptr) == 0] = 0
    if showable is not None:
        per_column[~showable] = 0  # a ray no mirror shows is no variable: it stays off
    active = np.flatnonzero(per_column > 0)
    starts, ends = B.indptr[active], B.indptr[active + 1]
    lengths = ends - starts
    take = np.repeat(starts - np.r_[0, np.cumsum(lengths)[:-1]], lengths) + np.arange(int(lengths.sum()))
    rows = new_row[B.indices[take]]
    keep = rows >= 0
    data = (B.data[take] * sign[B.indices[take]])[keep].astype(np.float32)
    indices = rows[keep].astype(np.int32)
    counts = np.add.reduceat(np.append(keep.astype(np.int64), 0), np.r_[0, np.cumsum(lengths)[:-1]]) \
        if active.size else np.zeros(0, np.int64)
    counts[lengths == 0] = 0
    n = active.size
    m = m_e + m_n
    if objective == "light":
        # x = (r, s): s_i in [0, 1] is the share of E voxel i's dose that is missing; a unit of it
        # costs dose_priority units of light (default: every active ray on), so a reachable dose
        # is met before light is saved, and an unreachable one is reported short, not infeasible
        # and at least twice what any E voxel's best ray costs per share of its dose (d_i / max_j
        # B_ij): that ray is always worth lighting where the budgets allow, even alone and short
        best = np.zeros(m_e)
        on_e = indices < m_e
        np.maximum.at(best, indices[on_e], data[on_e].astype(np.float64))
        reached = best > 0
        need = float(np.max(2.0 * d[reached] / best[reached])) if reached.any() else 0.0
        priority = max(float(n), need) if dose_priority is None else float(dose_priority)
        extra_indices = np.arange(m_e, dtype=np.int32)
        extra_data = d.astype(np.float32)
        extra_counts = np.ones(m_e, dtype=np.int64)
        c = np.r_[np.ones(n), np.full(m_e, priority)]
        q = np.r_[d, -b]
        lower, upper = np.zeros(n + m_e), np.ones(n + m_e)
    else:
        # x = (r, t): every E voxel receives at least t times its dose; maximise t. t is at most
        # what every ray on gives the weakest voxel, a finite bound the first-order method needs
        row_sums = np.bincount(indices[indices < m_e], weights=data[indices < m_e].astype(np.float64), minlength=m_e)
        t_max = float(np.min(row_sums / d)) if m_e else 0.0
        extra_indices = np.arange(m_e, dtype=np.int32)
        extra_data = (-d).astype(np.float32)
        extra_counts = np.array([m_e], dtype=np.int64)
        c = np.r_[np.zeros(n), -1.0]
        q = np.r_[np.zeros(m_e), -b]
        lower, upper = np.zeros(n + 1), np.r_[np.ones(n), t_max]
    indptr = np.zeros(n + extra_counts.size + 1, dtype=np.int64)
    np.cumsum(np.r_[counts, extra_counts], out=indptr[1:])
    csc = (indptr, np.r_[indices, extra_indices].astype(np.int32), np.r_[data, extra_data].astype(np.float32))
    shape = (m, n + extra_counts.size)
    csr_matrix = sparse.csc_matrix(csc[::-1], shape=shape).tocsr()
    csr = (csr_matrix.indptr.astype(np.int64), csr_matrix.indices.astype(np.int32), csr_matrix.data.astype(np.float32))
    return _LP(csc, csr, shape, c, q, lower, upper, active, n, rows_e, rows_n, objective, d, b,
               priority if objective == "light" else 1.0)


def _solve_exact(lp: _LP, time_limit_s: float | None = None) -> tuple[np.ndarray, dict]:
    K = lp.matrix().astype(np.float64)
    options = {} if time_limit_s is None else {"time_limit": float(time_limit_s)}
    result = optimize.linprog(lp.c, A_ub=-K, b_ub=-lp.q, bounds=np.column_stack([lp.lower, lp.upper]),
                              method="highs", options=options)
    if result.status != 0 or result.x is None:
        raise RuntimeError(f"HiGHS did not solve the dose LP ({lp.shape[0]:,} rows, {lp.shape[1]:,} columns, "
                           f"{lp.nnz:,} non-zeros): {result.message}")
    return result.x, {"iterations": int(getattr(result, "nit", 0)), "converged": True, "objective": float(result.fun)}
