"""References written here, apart from the package, that the benchmarks time the package against.

Each is the plain way to do one job, in float32 where that is the plain choice, so a ratio
``package / reference`` in one run says what the package's care (exact chords, float64 sums,
monotone steps, bounds) costs. Each is checked against the package's result before it is timed.

* :func:`plain_deposit`: a textbook 3D DDA (Amanatides & Woo: incremental ``t_max += t_delta``),
  one thread, that deposits each ray's light with Beer-Lambert attenuation in every voxel it
  crosses: the simulator's walk, with none of the package's shared-kernel generality.
* :func:`sampled_transport`: B from one sample per plane (each ray's centre in each plane, weight 1
  there), the prototype the exact traversal replaced; it misses voxels a ray clips.
* :func:`float32_sart` and :func:`float32_fista`: SART and projected FISTA with float32 vectors and
  coefficients, each iteration two fused numba passes over B.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from scipy import sparse


@numba.njit(cache=True, nogil=True)
def _deposit_one(y0, x0, sy, sx, z_lo, y_lo, x_lo, dz, dy, dx, shape, log_alpha, weight, light):
    n_z, n_y, n_x = shape
    # enter the grid's z range at its top face; rays that start outside laterally are entered by
    # clipping t to the lateral slabs
    t0, t1 = z_lo, z_lo + n_z * dz
    for origin, slope, lo, n, d in ((y0, sy, y_lo, n_y, dy), (x0, sx, x_lo, n_x, dx)):
        if slope == 0.0:
            if not (lo <= origin < lo + n * d):
                return 0
        else:
            a = (lo - origin) / slope
            b = (lo + n * d - origin) / slope
            if a > b:
                a, b = b, a
            t0, t1 = max(t0, a), min(t1, b)
    if not t1 > t0:
        return 0
    tm = t0 + min(0.5 * (t1 - t0), 1e-9)
    k = min(max(int((tm - z_lo) / dz), 0), n_z - 1)
    j = min(max(int(math.floor((y0 + sy * tm - y_lo) / dy)), 0), n_y - 1)
    i = min(max(int(math.floor((x0 + sx * tm - x_lo) / dx)), 0), n_x - 1)
    step_j = 1 if sy > 0 else -1
    step_i = 1 if sx > 0 else -1
    t_max_k = z_lo + (k + 1) * dz
    t_delta_k = dz
    t_max_j = (y_lo + (j + (1 if sy > 0 else 0)) * dy - y0) / sy if sy != 0.0 else np.inf
    t_delta_j = dy / abs(sy) if sy != 0.0 else np.inf
    t_max_i = (x_lo + (i + (1 if sx > 0 else 0)) * dx - x0) / sx if sx != 0.0 else np.inf
    t_delta_i = dx / abs(sx) if sx != 0.0 else np.inf
    norm = math.sqrt(1.0 + sx * sx + sy * sy)
    log_t = 0.0
    t = t0
    steps = 0
    while True:
        t_next = min(t_max_k, t_max_j, t_max_i, t1)
        w = (t_next - t) * norm / dz
        if w > 1e-12:
            flat = (k * n_y + j) * n_x + i
            light[flat] += weight * w * math.exp(log_t)
            log_t += log_alpha[flat] * w
            steps += 1
        if t_next >= t1:
            break
        t = t_next
        if t_max_k == t_next:
            k += 1
            t_max_k += t_delta_k
            if k >= n_z:
                break
        if t_max_j == t_next:
            j += step_j
            t_max_j += t_delta_j
            if j < 0 or j >= n_y:
                break
        if t_max_i == t_next:
            i += step_i
            t_max_i += t_delta_i
            if i < 0 or i >= n_x:
                break
    return steps


@numba.njit(cache=True, nogil=True)
def _plain_deposit(lens_y, lens_x, slope_y, slope_x, pupil, intensity, z_lo, y_lo, x_lo, dz, dy, dx, shape,
                   log_alpha):
    light = np.zeros(shape[0] * shape[1] * shape[2])
    n_t, n_s = lens_y.size, lens_x.size
    steps = 0
    for v in range(slope_y.shape[0]):
        for u in range(slope_y.shape[1]):
            if not pupil[v, u]:
                continue
            for t in range(n_t):
                for s in range(n_s):
                    weight = intensity[((v * slope_y.shape[1] + u) * n_t + t) * n_s + s]
                    if weight != 0.0:
                        steps += _deposit_one(lens_y[t], lens_x[s], slope_y[v, u], slope_x[v, u], z_lo, y_lo, x_lo,
                                              dz, dy, dx, shape, log_alpha, weight, light)
    return light, steps


def plain_deposit(grid, rays, intensity, log_alpha):
    """Light per voxel (flat) and the voxel steps taken, one thread; ``log_alpha`` per voxel (flat)."""
    (dz, dy, dx), (z0, y0, x0) = grid.spacing_um, grid.origin_um
    slope_y, slope_x = rays.slopes()
    return _plain_deposit(rays.lenslet_y_um(), rays.lenslet_x_um(), np.ascontiguousarray(slope_y),
                          np.ascontiguousarray(slope_x), rays.pupil(), np.ascontiguousarray(intensity, np.float64),
                          z0 - dz / 2, y0 - dy / 2, x0 - dx / 2, dz, dy, dx, tuple(int(n) for n in grid.shape),
                          np.ascontiguousarray(log_alpha, np.float64))


@numba.njit(parallel=True, cache=True, nogil=True)
def _sampled_columns(lens_y, lens_x, slope_y, slope_x, pupil, z_um, y_lo, x_lo, dy, dx, n_y, n_x, row_of_voxel,
                     log_alpha, counts, indices, data, fill):
    n_u = slope_y.shape[1]
    n_t, n_s = lens_y.size, lens_x.size
    for vu in numba.prange(slope_y.size):
        v, u = vu // n_u, vu % n_u
        if not pupil[v, u]:
            continue
        for t in range(n_t):
            for s in range(n_s):
                column = (vu * n_t + t) * n_s + s
                slot = counts[column] if fill else 0
                log_t = 0.0
                for k in range(z_um.size):
                    j = int(math.floor((lens_y[t] + slope_y[v, u] * z_um[k] - y_lo) / dy))
                    i = int(math.floor((lens_x[s] + slope_x[v, u] * z_um[k] - x_lo) / dx))
                    if j < 0 or j >= n_y or i < 0 or i >= n_x:
                        continue
                    row = row_of_voxel[k, j, i]
                    if row < 0:
                        continue
                    if fill:
                        indices[slot] = row
                        data[slot] = math.exp(log_t)
                        log_t += log_alpha[row]
                    slot += 1
                if not fill:
                    counts[column] = slot


def sampled_transport(labels, grid, rays, alpha) -> sparse.csc_matrix:
    """B of one sample per plane (the ray's centre at each plane's depth, weight 1, transmission
    alpha per labelled voxel before), count then fill, CSC float32."""
    (_, dy, dx), (_, y0, x0) = grid.spacing_um, grid.origin_um
    flat = labels.ravel()
    voxels = np.flatnonzero(flat)
    row_of_voxel = np.full(labels.shape, -1, np.int32)
    row_of_voxel.ravel()[voxels] = np.arange(voxels.size, dtype=np.int32)
    log_alpha = np.full(voxels.size, math.log(alpha) if alpha > 0 else -np.inf)
    slope_y, slope_x = (np.ascontiguousarray(a) for a in rays.slopes())
    args = (rays.lenslet_y_um(), rays.lenslet_x_um(), slope_y, slope_x, rays.pupil(), grid.z_um,
            y0 - dy / 2, x0 - dx / 2, dy, dx, labels.shape[1], labels.shape[2], row_of_voxel, log_alpha)
    counts = np.zeros(rays.n_rays, np.int64)
    _sampled_columns(*args, counts, np.zeros(1, np.int32), np.zeros(1, np.float32), False)
    indptr = np.zeros(rays.n_rays + 1, np.int64)
    np.cumsum(counts, out=indptr[1:])
    indices = np.empty(indptr[-1], np.int32)
    data = np.empty(indptr[-1], np.float32)
    _sampled_columns(*args, indptr[:-1].copy(), indices, data, True)
    return sparse.csc_matrix((data, indices, indptr), shape=(voxels.size, rays.n_rays))


@numba.njit(parallel=True, cache=True, nogil=True, fastmath=True)
def _adjoint_update(indptr, indices, data, y, weight, start, out):
    # out = clip(start + weight * B^T y, 0, 1), float32 throughout
    for j in numba.prange(out.size):
        acc = np.float32(0.0)
        for q in range(indptr[j], indptr[j + 1]):
            acc += data[q] * y[indices[q]]
        out[j] = min(max(start[j] + weight[j] * acc, np.float32(0.0)), np.float32(1.0))


@numba.njit(parallel=True, cache=True, nogil=True, fastmath=True)
def _forward(indptr, indices, data, x, target, product):
    # product = B x; returns ||B x - target||^2, float32 products
    total = 0.0
    for i in numba.prange(product.size):
        acc = np.float32(0.0)
        for q in range(indptr[i], indptr[i + 1]):
            acc += data[q] * x[indices[q]]
        product[i] = acc
        misfit = acc - target[i]
        total += misfit * misfit
    return total


def _float32_arrays(B: sparse.csc_matrix, keep: np.ndarray):
    """B's columns ``keep`` (bool) as float32 CSC (the adjoint's CSR) and CSR arrays, and B so cut."""
    B = sparse.csc_matrix(B)[:, keep]

    def as32(m):
        return m.indptr.astype(np.int64), m.indices.astype(np.uint32), m.data.astype(np.float32)

    return as32(B), as32(B.tocsr()), B


def float32_sart(B: sparse.csc_matrix, target: np.ndarray, n_iter: int) -> float:
    """Plain SART (relaxation 1, clipped to [0, 1]) in float32; the final residual ``||B r - v||``."""
    adjoint, forward, B = _float32_arrays(B, np.diff(sparse.csc_matrix(B).indptr) > 0)  # rays that reach something
    rows = np.asarray(B.sum(axis=1), np.float64).ravel()
    cols = np.asarray(B.sum(axis=0), np.float64).ravel()
    inv_row = np.where(rows > 1e-30, 1.0 / np.maximum(rows, 1e-30), 0.0).astype(np.float32)
    inv_col = np.where(cols > 1e-30, 1.0 / np.maximum(cols, 1e-30), 0.0).astype(np.float32)
    v = target.astype(np.float32)
    r, r_next = np.zeros(B.shape[1], np.float32), np.empty(B.shape[1], np.float32)
    product = np.empty(B.shape[0], np.float32)
    total = _forward(*forward, r, v, product)
    for _ in range(n_iter):
        _adjoint_update(*adjoint, (v - product) * inv_row, inv_col, r, r_next)
        r, r_next = r_next, r
        total = _forward(*forward, r, v, product)
    return math.sqrt(total)


def float32_fista(B: sparse.csc_matrix, target: np.ndarray, n_iter: int) -> float:
    """Monotone projected FISTA with Jacobi scaling and restart (the package's loop) in float32;
    the final residual."""
    B = sparse.csc_matrix(B)
    v = target.astype(np.float32)
    # rays that reach only N (or nothing) are held at 0 by the optimum: the package drops them, so does this
    reaches_e = np.asarray((B[v > 0] != 0).sum(axis=0)).ravel() > 0
    adjoint, forward, B = _float32_arrays(B, reaches_e)
    squares = np.asarray(B.multiply(B).sum(axis=0), np.float64).ravel()
    precond = np.where(squares > 1e-30, 1.0 / np.maximum(squares, 1e-30), 0.0)
    sqrt_p = np.sqrt(precond)
    x = np.random.default_rng(0).random(B.shape[1])
    lipschitz = 0.0
    for _ in range(8):
        y = (B.T @ (B @ (sqrt_p * x))) * sqrt_p
        lipschitz = float(np.linalg.norm(y))
        x = y / lipschitz
    minus_step = (-precond / (1.2 * lipschitz)).astype(np.float32)
    r = np.zeros(B.shape[1], np.float32)
    product = np.empty(B.shape[0], np.float32)
    norm = math.sqrt(_forward(*forward, r, v, product))
    Br, z, Bz, momentum = product.copy(), r.copy(), product.copy(), 1.0
    trial = np.empty_like(r)
    for _ in range(n_iter):
        _adjoint_update(*adjoint, Bz - v, minus_step, z, trial)
        norm_trial = math.sqrt(_forward(*forward, trial, v, product))
        if norm_trial <= norm:
            r_next, B_next, norm_next = trial.copy(), product.copy(), norm_trial
        else:
            r_next, B_next, norm_next = r, Br, norm
        momentum_next = 0.5 * (1 + math.sqrt(1 + 4 * momentum * momentum))
        a, b = np.float32(momentum / momentum_next), np.float32((momentum - 1) / momentum_next)
        if norm_trial > norm:
            z, Bz, momentum_next = r_next.copy(), B_next.copy(), 1.0
        else:
            z = r_next + a * (trial - r_next) + b * (r_next - r)
            Bz = B_next + a * (product - B_next) + b * (B_next - Br)
        r, Br, momentum, norm = r_next, B_next, momentum_next, norm_next
    return norm
