"""Dose-constrained masks: every E target its dose, every N voxel under its budget.

The ray-cast masks (S1-S3) say which rays are on; SART and FISTA fit v = 1 at E and 0 at N in least
squares. An optogenetics or bleaching experiment asks for bounds instead: each E voxel at least a
dose d_i (enough light to respond), each N voxel at most a budget b_i (below the level that
activates, bleaches or heats it), every mirror on for a fraction r_j in [0, 1] of the exposure.
That is a linear programme in the transport matrix B of Eq. 1 (v = B r), solved here two ways:
exactly with HiGHS (:func:`scipy.optimize.linprog`) as the reference, and by a restarted,
diagonally preconditioned primal-dual hybrid gradient (PDHG, the method of PDLP) whose products
with B are the parallel CSR kernels of :mod:`.solvers`, for the paper's Fig. 2 scale.

Units: doses and budgets are fractions of the **open-field dose** F (:func:`open_field_dose`), the
light a voxel of a transparent sample receives with every ray of the illumination light field on
for the whole exposure. ``dose=0.3, budget=0.05`` asks for 30 % of full light on every E voxel and
at most 5 % on any N voxel.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numba
import numpy as np
from scipy import ndimage, optimize, sparse

from napari_vlfe.core.grid import VolumeGrid
from napari_vlfe.core.illumination.metrics import mask_rays
from napari_vlfe.core.illumination.solvers import _csr_matvec, _norm
from napari_vlfe.core.illumination.transport import TransportMatrix
from napari_vlfe.core.labels import LABEL_E, LABEL_N
from napari_vlfe.core.optics.rays import RayBundle
from napari_vlfe.core.progress import ProgressCallback, report

__all__ = ["DOSE_OBJECTIVES", "DOSE_METHODS", "DoseMetrics", "DoseResult", "TargetFeasibility", "open_field_dose",
           "dose_mask", "dose_metrics", "scale_to_budgets", "target_feasibility", "row_values"]

#: "light": the least total light with every dose met; "weakest": the strongest weakest E voxel
DOSE_OBJECTIVES = ("light", "weakest")
#: "exact": HiGHS; "pdhg": restarted PDHG with a certified gap; "auto": exact up to EXACT_NNZ_LIMIT
DOSE_METHODS = ("auto", "pdhg", "exact")
# "auto" solves exactly up to this many non-zeros of the LP (HiGHS: 0.1 s at 18k, 15 s at 4.8M here)
EXACT_NNZ_LIMIT = 1_000_000
# a dose counts as met within this relative tolerance (float32 coefficients of B, solver tolerance)
DOSE_TOLERANCE = 1e-6


def open_field_dose(grid: VolumeGrid, rays: RayBundle) -> float:
    """F: the light one voxel of a transparent sample receives with every ray on, in B's units.

    Notes
    -----
    B weighs a ray's light in a voxel by its chord over dz (Eq. 1 with the exact traversal). The
    rays of one direction cross every plane z = const at a density of 1 / d^2 (one per lenslet,
    d the lenslet spacing in the sample); per unit area normal to the rays that is
    1 / (d^2 cos theta), so their chords in a voxel of volume dz dy dx sum to
    dz dy dx / (d^2 cos theta). Over the directions inside the NA, with
    1 / cos theta = sqrt(1 + (dy/dz)^2 + (dx/dz)^2) of each direction,

        F = (dy dx / d^2) * sum_k sqrt(1 + slope_y,k^2 + slope_x,k^2).

    A voxel away from the light field's lateral edges receives F on average (tested against the row
    sums of B).
    """
    _, dy, dx = grid.spacing_um
    slope_y, slope_x = rays.slopes()
    pupil = rays.pupil()
    secant = np.sqrt(1.0 + slope_y[pupil] ** 2 + slope_x[pupil] ** 2)
    return float(dy * dx / rays.lenslet_spacing_um**2 * secant.sum())


def row_values(transport: TransportMatrix, e_value, n_value, objects=None) -> np.ndarray:
    """One value per row of B: ``e_value`` at E rows, ``n_value`` at N rows.

    Each value is a number, or a mapping ``{object id: number}`` looked up in ``objects`` (an
    integer volume on the labels' grid, e.g. instance labels from a segmentation) at each row's
    voxel; a row whose object is not in the mapping gets the mapping's ``"default"`` entry."""
    n_rows = transport.matrix.shape[0]
    out = np.empty(n_rows, dtype=np.float64)
    ids = None
    if objects is not None:
        objects = np.asarray(objects)
        if objects.shape != transport.grid.shape:
            raise ValueError(f"objects must be on the labels' grid {transport.grid.shape}, got shape {objects.shape}")
        ids = objects.ravel()[transport.voxel_index]
    for cls, value, name in ((LABEL_E, e_value, "dose"), (LABEL_N, n_value, "budget")):
        rows = transport.row_class == cls
        if isinstance(value, dict):
            if ids is None:
                raise ValueError(f"a per-object {name} needs the objects volume")
            default = value.get("default", math.nan)
            lookup = np.array([value.get(int(i), default) for i in ids[rows]], dtype=np.float64)
            out[rows] = lookup
        else:
            out[rows] = float(value)
    return out


def _per_row(name: str, value, transport: TransportMatrix, cls: int, allow_inf: bool) -> np.ndarray:
    """A number or one value per row of B (only the rows of class ``cls`` are used), checked."""
    n_rows = transport.matrix.shape[0]
    rows = transport.row_class == cls
    if isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be a number or one number per row of B, got {value!r}")
    array = np.asarray(value, dtype=np.float64)
    if array.ndim == 0:
        array = np.full(n_rows, float(array))
    if array.shape != (n_rows,):
        raise ValueError(f"{name} must be a number or an array of one value per row of B ({n_rows}), "
                         f"got shape {array.shape}")
    picked = array[rows]
    if np.isnan(picked).any() or (picked < 0).any() or (not allow_inf and np.isinf(picked).any()):
        kind = "non-negative numbers or inf (no budget)" if allow_inf else "finite non-negative numbers"
        raise ValueError(f"{name} must be {kind} (fractions of the open-field dose), got "
                         f"{np.unique(picked[np.isnan(picked) | (picked < 0) | np.isinf(picked)])[:5].tolist()}")
    return picked


@dataclass
class DoseMetrics:
    """What a mask does against doses and budgets, all in fractions of the open-field dose F."""

    min_dose_e: float  # the weakest E voxel's dose
    mean_dose_e: float
    cv_dose_e: float  # coefficient of variation of the dose over E voxels
    weakest_fraction: float  # min over E of dose / required dose (>= 1: every dose met)
    doses_met: int  # E voxels at or above their dose
    n_e: int
    max_dose_n: float
    worst_budget_fraction: float  # max over N of dose / budget (<= 1: every budget kept)
    budgets_met: bool
    total_light: float  # sum of r: mirrors' on-time in full exposures
    fraction_lit: float  # total light over the rays inside the NA
    missing_dose: float  # sum over E of the missing share of each voxel's dose, max(0, 1 - dose / required)

    @property
    def feasible(self) -> bool:
        return self.budgets_met and self.doses_met == self.n_e

    def as_row(self) -> list[str]:
        return [f"{self.min_dose_e:.4f}", f"{self.mean_dose_e:.4f}", f"{self.cv_dose_e:.3f}",
                f"{self.doses_met}/{self.n_e}", f"{self.max_dose_n:.4f}", "yes" if self.budgets_met else "no",
                f"{self.total_light:.1f}"]


DOSE_METRIC_HEADER = ["min dose at E", "mean dose at E", "CV at E", "doses met", "max dose at N", "budgets kept",
                      "total light"]


def dose_metrics(transport: TransportMatrix, mask, dose, budget) -> DoseMetrics:
    """Doses v = B r at E and N in fractions of F, against the required doses and the budgets.

    ``v`` is computed with scipy's own sparse product in float64, not the solvers' kernels."""
    r = mask_rays(transport, mask)
    B = transport.matrix
    d = _per_row("dose", dose, transport, LABEL_E, allow_inf=False)
    b = _per_row("budget", budget, transport, LABEL_N, allow_inf=True)
    unit = open_field_dose(transport.grid, transport.rays)
    v = (sparse.csr_matrix(B) @ r) / unit
    is_e, is_n = transport.row_class == LABEL_E, transport.row_class == LABEL_N
    v_e, v_n = v[is_e], v[is_n]
    wanted = d > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(wanted, v_e / np.where(wanted, d, 1.0), np.inf)
        over = np.where(np.isfinite(b) & (b > 0), v_n / np.where(b > 0, b, 1.0), np.where(v_n > 0, np.inf, 0.0))
        over = np.where(np.isinf(b), 0.0, over)
    mean_e = float(v_e.mean()) if v_e.size else 0.0
    cv = float(v_e.std() / mean_e) if mean_e > 0 else 0.0
    met = int(np.count_nonzero(v_e >= d * (1 - DOSE_TOLERANCE)))
    n_pupil = transport.rays.n_rays_in_pupil
    return DoseMetrics(
        min_dose_e=float(v_e.min()) if v_e.size else 0.0, mean_dose_e=mean_e, cv_dose_e=cv,
        weakest_fraction=float(ratio.min()) if wanted.any() else math.inf, doses_met=met, n_e=int(v_e.size),
        max_dose_n=float(v_n.max()) if v_n.size else 0.0, worst_budget_fraction=float(over.max()) if over.size else 0.0,
        budgets_met=bool(np.all(v_n <= b * (1 + DOSE_TOLERANCE))), total_light=float(r.sum()),
        fraction_lit=float(r.sum() / n_pupil) if n_pupil else 0.0,
        missing_dose=float(np.sum(np.maximum(0.0, 1.0 - np.where(wanted, v_e / np.where(wanted, d, 1.0), 1.0)))))


def scale_to_budgets(transport: TransportMatrix, mask, budget) -> np.ndarray:
    """A mask scaled by the largest factor that keeps every N budget and every ray in [0, 1].

    How a binary or least-squares mask (S1-S3, SART, FISTA) is compared with a dose mask: dimmed
    until its brightest N voxel sits at its budget, or brightened until a mirror is fully on."""
    r = np.clip(np.asarray(mask, dtype=np.float64).ravel(), 0.0, None)
    b = _per_row("budget", budget, transport, LABEL_N, allow_inf=True)
    v_n = (sparse.csr_matrix(transport.matrix)[transport.row_class == LABEL_N] @ r) / open_field_dose(
        transport.grid, transport.rays)
    factor = 1.0 / r.max() if r.max() > 0 else 0.0
    lit = v_n > 0
    if lit.any():
        factor = min(factor, float(np.min(b[lit] / v_n[lit])))
    return (r * factor).reshape(np.shape(mask))


# ----------------------------------------------------------------------------------------------
# the linear programme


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
              dose_priority: float | None) -> _LP:
    """The LP of ``objective`` over the rays that reach an E voxel with a dose (no other ray helps:
    it only adds light, and light on N) and the N voxels with a finite budget.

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
        priority = float(n) if dose_priority is None else float(dose_priority)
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


@numba.njit(cache=True, nogil=True)
def _compressed_reductions(indptr, indices, data, outer_scale, inner_scale, outer_out, inner_out, use_max):
    """Max (or sum) of |a| * outer_scale[outer] * inner_scale[inner] over each outer and each inner
    index of a compressed matrix (outer = columns of CSC)."""
    outer_out[:] = 0.0
    inner_out[:] = 0.0
    for j in range(indptr.size - 1):
        for p in range(indptr[j], indptr[j + 1]):
            i = indices[p]
            value = abs(np.float64(data[p])) * outer_scale[j] * inner_scale[i]
            if use_max:
                outer_out[j] = max(outer_out[j], value)
                inner_out[i] = max(inner_out[i], value)
            else:
                outer_out[j] += value
                inner_out[i] += value


@numba.njit(parallel=True, cache=True, nogil=True)
def _column_min(indptr, indices, row_factor, out):
    """For each column of a CSC matrix, the smallest ``row_factor`` over its rows (1 if none)."""
    for j in numba.prange(indptr.size - 1):
        smallest = 1.0
        for p in range(indptr[j], indptr[j + 1]):
            smallest = min(smallest, row_factor[indices[p]])
        out[j] = smallest


@numba.njit(parallel=True, cache=True, nogil=True)
def _scaled_data(indptr, indices, data, outer_scale, inner_scale):
    out = np.empty(data.size, dtype=np.float32)
    for j in numba.prange(indptr.size - 1):
        for p in range(indptr[j], indptr[j + 1]):
            out[p] = np.float32(np.float64(data[p]) * outer_scale[j] * inner_scale[indices[p]])
    return out


def _ruiz_pock_chambolle(lp: _LP, n_ruiz: int = 10):
    """Row and column scalings D1, D2 of K: Ruiz equilibration (infinity norms towards 1), then
    Pock-Chambolle (alpha = 1), after which ||D1 K D2||_2 <= 1 (Pock & Chambolle 2011, Lemma 2)."""
    m, n = lp.shape
    d1, d2 = np.ones(m), np.ones(n)
    column, row = np.empty(n), np.empty(m)
    for _ in range(n_ruiz):
        _compressed_reductions(*lp.csc, d2, d1, column, row, True)
        d1 /= np.sqrt(np.where(row > 0, row, 1.0))
        d2 /= np.sqrt(np.where(column > 0, column, 1.0))
    _compressed_reductions(*lp.csc, d2, d1, column, row, False)
    d1 /= np.sqrt(np.where(row > 0, row, 1.0))
    d2 /= np.sqrt(np.where(column > 0, column, 1.0))
    return d1, d2


class _Products:
    """K x and K^T y of the scaled K with the parallel float32 CSR kernel of the solvers."""

    def __init__(self, lp: _LP, d1: np.ndarray, d2: np.ndarray):
        self.shape = lp.shape
        self.forward = (lp.csr[0], lp.csr[1], _scaled_data(*lp.csr, d1, d2))
        self.adjoint = (lp.csc[0], lp.csc[1], _scaled_data(*lp.csc, d2, d1))

    def matvec(self, x):
        return _csr_matvec(*self.forward, np.ascontiguousarray(x, dtype=np.float64), np.empty(self.shape[0]))

    def rmatvec(self, y):
        return _csr_matvec(*self.adjoint, np.ascontiguousarray(y, dtype=np.float64), np.empty(self.shape[1]))


def _pdhg(lp: _LP, tol: float, max_iter: int, time_limit_s: float | None, progress: ProgressCallback):
    """Restarted PDHG with a primal weight (Applegate et al. 2021, PDLP) on the scaled LP, stopped
    by a certified gap: the best budget-repaired primal point against the best dual bound."""
    d1, d2 = _ruiz_pock_chambolle(lp)
    op = _Products(lp, d1, d2)
    c, q_bound = d2 * lp.c, d1 * lp.q
    # "light": aim a little above each dose, so that the iterate (primal-feasible only to the
    # tolerance) meets the dose itself; the dual bound is still taken with the true doses
    q = q_bound.copy()
    if lp.objective == "light":
        q[:lp.m_e] *= 1 + tol / 4
    lower, upper = lp.lower / d2, lp.upper / d2
    eta = 0.99  # ||K|| <= 1 after the Pock-Chambolle scaling
    c_norm, q_norm = _norm(c), _norm(q)
    omega = c_norm / q_norm if c_norm > 1e-10 and q_norm > 1e-10 else 1.0
    x = np.clip(np.zeros(lp.shape[1]), lower, upper)
    y = np.zeros(lp.shape[0])
    Kx, Kty = op.matvec(x), op.rmatvec(y)

    def dual_bound(y, Kty):
        # every variable is boxed, so any y >= 0 bounds the optimum from below (weak duality):
        # min over the box of c.x - y.(K x - q)
        reduced = c - Kty
        return float(q_bound @ y + np.minimum(reduced * lower, reduced * upper).sum())

    def kkt(x, y, Kx, Kty, weight):
        primal = _norm(np.maximum(q - Kx, 0.0))
        gap = abs(c @ x - dual_bound(y, Kty))
        return math.sqrt(weight**2 * primal**2 + gap**2)

    start = time.perf_counter()
    best_r, best_primal = lp.feasible_objective(np.zeros(lp.n_rays))
    best_dual = dual_bound(y, Kty)
    sums = [np.zeros_like(x), np.zeros_like(y), np.zeros_like(Kx), np.zeros_like(Kty)]
    n_sum = 0
    last = (x.copy(), y.copy())
    last_kkt = kkt(x, y, Kx, Kty, omega)
    previous_candidate = math.inf
    since_restart = 0
    check_every = 16
    info = {"iterations": 0, "converged": False, "restarts": 0}
    k = 0
    for k in range(1, int(max_iter) + 1):
        tau, sigma = eta / omega, eta * omega
        x_next = np.clip(x - tau * (c - Kty), lower, upper)
        Kx_next = op.matvec(x_next)
        y_next = np.maximum(y + sigma * (q - 2.0 * Kx_next + Kx), 0.0)
        Kty_next = op.rmatvec(y_next)
        x, y, Kx, Kty = x_next, y_next, Kx_next, Kty_next
        for s, value in zip(sums, (x, y, Kx, Kty)):
            s += value
        n_sum += 1
        since_restart += 1
        if k % check_every:
            continue
        average = tuple(s / n_sum for s in sums)
        current_kkt = kkt(x, y, Kx, Kty, omega)
        average_kkt = kkt(*average, omega)
        candidate, candidate_kkt = ((x, y, Kx, Kty), current_kkt) if current_kkt <= average_kkt else (average,
                                                                                                       average_kkt)
        r, value = lp.feasible_objective((d2 * candidate[0])[:lp.n_rays])
        if value < best_primal:
            best_r, best_primal = r, value
        best_dual = max(best_dual, dual_bound(candidate[1], candidate[3]), dual_bound(y, Kty))
        if best_primal - best_dual <= tol * max(abs(best_primal), abs(best_dual), 1e-300):
            info["converged"] = True
            break
        if (candidate_kkt <= 0.2 * last_kkt or (candidate_kkt <= 0.8 * last_kkt and candidate_kkt > previous_candidate)
                or since_restart >= 0.36 * k):
            x, y, Kx, Kty = (a.copy() for a in candidate)
            dx, dy = _norm(x - last[0]), _norm(y - last[1])
            if dx > 1e-10 and dy > 1e-10:
                omega = math.exp(0.5 * math.log(dy / dx) + 0.5 * math.log(omega))
            last, last_kkt = (x.copy(), y.copy()), kkt(x, y, Kx, Kty, omega)
            sums = [np.zeros_like(x), np.zeros_like(y), np.zeros_like(Kx), np.zeros_like(Kty)]
            n_sum, since_restart, previous_candidate = 0, 0, math.inf
            info["restarts"] += 1
        else:
            previous_candidate = candidate_kkt
        if time_limit_s is not None and time.perf_counter() - start > time_limit_s:
            break
        if k % 64 == 0:
            report(progress, k, int(max_iter), "dose mask (PDHG)")
    info["iterations"] = k
    info["objective"] = best_primal
    info["dual_bound"] = best_dual
    info["certified_gap"] = (best_primal - best_dual) / max(abs(best_primal), abs(best_dual), 1e-300)
    return best_r, info


@dataclass
class DoseResult:
    """A dose mask and how it was found.

    ``mask`` is (V, U, T, S) float in [0, 1]; ``metrics`` are computed from B r afresh."""

    mask: np.ndarray
    objective: str
    method: str
    metrics: DoseMetrics
    objective_value: float  # "light": total light + dose_priority * missing dose; "weakest": min dose / required
    time_s: float
    iterations: int
    converged: bool
    info: dict = field(default_factory=dict)


def dose_mask(
    transport: TransportMatrix,
    dose=0.3,
    budget=0.05,
    *,
    objective: str = "light",
    method: str = "auto",
    tol: float = 1e-3,
    max_iter: int = 4000,
    time_limit_s: float | None = None,
    dose_priority: float | None = None,
    progress: ProgressCallback = None,
) -> DoseResult:
    """A continuous mask r in [0, 1] that gives every E voxel its dose and keeps every N voxel
    within its budget.

    Parameters
    ----------
    transport : TransportMatrix
        B of Eq. 1 with the sample's attenuation.
    dose : float or array
        Required dose at E, as a fraction of the open-field dose F: one number, or one per row of
        B (see :func:`row_values` for per-object doses). A row with dose 0 asks for nothing.
    budget : float or array
        Largest dose allowed at N, fraction of F; ``inf`` for no limit.
    objective : "light" or "weakest"
        ``"light"``: meet every dose with the least total light (sum of r); a dose that cannot be
        met within the budgets is met as far as it can, and the shortfall reported.
        ``"weakest"``: maximise the smallest ratio dose / required dose over E within the budgets
        (using all the light the budgets allow).
    method : "auto", "pdhg" or "exact"
        First-order primal-dual (large scenes) or HiGHS's LP solver (the reference); "auto" is
        exact up to ``EXACT_NNZ_LIMIT`` non-zeros of the LP, PDHG above.
    tol : float
        Relative KKT tolerance of PDHG (primal infeasibility, dual infeasibility, duality gap).
    max_iter, time_limit_s
        Limits of PDHG; ``time_limit_s`` also bounds HiGHS, which then raises RuntimeError.
    dose_priority : float, optional
        ``"light"`` only: the light one whole missing dose of one E voxel is worth; default the
        number of rays that reach E (all of them on), so a dose is met wherever it can be.

    Returns
    -------
    DoseResult
        Every budget holds in the returned mask (over-budget rays dimmed after the solve, then
        checked with scipy's float64 product in ``metrics``), whichever method and however early
        PDHG stopped; ``metrics`` say how far each dose is met.

    Notes
    -----
    With B_E and B_N the rows of B at E and N, d and b the doses and budgets times F:

    * ``"light"``: min sum_j r_j + w sum_i s_i  s.t.  B_E r + d s >= d,  B_N r <= b,
      0 <= r <= 1, 0 <= s <= 1 (s_i the missing share of voxel i's dose, w = ``dose_priority``);
    * ``"weakest"``: max t  s.t.  B_E r >= t d,  B_N r <= b,  0 <= r <= 1, 0 <= t <= t_max.

    Rays that reach no E voxel with a dose are off (they add only light, and light on N); N
    voxels with no budget or reached by no such ray impose nothing. PDHG: x <- proj(x - tau (c -
    K^T y)), y <- max(0, y + sigma (q - K (2 x_new - x))) on the LP scaled by Ruiz and
    Pock-Chambolle (so ||K|| <= 1 and tau = sigma = 0.99 / omega and 0.99 omega), restarted from
    the better of the last and the averaged iterate when its KKT error falls by 0.2 (or by 0.8 and
    stops falling), with the primal weight omega updated at each restart (Applegate et al. 2021).
    """
    if not isinstance(transport, TransportMatrix):
        raise ValueError(f"transport must be a TransportMatrix (from transport_matrix), got {type(transport).__name__}")
    if objective not in DOSE_OBJECTIVES:
        raise ValueError(f"objective must be one of {DOSE_OBJECTIVES}, got {objective!r}")
    if method not in DOSE_METHODS:
        raise ValueError(f"method must be one of {DOSE_METHODS}, got {method!r}")
    if not (isinstance(tol, (int, float)) and 0 < tol < 1):
        raise ValueError(f"tol must be a number in (0, 1), got {tol!r}")
    if isinstance(max_iter, bool) or int(max_iter) != max_iter or max_iter < 1:
        raise ValueError(f"max_iter must be a positive integer, got {max_iter!r}")
    if dose_priority is not None and not (dose_priority > 0 and math.isfinite(dose_priority)):
        raise ValueError(f"dose_priority must be a positive number, got {dose_priority!r}")
    d = _per_row("dose", dose, transport, LABEL_E, allow_inf=False)
    b = _per_row("budget", budget, transport, LABEL_N, allow_inf=True)
    unit = open_field_dose(transport.grid, transport.rays)
    start = time.perf_counter()
    lp = _build_lp(transport, d * unit, b * unit, objective, dose_priority)
    if method == "auto":
        method = "exact" if lp.nnz <= EXACT_NNZ_LIMIT else "pdhg"
    report(progress, 0, 1, f"dose mask ({method})")
    r = np.zeros(transport.matrix.shape[1])
    info = {"iterations": 0, "converged": True}
    if lp.n_rays and lp.shape[0]:
        x, info = (_solve_exact(lp, time_limit_s) if method == "exact"
                   else _pdhg(lp, tol, max_iter, time_limit_s, progress))
        # HiGHS meets the budgets to its tolerance, PDHG's point is repaired already: one pass for both
        r[lp.active], _ = lp.feasible_objective(x[:lp.n_rays])
    elapsed = time.perf_counter() - start
    report(progress, 1, 1, f"dose mask ({method})")
    metrics = dose_metrics(transport, r, _d_full(transport, d), _b_full(transport, b))
    value = (metrics.total_light + lp.priority * metrics.missing_dose if objective == "light"
             else metrics.weakest_fraction)
    info = dict(info, n_active_rays=int(lp.n_rays), lp_shape=lp.shape, lp_nonzeros=lp.nnz, dose_priority=lp.priority)
    return DoseResult(r.reshape(transport.rays.shape), objective, method, metrics, float(value), elapsed,
                      int(info.get("iterations", 0)), bool(info.get("converged", False)), info)


def _d_full(transport: TransportMatrix, d_e: np.ndarray) -> np.ndarray:
    out = np.zeros(transport.matrix.shape[0])
    out[transport.row_class == LABEL_E] = d_e
    return out


def _b_full(transport: TransportMatrix, b_n: np.ndarray) -> np.ndarray:
    out = np.zeros(transport.matrix.shape[0])
    out[transport.row_class == LABEL_N] = b_n
    return out


# ----------------------------------------------------------------------------------------------
# which targets can be reached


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
        s2_dose = (B[e_rows] @ np.asarray(s2_mask, dtype=np.float64).ravel()) / unit
    table = []
    labels = [int(i) for i in np.unique(ids) if i != 0]
    for count, label in enumerate(labels):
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
            table.append(TargetFeasibility(label, int(mine.sum()), float(d[mine].min()) if mine.any() else 0.0,
                                           0.0 if rows_k.size else math.inf, math.inf if rows_k.size else 0.0, s2))
            continue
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
        table.append(TargetFeasibility(label, int(mine.sum()), float(d[wanted].min()), min(share, t_max), needed, s2))
        report(progress, count + 1, len(labels), "target feasibility")
    return table
