"""Linear-interpolation projectors between light-field rays and a volume grid.

At depth z, ray (v, u, t, s) crosses ``y = y_t + z slope_y[v, u]``, ``x = x_s + z slope_x[v, u]``
(:func:`~napari_vlfe.core.optics.rays.ray_slopes`, the 2D sine condition). Its weight on grid
node (j, i) is the product of two linear hats, ``max(0, 1 - |y - y_j| / w) max(0, 1 - |x - x_i| / w)``.

* **Back-projection** (light field -> plane, refocusing) uses hats one lenslet wide (w = d): a ray
  carries a whole lenslet's light, so a grid finer than the lenslets has no holes. Summing over
  (t, s) with these hats is bilinear interpolation of each perspective view at the lenslet index
  ``(y_j - z slope_y - y_0) / d``: a gather of four samples per view and output pixel.
* **Forward projection** (plane -> light field) uses hats one grid spacing wide: bilinear
  interpolation of the plane at each ray's crossing. With one pixel per lenslet (w = d on both)
  the two are exact transposes.

Both are numba kernels; the per-view shift makes the operator non-separable across (v, u), so it
is not two matrix products any more, but each output sample costs four multiply-adds per view.
"""

from __future__ import annotations

import numba
import numpy as np

from napari_vlfe.core.optics.rays import lenslet_offsets

__all__ = ["hat_weights", "back_project_planes", "ray_counts", "padded_views", "forward_project_plane"]


def hat_weights(positions: np.ndarray, grid_axis: np.ndarray, width: float | None = None) -> np.ndarray:
    """Dense linear interpolation weights, shape ``positions.shape + (len(grid_axis),)``.

    ``grid_axis`` must be evenly spaced. The hat's half width is ``width`` (default the grid
    spacing: linear interpolation); positions farther than that from every node get no weight.
    """
    if width is None:
        width = 1.0 if grid_axis.size == 1 else float(grid_axis[1] - grid_axis[0])
    distance = np.abs(positions[..., None] - grid_axis) / width
    return np.clip(1.0 - distance, 0.0, None)


def _taps(axis_um, slopes, z, first_um, spacing_um):
    """Floor index and fraction of the continuous index ``(axis - z slope - first) / spacing``, (V, U, N)."""
    position = (axis_um[None, None, :] - z * slopes[:, :, None] - first_um) / spacing_um
    floor = np.floor(position)
    return floor.astype(np.int64), (position - floor)


ROW_BLOCK = 8


@numba.njit(parallel=True, cache=True, fastmath=True, nogil=True)
def _gather_planes(padded, p_y0, step_y, p_x0, step_x, out, count, with_count):
    """``out[z, j, i] += sum_q`` the bilinear sample of zero-bordered view q at the band-local
    lenslet index ``(p_y0[z, q] + j step_y, p_x0[z, q] + i step_x)``; with ``with_count`` also
    ``count[z, j, i] +=`` the weight of the taps inside the array (the same sample of a view of ones,
    as a product of a row and a column share).

    The view's one-sample zero border makes the edges weigh nothing without a branch per tap;
    indices beyond the border are skipped. Parallel over blocks of rows of every plane."""
    n_q = padded.shape[0]
    n_rows = padded.shape[1] - 2
    n_cols = padded.shape[2] - 2
    n_z, n_y, n_x = out.shape
    # work items: (plane, block of ROW_BLOCK rows), so threads share planes of unequal cost evenly
    # while the few view rows a block reads stay in cache across the views
    n_blocks = (n_y + ROW_BLOCK - 1) // ROW_BLOCK
    for item in numba.prange(n_z * n_blocks):
        z = item // n_blocks
        j_lo = (item - z * n_blocks) * ROW_BLOCK
        j_hi = min(n_y, j_lo + ROW_BLOCK)
        plane = out[z]
        weight = count[z] if with_count else count[0]
        # the count's runs of whole weight, as a difference array over each row (O(1) per view and row)
        runs = np.zeros((ROW_BLOCK, n_x + 1))
        for q in range(n_q):
            view = padded[q]
            x0 = p_x0[z, q]
            for j in range(j_lo, j_hi):
                py = p_y0[z, q] + j * step_y
                fy = np.floor(py)
                iy = int(fy)
                if iy < -1 or iy >= n_rows:
                    continue
                ay = py - fy
                r0 = iy + 1
                # the share of the two row taps inside the array (the ray count's row factor)
                row_weight = (1.0 - ay if iy >= 0 else 0.0) + (ay if iy + 1 < n_rows else 0.0)
                if step_x == 1.0:
                    # one output sample per lenslet: a constant fraction, the range of i in bounds found once
                    fx = np.floor(x0)
                    ix0 = int(fx)
                    ax = x0 - fx
                    w00 = (1.0 - ay) * (1.0 - ax)
                    w01 = (1.0 - ay) * ax
                    w10 = ay * (1.0 - ax)
                    w11 = ay * ax
                    top = view[r0]
                    bottom = view[r0 + 1]
                    i_lo = max(0, -1 - ix0)
                    i_hi = min(n_x, n_cols - ix0)
                    for i in range(i_lo, i_hi):
                        c0 = ix0 + i + 1
                        plane[j, i] += w00 * top[c0] + w01 * top[c0 + 1] + w10 * bottom[c0] + w11 * bottom[c0 + 1]
                    if with_count and i_lo < i_hi:
                        # both column taps inside for ix in [0, n_cols - 2]: weight row_weight; the ends share
                        full_lo = max(i_lo, -ix0)
                        full_hi = min(i_hi, n_cols - 1 - ix0)
                        if full_lo < full_hi:
                            runs[j - j_lo, full_lo] += row_weight
                            runs[j - j_lo, full_hi] -= row_weight
                        if ix0 + i_lo == -1:
                            weight[j, i_lo] += row_weight * ax
                        if ix0 + i_hi - 1 == n_cols - 1:
                            weight[j, i_hi - 1] += row_weight * (1.0 - ax)
                    continue
                for i in range(n_x):
                    px = x0 + i * step_x
                    fx = np.floor(px)
                    ix = int(fx)
                    if ix < -1 or ix >= n_cols:
                        continue
                    ax = px - fx
                    c0 = ix + 1
                    top = (1.0 - ax) * view[r0, c0] + ax * view[r0, c0 + 1]
                    bottom = (1.0 - ax) * view[r0 + 1, c0] + ax * view[r0 + 1, c0 + 1]
                    plane[j, i] += (1.0 - ay) * top + ay * bottom
                    if with_count:
                        weight[j, i] += row_weight * ((1.0 - ax if ix >= 0 else 0.0) + (ax if ix + 1 < n_cols else 0.0))
        if with_count:
            for j in range(j_lo, j_hi):
                total = 0.0
                for i in range(n_x):
                    total += runs[j - j_lo, i]
                    weight[j, i] += total


def _positions(axis_um, slopes, depths, first_um, spacing_um):
    """Continuous lenslet index of output sample 0 for every plane and view (Z, Q), and its step
    per output sample: ``(axis - z slope - first) / spacing``."""
    axis_um = np.asarray(axis_um, dtype=np.float64)
    step = float(axis_um[1] - axis_um[0]) / spacing_um if axis_um.size > 1 else 0.0
    # a grid of s samples per lenslet steps by exactly 1 / s (the kernel's fast path tests for 1)
    if step > 0 and abs(1.0 / step - round(1.0 / step)) < 1e-9:
        step = 1.0 / round(1.0 / step)
    start = (axis_um[0] - depths[:, None] * slopes[None, :] - first_um) / spacing_um
    return start, step


@numba.njit(parallel=True, cache=True, nogil=True)
def _count_weights(start, step, n_out, n_valid):
    """Summed hat weight (Z, N, Q) of the rays of the whole array [0, n_valid) at each output sample."""
    n_z, n_q = start.shape
    out = np.zeros((n_z, n_out, n_q))
    for z in numba.prange(n_z):
        for j in range(n_out):
            for q in range(n_q):
                position = start[z, q] + step * j
                floor = np.floor(position)
                frac = position - floor
                i0 = int(floor)
                weight = 0.0
                if 0 <= i0 < n_valid:
                    weight += 1.0 - frac
                if 0 <= i0 + 1 < n_valid:
                    weight += frac
                out[z, j, q] = weight
    return out


def padded_views(lf, aperture=None) -> np.ndarray:
    """The views of ``lf`` (V, U, T, S) as (Q, T+2, S+2) float32 with a zero border (for
    :func:`back_project_planes`): all V U views, or only those inside ``aperture`` (in row-major order)."""
    n_v, n_u, n_t, n_s = lf.shape
    data = np.asarray(lf, dtype=np.float32).reshape(n_v * n_u, n_t, n_s)
    if aperture is not None:
        data = data[np.asarray(aperture, dtype=bool).ravel()]
    padded = np.zeros((data.shape[0], n_t + 2, n_s + 2), dtype=np.float32)
    padded[:, 1:-1, 1:-1] = data
    return padded


def back_project_planes(lf, aperture, slope_y, slope_x, d_um, depths_um, y_axis, x_axis, *, n_t_total=None, t_lo=0,
                        want_count=True, padded=None, out=None):
    """Sum of the rays of ``lf`` (V, U, Tb, S; rows ``t_lo`` ... of a ``n_t_total``-row array) on
    the planes ``depths_um``, with lenslet-wide hats; returns (planes, ray counts), float64 (Z, Y, X) each.

    The count is the summed hat weight of every ray inside the NA of the *whole* array at each
    pixel (what refocusing divides by); it needs no data: a (Y, views) x (views, X) product per plane.
    ``padded``: :func:`padded_views` of ``lf`` and ``aperture`` made before (several calls).
    ``out``: a float64 (Z, Y, X) array the planes are added to (and returned), e.g. one sum over
    the bands of a frame."""
    n_v, n_u, n_tb, n_s = lf.shape
    n_t_total = n_tb if n_t_total is None else int(n_t_total)
    depths = np.atleast_1d(np.asarray(depths_um, dtype=np.float64))
    inside = np.asarray(aperture, dtype=bool)
    sy, sx = slope_y[inside], slope_x[inside]
    y_start, y_step = _positions(y_axis, sy, depths, lenslet_offsets(n_t_total, d_um)[0], d_um)
    x_start, x_step = _positions(x_axis, sx, depths, lenslet_offsets(n_s, d_um)[0], d_um)
    if out is None:
        planes = np.zeros((depths.size, len(y_axis), len(x_axis)))
    elif out.shape != (depths.size, len(y_axis), len(x_axis)) or out.dtype != np.float64:
        raise ValueError(f"out must be float64 of shape {(depths.size, len(y_axis), len(x_axis))}, got {out.dtype} "
                         f"{out.shape}")
    else:
        planes = out
    # the whole array in hand: its ray count comes with the gather; a band needs the whole array's
    whole = int(t_lo) == 0 and n_tb == n_t_total
    counts = np.zeros_like(planes) if (want_count and whole) else np.zeros((1, 1, 1))
    if sy.size:
        if padded is None:
            padded = padded_views(lf, inside)
        if padded.shape[0] != sy.size:
            raise ValueError(f"padded holds {padded.shape[0]} views; the aperture has {sy.size}")
        # band-local row indices
        _gather_planes(padded, y_start - int(t_lo), y_step, x_start, x_step, planes, counts, want_count and whole)
    if want_count and not whole:
        counts = ray_counts(aperture, slope_y, slope_x, d_um, depths, y_axis, x_axis, n_t_total, n_s)
    return planes, counts


def ray_counts(aperture, slope_y, slope_x, d_um, depths_um, y_axis, x_axis, n_t, n_s) -> np.ndarray:
    """The summed lenslet-wide hat weight (Z, Y, X) float64 of every ray inside the NA of a T x S
    array at each pixel of the planes: what refocusing divides by. It needs no data: per plane a
    (Y, views) x (views, X) product of the per-axis weights."""
    depths = np.atleast_1d(np.asarray(depths_um, dtype=np.float64))
    inside = np.asarray(aperture, dtype=bool)
    y_start, y_step = _positions(y_axis, slope_y[inside], depths, lenslet_offsets(n_t, d_um)[0], d_um)
    x_start, x_step = _positions(x_axis, slope_x[inside], depths, lenslet_offsets(n_s, d_um)[0], d_um)
    counts = np.empty((depths.size, len(y_axis), len(x_axis)))
    # the per-axis weights of every view are (Y + X) x views per plane (0.8 MB at 60 lenslets and
    # 850 views): a plane or a few at a time keep them to ~1 MB, whatever the depth count
    group = max(1, int(2**20 // max(8 * (len(y_axis) + len(x_axis)) * y_start.shape[1], 1)))
    for z0 in range(0, depths.size, group):
        z1 = min(depths.size, z0 + group)
        cy = _count_weights(y_start[z0:z1], y_step, len(y_axis), int(n_t))  # (z, Y, Q)
        cx = _count_weights(x_start[z0:z1], x_step, len(x_axis), int(n_s))  # (z, X, Q)
        np.matmul(cy, cx.transpose(0, 2, 1), out=counts[z0:z1])
    return counts


@numba.njit(parallel=True, cache=True, nogil=True)
def _sample_plane(plane, aperture, jy, gy, ix, gx, out):
    n_v, n_u, n_t = jy.shape
    n_s = ix.shape[2]
    n_y, n_x = plane.shape
    for vu in numba.prange(n_v * n_u):
        v = vu // n_u
        u = vu % n_u
        if not aperture[v, u]:
            continue
        for t in range(n_t):
            j0 = jy[v, u, t]
            f = gy[v, u, t]
            for s in range(n_s):
                i0 = ix[v, u, s]
                g = gx[v, u, s]
                total = 0.0
                if 0 <= j0 < n_y:
                    if 0 <= i0 < n_x:
                        total += (1.0 - f) * (1.0 - g) * plane[j0, i0]
                    if 0 <= i0 + 1 < n_x:
                        total += (1.0 - f) * g * plane[j0, i0 + 1]
                if 0 <= j0 + 1 < n_y:
                    if 0 <= i0 < n_x:
                        total += f * (1.0 - g) * plane[j0 + 1, i0]
                    if 0 <= i0 + 1 < n_x:
                        total += f * g * plane[j0 + 1, i0 + 1]
                out[v, u, t, s] += total


def forward_project_plane(plane, aperture, slope_y, slope_x, d_um, z_um, grid_y, grid_x, out):
    """Add to ``out`` (V, U, T, S) float64 each ray's bilinear sample of ``plane`` (Y, X) at its
    crossing of depth z (hats one grid spacing wide)."""
    n_v, n_u, n_t, n_s = out.shape
    dy = float(grid_y[1] - grid_y[0]) if len(grid_y) > 1 else 1.0
    dx = float(grid_x[1] - grid_x[0]) if len(grid_x) > 1 else 1.0
    # continuous grid index of each ray: (y_t + z slope - y_0) / dy
    jy, gy = _taps(lenslet_offsets(n_t, d_um), -slope_y, float(z_um), float(grid_y[0]), dy)
    ix, gx = _taps(lenslet_offsets(n_s, d_um), -slope_x, float(z_um), float(grid_x[0]), dx)
    _sample_plane(np.ascontiguousarray(plane, dtype=np.float64), np.ascontiguousarray(aperture, dtype=np.bool_),
                  jy, gy, ix, gx, out)
    return out
