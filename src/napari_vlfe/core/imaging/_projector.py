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

__all__ = ["hat_weights", "back_project", "padded_views", "forward_project_plane"]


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


@numba.njit(parallel=True, cache=True, fastmath=True)
def _gather_views(padded, views, ty, wy0, wy1, sx, wx0, wx1, plane):
    """plane[j, i] = sum over views of the bilinear sample of the zero-bordered view at (ty, sx):
    indices are pre-clamped into the zero border and weights pre-zeroed, so the loop has no branch."""
    n_views = views.shape[0]
    n_y = ty.shape[1]
    n_x = sx.shape[1]
    for j in numba.prange(n_y):
        for q in range(n_views):
            a0 = wy0[q, j]
            a1 = wy1[q, j]
            if a0 == 0.0 and a1 == 0.0:
                continue
            vq = views[q]
            t0 = ty[q, j]
            for i in range(n_x):
                s0 = sx[q, i]
                b0 = wx0[q, i]
                b1 = wx1[q, i]
                plane[j, i] += a0 * (b0 * padded[vq, t0, s0] + b1 * padded[vq, t0, s0 + 1]) + a1 * (
                    b0 * padded[vq, t0 + 1, s0] + b1 * padded[vq, t0 + 1, s0 + 1])


def _axis_taps(axis_um, slopes, z, first_um, spacing_um, n_valid, lo, hi):
    """For every view q and output sample: the padded index of the lower tap (clamped into the zero
    border), the two weights with taps outside [lo, hi) zeroed, and the ray-count weights of the
    whole array [0, n_valid). Shapes (Q, N)."""
    position = (axis_um[None, :] - z * slopes[:, None] - first_um) / spacing_um
    floor = np.floor(position)
    frac = position - floor
    i0 = floor.astype(np.int64)
    inside0 = (i0 >= lo) & (i0 < hi)
    inside1 = (i0 + 1 >= lo) & (i0 + 1 < hi)
    w0 = np.where(inside0, 1.0 - frac, 0.0)
    w1 = np.where(inside1, frac, 0.0)
    # padded index: row lo sits at 1; anything outside reads the zero borders 0 or hi - lo + 1
    index = np.clip(i0 - lo + 1, 0, hi - lo)
    count = np.where((i0 >= 0) & (i0 < n_valid), 1.0 - frac, 0.0) + np.where((i0 + 1 >= 0) & (i0 + 1 < n_valid), frac, 0.0)
    return index, w0, w1, count


def padded_views(lf) -> np.ndarray:
    """The views of ``lf`` (V, U, T, S) as (V*U, T+2, S+2) float32 with a zero border (for :func:`back_project`)."""
    n_v, n_u, n_t, n_s = lf.shape
    padded = np.zeros((n_v * n_u, n_t + 2, n_s + 2), dtype=np.float32)
    padded[:, 1:-1, 1:-1] = np.asarray(lf, dtype=np.float32).reshape(n_v * n_u, n_t, n_s)
    return padded


def back_project(lf, aperture, slope_y, slope_x, d_um, z_um, y_axis, x_axis, *, n_t_total=None, t_lo=0,
                 want_count=True, padded=None):
    """Sum of the rays of ``lf`` (V, U, Tb, S; rows ``t_lo`` ... of a ``n_t_total``-row array) on
    the plane z, with lenslet-wide hats; returns (plane, ray count), float64 (Y, X) each.

    The count is the summed hat weight of every ray inside the NA of the *whole* array at each
    pixel (what refocusing divides by); it needs no data: a (Y, views) x (views, X) product.
    ``padded``: :func:`padded_views` of ``lf`` when several planes are refocused from it."""
    n_v, n_u, n_tb, n_s = lf.shape
    n_t_total = n_tb if n_t_total is None else int(n_t_total)
    v_idx, u_idx = np.nonzero(np.asarray(aperture, dtype=bool))
    views = (v_idx * n_u + u_idx).astype(np.int64)
    sy, sx_slopes = slope_y[v_idx, u_idx], slope_x[v_idx, u_idx]
    z = float(z_um)
    ty, wy0, wy1, cy = _axis_taps(np.asarray(y_axis, np.float64), sy, z, lenslet_offsets(n_t_total, d_um)[0], d_um,
                                  n_t_total, int(t_lo), int(t_lo) + n_tb)
    sx, wx0, wx1, cx = _axis_taps(np.asarray(x_axis, np.float64), sx_slopes, z, lenslet_offsets(n_s, d_um)[0], d_um,
                                  n_s, 0, n_s)
    if padded is None:
        padded = padded_views(lf)
    plane = np.zeros((len(y_axis), len(x_axis)))
    if views.size:
        _gather_views(padded, views, ty, wy0, wy1, sx, wx0, wx1, plane)
    count = cy.T @ cx if want_count else np.zeros((1, 1))
    return plane, count


@numba.njit(parallel=True, cache=True)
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
