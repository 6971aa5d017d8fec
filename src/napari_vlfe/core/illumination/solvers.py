"""Bounded solvers for v = B r (Eq. 1): SART, as in the paper, and Jacobi-preconditioned projected FISTA.

Both keep every ray in [0, 1] (a DMD mirror is on for a fraction of the exposure, never negative or
above full), drop the rays that cannot change the residual before iterating, and run their
products with B and B^T as parallel numba CSR kernels with float32 coefficients and float64 sums.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numba
import numpy as np
from scipy import sparse

from napari_vlfe.core.illumination.transport import TransportMatrix
from napari_vlfe.core.progress import ProgressCallback, report

__all__ = ["SolverResult", "sart", "projected_fista", "projected_gradient_norm", "OPTIMALITY_TOL"]


@dataclass
class SolverResult:
    """A continuous mask r in [0, 1] (flattened rays) and how the solver got there."""

    r: np.ndarray
    iterations: int
    residuals: list = field(default_factory=list)
    times_s: list = field(default_factory=list)
    converged: bool = False  # the optimality measure is below its tolerance (SART); the target was reached (FISTA)
    optimality: float = math.nan  # RMS Jacobi-scaled projected gradient step (projected_gradient_norm): 0 at the optimum
    stopped: str = ""  # why the iterations ended


#: SART's ``converged``: the projected gradient step (RMS per ray, mask values) at or below this
OPTIMALITY_TOL = 1e-4


def projected_gradient_norm(op, r: np.ndarray, residual: np.ndarray, col_sq: np.ndarray) -> float:
    """The first-order optimality measure of ``min ||B r - v||^2 / 2, 0 <= r <= 1``: the length of
    one Jacobi-scaled projected gradient step, ``||r - clip(r - D^-1 g, 0, 1)|| / ||1||`` with
    ``g = B^T (B r - v)`` and D the squared column norms of B: the RMS change per ray (mask values,
    0-1) that step would make. Zero exactly at the bounded optimum (KKT), continuous in r (a ray a
    hair above 0 with a large positive gradient counts as at its bound)."""
    if r.size == 0:
        return 0.0
    g = -op.rmatvec(residual)
    step = np.clip(r - _safe_inverse(col_sq) * g, 0.0, 1.0) - r
    return _norm(step) / math.sqrt(r.size)


@numba.njit(parallel=True, cache=True, nogil=True)
def _csr_matvec(indptr, indices, data, x, out):
    # float32 coefficients halve the memory traffic; each row still accumulates in float64
    for i in numba.prange(out.shape[0]):
        acc = 0.0
        for q in range(indptr[i], indptr[i + 1]):
            acc += np.float64(data[q]) * x[indices[q]]
        out[i] = acc
    return out


@numba.njit(parallel=True, cache=True, nogil=True)
def _product_and_misfit(indptr, indices, data, x, target, out):
    """``out = B x`` (CSR, float32 coefficients, float64 sums) and ``||B x - target||^2`` in one
    pass: the solvers' forward product and residual norm fused (one read of B, no temporaries)."""
    total = 0.0
    for i in numba.prange(out.shape[0]):
        acc = 0.0
        for q in range(indptr[i], indptr[i + 1]):
            acc += np.float64(data[q]) * x[indices[q]]
        out[i] = acc
        misfit = acc - target[i]
        total += misfit * misfit
    return total


@numba.njit(parallel=True, cache=True, nogil=True)
def _clipped_adjoint_step(indptr, indices, data, y, weight, start, scale, step, out):
    """``step = weight * B^T y`` (the adjoint's CSR, i.e. B's CSC) and ``out = clip(start + scale *
    step, 0, 1)`` in one pass: SART's update (weight the scaled inverse column sums, scale 1) and
    FISTA's projected gradient step (weight minus the step sizes) fused."""
    for j in numba.prange(out.shape[0]):
        acc = 0.0
        for q in range(indptr[j], indptr[j + 1]):
            acc += np.float64(data[q]) * y[indices[q]]
        value = weight[j] * acc
        step[j] = value
        out[j] = min(max(start[j] + scale * value, 0.0), 1.0)
    return out


@numba.njit(parallel=True, cache=True, nogil=True)
def _clipped_step(start, scale, step, out):
    """``out = clip(start + scale * step, 0, 1)``: SART's step taken again at a smaller scale."""
    for j in numba.prange(out.shape[0]):
        out[j] = min(max(start[j] + scale * step[j], 0.0), 1.0)
    return out


@numba.njit(parallel=True, cache=True, nogil=True)
def _momentum(current, trial, previous, a, b, out):
    """FISTA's extrapolation ``current + a (trial - current) + b (current - previous)``, one pass."""
    for j in numba.prange(out.shape[0]):
        out[j] = current[j] + a * (trial[j] - current[j]) + b * (current[j] - previous[j])
    return out


class _Operator:
    """B and B^T as parallel numba CSR products (float32 coefficients, float64 vectors and sums),
    from B in CSC form, with the solvers' fused steps.

    The CSC arrays of B are the CSR arrays of B^T, so only B's CSR copy is built. Column indices
    are unsigned: numba then skips the wrap-around test of a negative index at every gather."""

    def __init__(self, csc: sparse.csc_matrix):
        self.shape = csc.shape
        self.adjoint = (csc.indptr.astype(np.int64), csc.indices.astype(np.uint32), csc.data.astype(np.float32))
        csr = csc.tocsr()
        self.forward = (csr.indptr.astype(np.int64), csr.indices.astype(np.uint32), csr.data.astype(np.float32))

    def matvec(self, x):
        return _csr_matvec(*self.forward, np.ascontiguousarray(x, dtype=np.float64), np.empty(self.shape[0]))

    def rmatvec(self, y):
        return _csr_matvec(*self.adjoint, np.ascontiguousarray(y, dtype=np.float64), np.empty(self.shape[1]))

    def matvec_misfit(self, x, target) -> tuple[np.ndarray, float]:
        """``(B x, ||B x - target||)``."""
        out = np.empty(self.shape[0])
        total = _product_and_misfit(*self.forward, np.ascontiguousarray(x, dtype=np.float64),
                                    np.ascontiguousarray(target, dtype=np.float64), out)
        return out, math.sqrt(total)

    def clipped_step(self, y, weight, start) -> tuple[np.ndarray, np.ndarray]:
        """``(step, clip(start + step, 0, 1))`` with ``step = weight * B^T y``."""
        step, out = np.empty(self.shape[1]), np.empty(self.shape[1])
        _clipped_adjoint_step(*self.adjoint, np.ascontiguousarray(y, dtype=np.float64), weight, start, 1.0, step, out)
        return step, out


def _forward_misfit(op, x, target) -> tuple[np.ndarray, float]:
    """``(B x, ||B x - target||)``: one fused pass in memory, the operator's product otherwise
    (blocked B, :mod:`.blocked`)."""
    if isinstance(op, _Operator):
        return op.matvec_misfit(x, target)
    product = op.matvec(x)
    return product, _norm(product - target)


def _projected_step(op, y, weight, start) -> tuple[np.ndarray, np.ndarray]:
    """``(step, clip(start + step, 0, 1))`` with ``step = weight * B^T y``: one fused pass in
    memory, the operator's adjoint product otherwise."""
    if isinstance(op, _Operator):
        return op.clipped_step(y, weight, start)
    step = weight * op.rmatvec(y)
    return step, _clipped_step(start, 1.0, step, np.empty_like(start))


def _norm(a: np.ndarray) -> float:
    # not np.linalg.norm: its BLAS call leaves OpenBLAS threads spinning, which starves the numba
    # threads of the next sparse product on a 2-core machine (measured: 5 ms products became 18 ms)
    return math.sqrt(float(np.sum(a * a)))


def _select_columns(B: sparse.csc_matrix, keep: np.ndarray) -> sparse.csc_matrix:
    """Columns ``keep`` (sorted indices) of a CSC matrix by slicing its arrays (no general indexing)."""
    starts, ends = B.indptr[keep], B.indptr[keep + 1]
    lengths = ends - starts
    indptr = np.zeros(keep.size + 1, dtype=np.int64)
    np.cumsum(lengths, out=indptr[1:])
    take = np.repeat(starts - indptr[:-1], lengths) + np.arange(indptr[-1])
    return sparse.csc_matrix((B.data[take], B.indices[take], indptr), shape=(B.shape[0], keep.size))


def _reduced(B: sparse.csc_matrix, rows_that_count: np.ndarray | None = None):
    """Drop rays that reach no E/N voxel (zero columns), or, given a boolean per row, rays that
    reach none of those rows: they cannot change the residual."""
    B = sparse.csc_matrix(B)
    if rows_that_count is None:
        keep = np.flatnonzero(np.diff(B.indptr) > 0)
    else:
        # one zero appended so that reduceat never indexes past the end at empty trailing columns
        hits = np.append(rows_that_count[B.indices].astype(np.int64), 0)
        per_column = np.add.reduceat(hits, B.indptr[:-1])
        per_column[np.diff(B.indptr) == 0] = 0  # reduceat gives the next value for empty columns
        keep = np.flatnonzero(per_column > 0)
    return _select_columns(B, keep), keep


def _prepare(transport, target, x0):
    from napari_vlfe.core.illumination.blocked import BlockedTransport

    if isinstance(transport, BlockedTransport):
        B = transport
    else:
        B = sparse.csc_matrix(transport.matrix if isinstance(transport, TransportMatrix) else transport)
    v = transport.target if target is None else np.asarray(target, dtype=np.float64)
    if v.shape != (B.shape[0],):
        raise ValueError(f"target must have one value per row of B ({B.shape[0]}), got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError("target must be finite")
    r = np.zeros(B.shape[1], dtype=np.float64)
    if x0 is not None:
        x0 = np.asarray(x0, dtype=np.float64).ravel()
        if x0.shape != (B.shape[1],):
            raise ValueError(f"x0 must have one value per ray ({B.shape[1]}), got {x0.size}")
        if not np.all(np.isfinite(x0)):
            raise ValueError("x0 must be finite")
        r = np.clip(x0, 0.0, 1.0)
        rays = getattr(transport, "rays", None)
        if rays is not None and rays.n_rays == r.size:
            # rays outside the NA carry no light whatever the warm start says (an S2 mask from
            # elsewhere, a mask of ones): they stay dark
            r[~np.repeat(rays.pupil().ravel(), rays.n_t * rays.n_s)] = 0.0
    return B, v, r


@dataclass
class _Problem:
    """B restricted to the rays that can change the residual, as products and column/row sums."""

    op: object  # matvec over the kept rays, rmatvec onto them
    active: np.ndarray  # the kept rays (columns of B)
    nonzero: np.ndarray  # every ray that reaches an E or N voxel
    row_sums: np.ndarray
    col_sums: np.ndarray
    col_sq: np.ndarray


def _problem(B, rows_that_count: np.ndarray | None = None) -> _Problem:
    """In memory: B's kept columns copied into a CSR operator. Blocked (:mod:`.blocked`): the same
    figures reduced over the blocks, and the products run where the blocks are."""
    from napari_vlfe.core.illumination.blocked import BlockedTransport

    if isinstance(B, BlockedTransport):
        stats = B.column_statistics(rows_that_count)
        nonzero = np.flatnonzero(stats["entries"] > 0)
        active = nonzero if rows_that_count is None else np.flatnonzero(stats["reach"] > 0)
        op = B.restricted(active)
        return _Problem(op, active, nonzero, B.row_sums(), stats["sums"][active], stats["squares"][active])
    Br, active = _reduced(B, rows_that_count)
    nonzero = np.flatnonzero(np.diff(B.indptr) > 0)
    op = _Operator(Br)
    # float64 sums of the float32 coefficients (scipy's sum of a float32 matrix accumulates in float32)
    column = op.adjoint[2].astype(np.float64)
    return _Problem(op, active, nonzero, segment_sums(op.forward[0], op.forward[2].astype(np.float64)),
                    segment_sums(op.adjoint[0], column), segment_sums(op.adjoint[0], column * column))


def segment_sums(indptr: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Sum of ``values[indptr[k]:indptr[k + 1]]`` for every k (rows of CSR, columns of CSC), 0 where empty."""
    if values.size == 0:
        return np.zeros(indptr.size - 1)
    # one zero appended so that reduceat never indexes past the end at empty trailing segments
    out = np.add.reduceat(np.append(values, 0.0), indptr[:-1])
    out[np.diff(indptr) == 0] = 0.0  # reduceat gives the next value at an empty segment
    return out


# sums below float32's smallest normal number are zero for the float32 products: a division by a
# denormal gives inf, and inf * 0 a NaN (seen with 1,075 voxels of alpha 0.5 on one path)
_TINY = float(np.finfo(np.float32).tiny)


def _safe_inverse(values: np.ndarray, scale: float = 1.0) -> np.ndarray:
    return np.divide(scale, values, out=np.zeros_like(values), where=values > _TINY)


def sart(
    transport,
    target=None,
    n_iter: int = 500,
    *,
    relaxation: float = 1.0,
    x0=None,
    tol: float = 0.0,
    monotone: bool = True,
    optimality_tol: float = OPTIMALITY_TOL,
    progress: ProgressCallback = None,
) -> SolverResult:
    """SART for v = B r with r clamped to [0, 1] (paper: 500 iterations).

    Parameters
    ----------
    transport : TransportMatrix or sparse matrix
    target : array, optional
        v; default 1 at E and 0 at N.
    n_iter : int
    relaxation : float
        lambda in (0, 2).
    x0 : array, optional
        Warm start (e.g. the S2 mask), flattened or (V, U, T, S).
    tol : float
        Stop when the relative change of the residual between iterations falls below ``tol``.
    monotone : bool
        Halve the step (down to 1/64 of ``relaxation``) while it would raise the plain residual
        ``||B r - v||``, and stop when no step lowers it. SART's update descends a row-weighted
        residual, not the plain one: on opaque paths and thick N layers in front of E the plain
        residual rose (an outside review measured 9.9 -> 16.7 and 136.8 -> 289) and light went onto N.
        ``False`` is the paper's plain SART.
    optimality_tol : float
        ``converged`` is True only where the relative projected gradient
        (:func:`projected_gradient_norm`, in ``optimality``) is at or below this at the end; a stall
        of the monotone step or a small change of the residual alone stops the iterations but is
        not convergence (``stopped`` says which ended them).

    Notes
    -----
    ``r <- clip(r + lambda C^-1 B^T R^-1 (v - B r), 0, 1)`` with R and C the row and column sums of
    B (Andersen & Kak 1984). Rows or columns whose sum is below float32's smallest normal number
    (voxels no ray reaches, rays that reach nothing, transmissions that underflow) get a zero
    weight: never a division by zero or by a denormal. Rays that reach no E or N voxel are removed
    before iterating and stay at their start value (0 unless warm-started). The result is finite
    and in [0, 1] for every finite input.

    References
    ----------
    .. [1] D. C. Schedl and O. Bimber, "Volumetric Light-Field Excitation", Sci. Rep. 6, 29193 (2016) (500 SART iterations).
    .. [2] A. H. Andersen and A. C. Kak, "Simultaneous algebraic reconstruction technique (SART)",
       Ultrason. Imaging 6, 81-94 (1984).

    Examples
    --------
    >>> from napari_vlfe.core import shadowed_target, transport_matrix
    >>> labels, grid, rays = shadowed_target()  # E deep in the sample, N in front of it
    >>> B = transport_matrix(labels, grid, rays, alpha=0.5)
    >>> result = sart(B, n_iter=50)
    >>> bool(result.residuals[-1] < 0.1 * result.residuals[0]), bool(0 <= result.r.min() <= result.r.max() <= 1)
    (True, True)
    """
    if not 0 < relaxation < 2:
        raise ValueError(f"relaxation must be in (0, 2), got {relaxation}")
    if isinstance(n_iter, bool) or int(n_iter) != n_iter or n_iter < 0:
        raise ValueError(f"n_iter must be a non-negative integer, got {n_iter!r}")
    B, v, r_full = _prepare(transport, target, x0)
    problem = _problem(B)
    active, op = problem.active, problem.op
    r = r_full[active]
    inv_row = _safe_inverse(problem.row_sums)
    inv_col = _safe_inverse(problem.col_sums, relaxation)
    result = SolverResult(r_full, 0)
    start = time.perf_counter()
    Br, norm = _forward_misfit(op, r, v)
    residual = v - Br
    result.residuals.append(norm)
    result.times_s.append(0.0)
    for k in range(int(n_iter)):
        scale = 1.0
        # the adjoint product, the column weights and the clipped step (one pass in memory)
        step, r_next = _projected_step(op, residual * inv_row, inv_col, r)
        while True:
            B_next, norm_next = _forward_misfit(op, r_next, v)
            residual_next = v - B_next
            if not monotone or norm_next <= norm or scale <= 1.0 / 64:
                break
            scale *= 0.5
            r_next = _clipped_step(r, scale, step, np.empty_like(r))
        if monotone and norm_next > norm:
            # no SART step lowers the plain residual: SART's direction is not its descent direction
            # here, which is no proof of an optimum (the projected gradient below says how far)
            result.stopped = "no step lowers the residual"
            break
        change = abs(norm - norm_next)
        r, residual, norm = r_next, residual_next, norm_next
        result.iterations = k + 1
        result.residuals.append(norm)
        result.times_s.append(time.perf_counter() - start)
        if tol > 0 and change <= tol * max(norm, 1e-300):
            result.stopped = "residual change below tol"
            break
        if k % 10 == 0:
            report(progress, k, int(n_iter), "SART")
    else:
        result.stopped = "n_iter reached"
    result.optimality = projected_gradient_norm(op, r, residual, problem.col_sq)
    result.converged = bool(result.optimality <= optimality_tol)
    r_full = r_full.copy()
    r_full[active] = r
    result.r = r_full
    return result


def projected_fista(
    transport,
    target=None,
    n_iter: int = 100,
    *,
    x0=None,
    tol: float = 0.0,
    target_residual: float | None = None,
    progress: ProgressCallback = None,
) -> SolverResult:
    """Bounded least squares ``min ||B r - v||, 0 <= r <= 1`` by Jacobi-preconditioned projected FISTA.

    Notes
    -----
    With D = diag(column norms^2 of B) and the substitution r = D^-1/2 y, the box stays a box, so
    accelerated projected gradient (Beck & Teboulle 2009) on the scaled problem is valid; its step
    is 1/L with L = ||B D^-1/2||^2 from a power iteration. It minimises the plain residual that the
    metrics report, where SART minimises a row-weighted one; the monotone variant (MFISTA) keeps the
    residual non-increasing. Stops after ``n_iter``, or when the residual reaches
    ``target_residual``, or when its relative change falls below ``tol``. The result is finite and in
    [0, 1] for every finite input.

    References
    ----------
    .. [1] A. Beck and M. Teboulle, "A fast iterative shrinkage-thresholding algorithm for linear inverse
       problems", SIAM J. Imaging Sci. 2, 183-202 (2009).
    .. [2] B. O'Donoghue and E. Candes, "Adaptive restart for accelerated gradient schemes", Found.
       Comput. Math. 15, 715-732 (2015).

    Examples
    --------
    FISTA minimises the plain residual ``||B r - v||``, so it ends below SART's at the same iterations:

    >>> from napari_vlfe.core import sart, shadowed_target, transport_matrix
    >>> labels, grid, rays = shadowed_target()  # E deep in the sample, N in front of it
    >>> B = transport_matrix(labels, grid, rays, alpha=0.5)
    >>> bool(projected_fista(B, n_iter=100).residuals[-1] <= sart(B, n_iter=100).residuals[-1])
    True
    """
    if isinstance(n_iter, bool) or int(n_iter) != n_iter or n_iter < 0:
        raise ValueError(f"n_iter must be a non-negative integer, got {n_iter!r}")
    B, v, r_full = _prepare(transport, target, x0)
    # A ray that reaches only N voxels has a non-negative gradient wherever r >= 0 (it only adds
    # light where the target is 0), so the bounded optimum holds it at 0: drop it with the rays
    # that reach nothing.
    problem = _problem(B, v > 0)
    active, op = problem.active, problem.op
    only_n = np.setdiff1d(problem.nonzero, active, assume_unique=True)
    precond = _safe_inverse(problem.col_sq)
    sqrt_p = np.sqrt(precond)
    # power iteration for L = ||B P^(1/2)||^2
    x = np.random.default_rng(0).random(active.size)
    lipschitz = 0.0
    for _ in range(8):
        y = op.rmatvec(op.matvec(sqrt_p * x)) * sqrt_p
        lipschitz = _norm(y)
        if lipschitz == 0:
            break
        x = y / lipschitz
    # the power estimate approaches L from below: a 20 % margin, and the restart below, keep it stable
    step = precond / (1.2 * lipschitz) if lipschitz > 0 else np.zeros_like(precond)
    r = r_full[active].copy()
    r_full = r_full.copy()
    r_full[only_n] = 0.0
    Br_r = op.matvec(r)
    z, Bz = r.copy(), Br_r.copy()
    momentum = 1.0
    result = SolverResult(r_full, 0)
    start = time.perf_counter()
    norm = _norm(Br_r - v)
    minus_step = -step
    for k in range(int(n_iter)):
        # monotone FISTA (Beck & Teboulle 2009, MFISTA): the projected step from z is taken only if
        # it lowers the residual; the momentum still uses it, and is dropped when it overshoots
        # (adaptive restart, O'Donoghue & Candes 2015)
        # the gradient, the step and the projection; the product and its misfit (a pass each in memory)
        _, trial = _projected_step(op, Bz - v, minus_step, z)
        B_trial, norm_trial = _forward_misfit(op, trial, v)
        if norm_trial <= norm:
            r_next, B_next, norm_next = trial, B_trial, norm_trial
        else:
            r_next, B_next, norm_next = r, Br_r, norm
        momentum_next = 0.5 * (1 + math.sqrt(1 + 4 * momentum * momentum))
        # B is linear: B z follows from the products already made
        a, b = momentum / momentum_next, (momentum - 1) / momentum_next
        z = _momentum(r_next, trial, r, a, b, np.empty_like(r))
        Bz = B_next + a * (B_trial - B_next) + b * (B_next - Br_r)
        if norm_trial > norm:
            z, Bz, momentum_next = r_next.copy(), B_next.copy(), 1.0
        previous = norm
        r, Br_r, momentum, norm = r_next, B_next, momentum_next, norm_next
        result.residuals.append(norm)
        result.times_s.append(time.perf_counter() - start)
        result.iterations = k + 1
        if target_residual is not None and norm <= target_residual:
            result.converged = True
            result.stopped = "target residual reached"
            break
        if tol > 0 and norm_trial <= previous and abs(previous - norm) <= tol * max(previous, 1e-300):
            result.converged = True
            result.stopped = "residual change below tol"
            break
        if k % 10 == 0:
            report(progress, k, int(n_iter), "projected FISTA")
    else:
        result.stopped = "n_iter reached"
    result.optimality = projected_gradient_norm(op, r, v - Br_r, problem.col_sq)
    r_full[active] = r
    result.r = r_full
    return result
