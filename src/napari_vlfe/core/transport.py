"""The transport matrix B of Eq. 1 (v = B r) and bounded solvers for it (SART, projected FISTA).

``beta_ij`` is the transmission of ray j up to voxel i: the product of the transmissions alpha of
the E and N voxels the ray crossed before i (O voxels, the carrier, are transparent), accumulated
in log space so that thousands of factors neither underflow to garbage nor lose precision; an
opaque voxel (alpha = 0) stops the ray. Rows are the E and N voxels only, columns all rays in the
flattened (V, U, T, S) order of a mask, so ``B @ mask.ravel()`` is the light each voxel receives.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numba
import numpy as np
from scipy import sparse

from .grid import VolumeGrid
from .progress import ProgressCallback, report
from .raycast import LABEL_E, LABEL_N, check_labels
from .rays import RayBundle

__all__ = ["TransportMatrix", "transport_matrix", "sart", "projected_fista", "SolverResult", "mask_metrics",
           "MaskMetrics"]


@dataclass
class TransportMatrix:
    """B (CSC, rows = E and N voxels, columns = rays) with the voxel of each row and its class."""

    matrix: sparse.csc_matrix
    voxel_index: np.ndarray  # flat index into the volume of each row
    row_class: np.ndarray  # LABEL_E or LABEL_N per row
    rays: RayBundle
    grid: VolumeGrid

    @property
    def target(self) -> np.ndarray:
        """v of Eq. 1: 1 at E, 0 at N."""
        return (self.row_class == LABEL_E).astype(np.float64)


def _check_alpha(name: str, value: float) -> float:
    value = float(value)
    if not (0.0 <= value <= 1.0) or math.isnan(value):
        raise ValueError(f"{name} must be a transmission in [0, 1], got {value}")
    return value


@numba.njit(parallel=True, cache=True)
def _walk_kernel(row_of_voxel, log_alpha, iy, ix, planes, n_u, n_t, n_s, fill, counts, indptr, indices, data):
    """Walk every ray through the labelled planes. First pass (``fill`` False): count the E/N voxels
    each ray reaches into ``counts``. Second pass: write their rows and transmissions into the CSC
    slots from ``indptr``. One walk serves both, so the pattern and the values cannot disagree."""
    n_rows = iy.shape[1]
    n_cols = ix.shape[1]
    for r in numba.prange(n_rows):
        v = r // n_t
        t = r % n_t
        for c in range(n_cols):
            u = c // n_s
            s = c % n_s
            j = ((v * n_u + u) * n_t + t) * n_s + s
            slot = indptr[j] if fill else 0
            log_t = 0.0
            for p in range(planes.shape[0]):
                k = planes[p]
                y = iy[k, r]
                x = ix[k, c]
                if y < 0 or x < 0:
                    continue
                row = row_of_voxel[k, y, x]
                if row < 0:
                    continue
                if log_t == -np.inf:
                    break  # an opaque voxel stopped the ray
                if fill:
                    indices[slot] = row
                    data[slot] = math.exp(log_t)  # transmission of everything before this voxel
                slot += 1
                log_t += log_alpha[row]
            if not fill:
                counts[j] = slot


def _block(row_of_voxel, log_alpha, iy, ix, planes, rays, v0, v1, n_rows_total):
    """CSC columns of the rays with v in [v0, v1)."""
    n_t, n_s, n_u = rays.n_t, rays.n_s, rays.n_directions
    iy_block = np.ascontiguousarray(iy[:, v0 * n_t:v1 * n_t])
    n_cols = (v1 - v0) * n_u * n_t * n_s
    counts = np.zeros(n_cols, dtype=np.int64)
    no_slots = np.zeros(1, dtype=np.int64)
    _walk_kernel(row_of_voxel, log_alpha, iy_block, ix, planes, n_u, n_t, n_s, False, counts, no_slots,
                 np.zeros(1, np.int32), np.zeros(1))
    indptr = np.zeros(n_cols + 1, dtype=np.int64)
    np.cumsum(counts, out=indptr[1:])
    indices = np.empty(indptr[-1], dtype=np.int32)
    data = np.empty(indptr[-1], dtype=np.float64)
    _walk_kernel(row_of_voxel, log_alpha, iy_block, ix, planes, n_u, n_t, n_s, True, counts, indptr, indices, data)
    return sparse.csc_matrix((data, indices, indptr), shape=(n_rows_total, n_cols))


def transport_matrix(
    labels,
    grid: VolumeGrid,
    rays: RayBundle,
    alpha: float = 0.9,
    alpha_n: float | None = None,
    *,
    chunk_directions: int | None = None,
    client=None,
    progress: ProgressCallback = None,
) -> TransportMatrix:
    """Build B for a labelled volume.

    Parameters
    ----------
    labels : ndarray (Z, Y, X) of {0, 1, 2}
    grid : VolumeGrid
    rays : RayBundle
        The light field's rays (illumination side, or imaging side for v = B T r').
    alpha : float
        Transmission of an E voxel, and of an N voxel unless ``alpha_n`` is given (the paper uses one
        alpha for all non-empty voxels). 1 = transparent, 0 = opaque.
    chunk_directions : int, optional
        Build in blocks of this many v rows with dask (one task each); with ``client`` the blocks
        run on a dask.distributed cluster.

    Returns
    -------
    TransportMatrix

    Notes
    -----
    ``beta_ij = prod_{k before i on ray j} alpha_k`` (paper Eq. 1), with the nearest-voxel sampling of
    :func:`~.raycast.ray_states` (one sample per plane): B's pattern is exactly the voxels the ray
    cast visits. Computed as ``exp(sum log alpha)`` in float64.
    """
    labels = check_labels(labels, grid)
    alpha_e = _check_alpha("alpha", alpha)
    alpha_n = alpha_e if alpha_n is None else _check_alpha("alpha_n", alpha_n)
    flat = labels.ravel()
    voxel_index = np.flatnonzero(flat).astype(np.int64)
    row_class = flat[voxel_index]
    row_of_voxel = np.full(labels.shape, -1, dtype=np.int32)
    row_of_voxel.ravel()[voxel_index] = np.arange(voxel_index.size, dtype=np.int32)
    with np.errstate(divide="ignore"):
        log_alpha = np.where(row_class == LABEL_E, np.log(alpha_e), np.log(alpha_n)).astype(np.float64)
    iy, ix = rays.index_tables(grid)
    planes = np.flatnonzero(labels.any(axis=(1, 2))).astype(np.int64)
    n_dirs = rays.n_directions
    report(progress, 0, 1, "transport matrix B")
    if chunk_directions is None and client is None:
        matrix = _block(row_of_voxel, log_alpha, iy, ix, planes, rays, 0, n_dirs, voxel_index.size)
    else:
        import dask

        step = int(chunk_directions or 1)
        if step < 1:
            raise ValueError(f"chunk_directions must be a positive integer, got {chunk_directions!r}")
        tasks = [dask.delayed(_block)(row_of_voxel, log_alpha, iy, ix, planes, rays, v0, min(n_dirs, v0 + step),
                                      voxel_index.size) for v0 in range(0, n_dirs, step)]
        blocks = client.gather(client.compute(tasks)) if client is not None else dask.compute(*tasks)
        matrix = sparse.hstack(list(blocks), format="csc")
    report(progress, 1, 1, "transport matrix B")
    return TransportMatrix(matrix.tocsc(), voxel_index, row_class, rays, grid)


@dataclass
class SolverResult:
    """A continuous mask r in [0, 1] (flattened rays) and how the solver got there."""

    r: np.ndarray
    iterations: int
    residuals: list = field(default_factory=list)
    times_s: list = field(default_factory=list)
    converged: bool = False


@numba.njit(parallel=True, cache=True)
def _csr_matvec(indptr, indices, data, x, out):
    # float32 coefficients halve the memory traffic; each row still accumulates in float64
    for i in numba.prange(out.shape[0]):
        acc = 0.0
        for q in range(indptr[i], indptr[i + 1]):
            acc += np.float64(data[q]) * x[indices[q]]
        out[i] = acc
    return out


class _Operator:
    """B and B^T as parallel numba CSR products (float32 coefficients, float64 vectors and sums),
    from B in CSC form.

    The CSC arrays of B are the CSR arrays of B^T, so only B's CSR copy is built."""

    def __init__(self, csc: sparse.csc_matrix):
        self.shape = csc.shape
        self.adjoint = (csc.indptr.astype(np.int64), csc.indices.astype(np.int32), csc.data.astype(np.float32))
        csr = csc.tocsr()
        self.forward = (csr.indptr.astype(np.int64), csr.indices.astype(np.int32), csr.data.astype(np.float32))

    def matvec(self, x):
        return _csr_matvec(*self.forward, np.ascontiguousarray(x, dtype=np.float64), np.empty(self.shape[0]))

    def rmatvec(self, y):
        return _csr_matvec(*self.adjoint, np.ascontiguousarray(y, dtype=np.float64), np.empty(self.shape[1]))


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
    B = transport.matrix if isinstance(transport, TransportMatrix) else sparse.csc_matrix(transport)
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
    return sparse.csc_matrix(B), v, r


def sart(
    transport,
    target=None,
    n_iter: int = 500,
    *,
    relaxation: float = 1.0,
    x0=None,
    tol: float = 0.0,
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

    Notes
    -----
    ``r <- clip(r + lambda C^-1 B^T R^-1 (v - B r), 0, 1)`` with R and C the row and column sums of
    B (Andersen & Kak 1984). Rows or columns summing to zero (voxels no ray reaches, rays that
    reach nothing) get a zero weight instead of a division by zero; rays that reach no E or N voxel
    are removed before iterating and stay at their start value (0 unless warm-started).
    """
    if not 0 < relaxation < 2:
        raise ValueError(f"relaxation must be in (0, 2), got {relaxation}")
    if isinstance(n_iter, bool) or int(n_iter) != n_iter or n_iter < 0:
        raise ValueError(f"n_iter must be a non-negative integer, got {n_iter!r}")
    B, v, r_full = _prepare(transport, target, x0)
    Br, active = _reduced(B)
    r = r_full[active]
    row_sums = np.asarray(Br.sum(axis=1)).ravel()
    col_sums = np.asarray(Br.sum(axis=0)).ravel()
    inv_row = np.divide(1.0, row_sums, out=np.zeros_like(row_sums), where=row_sums > 0)
    inv_col = np.divide(relaxation, col_sums, out=np.zeros_like(col_sums), where=col_sums > 0)
    op = _Operator(Br)
    result = SolverResult(r_full, 0)
    start = time.perf_counter()
    previous = None
    for k in range(int(n_iter)):
        residual = v - op.matvec(r)
        norm = _norm(residual)
        result.residuals.append(norm)
        result.times_s.append(time.perf_counter() - start)
        if previous is not None and tol > 0 and abs(previous - norm) <= tol * max(previous, 1e-300):
            result.converged = True
            break
        previous = norm
        r += inv_col * op.rmatvec(residual * inv_row)
        np.clip(r, 0.0, 1.0, out=r)
        result.iterations = k + 1
        if k % 10 == 0:
            report(progress, k, int(n_iter), "SART")
    result.residuals.append(_norm(v - op.matvec(r)))
    result.times_s.append(time.perf_counter() - start)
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
    metrics report, where SART minimises a row-weighted one. Stops after ``n_iter``, or when the
    residual reaches ``target_residual``, or when its relative change falls below ``tol``.
    """
    if isinstance(n_iter, bool) or int(n_iter) != n_iter or n_iter < 0:
        raise ValueError(f"n_iter must be a non-negative integer, got {n_iter!r}")
    B, v, r_full = _prepare(transport, target, x0)
    # A ray that reaches only N voxels has a non-negative gradient wherever r >= 0 (it only adds
    # light where the target is 0), so the bounded optimum holds it at 0: drop it with the rays
    # that reach nothing.
    Br, active = _reduced(B, v > 0)
    nonzero = np.flatnonzero(np.diff(B.indptr) > 0)
    only_n = np.setdiff1d(nonzero, active, assume_unique=True)
    op = _Operator(Br)
    col_sq = np.add.reduceat(Br.data**2, Br.indptr[:-1]) if Br.nnz else np.zeros(Br.shape[1])
    precond = np.divide(1.0, col_sq, out=np.zeros_like(col_sq), where=col_sq > 0)
    sqrt_p = np.sqrt(precond)
    # power iteration for L = ||B P^(1/2)||^2
    x = np.random.default_rng(0).random(Br.shape[1])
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
    previous = None
    for k in range(int(n_iter)):
        r_next = np.clip(z - step * op.rmatvec(Bz - v), 0.0, 1.0)
        B_next = op.matvec(r_next)
        momentum_next = 0.5 * (1 + math.sqrt(1 + 4 * momentum * momentum))
        beta = (momentum - 1) / momentum_next
        # B is linear: B z follows from B r without another product
        z = r_next + beta * (r_next - r)
        Bz = B_next + beta * (B_next - Br_r)
        r, Br_r, momentum = r_next, B_next, momentum_next
        norm = _norm(Br_r - v)
        if previous is not None and norm > previous:
            # adaptive restart (O'Donoghue & Candes 2015): drop the momentum when it overshoots
            z, Bz, momentum = r.copy(), Br_r.copy(), 1.0
        result.residuals.append(norm)
        result.times_s.append(time.perf_counter() - start)
        result.iterations = k + 1
        if target_residual is not None and norm <= target_residual:
            result.converged = True
            break
        if previous is not None and tol > 0 and abs(previous - norm) <= tol * max(previous, 1e-300):
            result.converged = True
            break
        previous = norm
        if k % 10 == 0:
            report(progress, k, int(n_iter), "projected FISTA")
    r_full[active] = r
    result.r = r_full
    return result


@dataclass
class MaskMetrics:
    mean_e: float
    mean_n: float
    contrast: float
    n_leakage_zero: bool
    coverage_vs_s1: float
    residual: float
    fraction_lit: float

    def as_row(self) -> list[str]:
        contrast = "inf (N dark)" if self.n_leakage_zero else f"{self.contrast:.3f}"
        return [f"{self.mean_e:.4f}", f"{self.mean_n:.4f}", contrast, f"{self.coverage_vs_s1:.3f}",
                f"{self.residual:.3f}", f"{self.fraction_lit:.4f}"]


METRIC_HEADER = ["mean v at E", "mean v at N", "contrast E/N", "E coverage vs S1", "residual ||Br - v||",
                 "rays lit"]


def mask_metrics(transport: TransportMatrix, mask, s1_mask=None) -> MaskMetrics:
    """Illumination v = B r at E and N, contrast (paper Fig. 6), leakage, coverage and residual.

    Contrast is mean(v at E) / mean(v at N); when no light reaches N at all it is reported as
    infinite with ``n_leakage_zero`` True, not as a division by zero.
    """
    r = np.asarray(mask, dtype=np.float64).ravel()
    B = transport.matrix
    if r.shape != (B.shape[1],):
        raise ValueError(f"mask has {r.size} rays; B has {B.shape[1]} columns")
    if not np.all(np.isfinite(r)):
        raise ValueError("mask must be finite")
    v = B @ r
    is_e = transport.row_class == LABEL_E
    is_n = transport.row_class == LABEL_N
    mean_e = float(v[is_e].mean()) if is_e.any() else 0.0
    mean_n = float(v[is_n].mean()) if is_n.any() else 0.0
    leakage_zero = not is_n.any() or bool(np.all(v[is_n] == 0))
    contrast = math.inf if leakage_zero else mean_e / mean_n
    if s1_mask is not None:
        s1_e = float((B @ np.asarray(s1_mask, dtype=np.float64).ravel())[is_e].mean()) if is_e.any() else 0.0
        coverage = mean_e / s1_e if s1_e > 0 else 0.0
    else:
        coverage = math.nan
    residual = _norm(v - transport.target)
    return MaskMetrics(mean_e, mean_n, contrast, leakage_zero, coverage, residual, float(np.mean(r > 0)))
