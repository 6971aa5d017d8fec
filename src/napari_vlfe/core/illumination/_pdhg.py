"""Restarted, preconditioned PDHG (Applegate et al. 2021, PDLP) on the dose LP, with a certified gap:
its best budget-repaired point against its best weak-duality bound (every variable is boxed)."""

from __future__ import annotations

import math
import time

import numba
import numpy as np

from napari_vlfe.core.illumination._dose_lp import _LP
from napari_vlfe.core.illumination.solvers import _csr_matvec, _norm
from napari_vlfe.core.progress import ProgressCallback, report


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
