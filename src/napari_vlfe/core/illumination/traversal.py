"""The one exact ray traversal shared by the ray cast, the transport matrix B and the simulator.

A ray (v, u, t, s) starts at its lenslet, ``(y_t, x_s)`` at z = 0, and moves
``(slope_y[v, u], slope_x[v, u])`` laterally per um of depth (the 2D sine condition,
:func:`~napari_vlfe.core.optics.rays.ray_slopes`). It is followed through the volume grid by a 3D
digital differential analyser (Amanatides & Woo 1987), parametrised by depth: from the depth where
it enters the grid (or the first plane asked for) it steps to whichever cell boundary (x, y or z)
comes next, so it visits **every cell it enters**, in order, each with the length of its chord.
Cells touched only at an edge or corner (chord shorter than :data:`MIN_CHORD` of the smallest
spacing) do not count: a ray grazing a boundary enters neither neighbour.

Of the cells a ray enters it *sees* the ones with a row in ``row_of_voxel`` (E and N voxels for the
ray cast and B; every voxel for the simulator). Along the way it carries the log of its
transmission, accumulated in log space so thousands of factors neither underflow to garbage nor
lose precision: a voxel of transmission alpha crossed along a chord of length l multiplies it by
``alpha^(l / dz)`` (alpha is the transmission of one voxel crossed along the axis; Beer-Lambert
makes a longer chord absorb more), and an opaque voxel (alpha = 0) stops it. What it does at each
voxel it sees is the walk's ``mode``:

``COUNT``    count the voxels (the column lengths of B);
``FILL``     write each voxel's row and its weight into B's CSC slots: the transmission up to the
             voxel times the chord's sampling weight ``l / dz`` (DESIGN.md: "times the sampling weight
             of i on the ray"), so a ray clipping a corner delivers less than one crossing it;
``DEPOSIT``  add the ray's intensity times the same weight to the voxel (the simulator's light;
             dark rays are skipped, which is also what makes the geometric model cheap). A ray may
             stand for ``Q`` sub-rays (the directions of its pixel's cell, for the beam model), each
             walked with weight 1 / Q;
``STATES``   set the ray-cast bits: hit E, hit N, N before the first E.

Rays whose direction lies outside the NA (``kx^2 + ky^2 > (NA/n)^2``, DESIGN.md) are not walked in
any mode: they carry no light.

One kernel serves all four, so the voxels B counts, the values it stores, the light the simulator
deposits and the voxels the ray cast tests can never disagree. The ray cast also has a voxel-driven
path for sparse labels (:mod:`~napari_vlfe.core.illumination.raycast`) that tests each labelled
voxel's box against the rays that can reach it with the same chord rule; a test holds the two
equal, and both against a brute-force reference written independently in the tests.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np

from napari_vlfe.core.grid import VolumeGrid

__all__ = ["ray_cells", "MIN_CHORD"]

COUNT, FILL, DEPOSIT, STATES = 0, 1, 2, 3
#: a chord shorter than this fraction of the smallest voxel spacing is a touch, not an entry
MIN_CHORD = 1e-9


class GridGeometry(NamedTuple):
    """The volume grid as the kernels read it (um): the outer boundary of the first cell (its centre
    minus half a spacing), the spacings, the shape, and the shortest chord that is an entry."""

    z_lo: float
    y_lo: float
    x_lo: float
    dz: float
    dy: float
    dx: float
    n_z: int
    n_y: int
    n_x: int
    min_chord: float


class RayArrays(NamedTuple):
    """The rays as the kernels read them: where each lenslet row / column crosses z = 0 (T,), (S,),
    the slopes per direction ((V, U), or (V, U, Q) for Q sub-rays), each sub-ray's share of its
    ray's light (V, U, Q) and the pupil (V, U) uint8: directions outside it are never walked."""

    lens_y: np.ndarray
    lens_x: np.ndarray
    slope_y: np.ndarray
    slope_x: np.ndarray
    sub_weight: np.ndarray
    pupil: np.ndarray


class Rows(NamedTuple):
    """The voxels the rays see: the row of each voxel (Z, Y, X) int32 (-1: passed without effect),
    each row's log transmission per axial crossing (0 transparent, -inf opaque) and its class (1 E, 2 N)."""

    row_of_voxel: np.ndarray
    log_alpha: np.ndarray
    row_class: np.ndarray


class Outputs(NamedTuple):
    """What a walk writes: column lengths (COUNT), B's CSC arrays (FILL), light per part and row
    (DEPOSIT), ray states (STATES); the arrays a mode does not use are placeholders of size 1."""

    counts: np.ndarray
    indptr: np.ndarray
    indices: np.ndarray
    data: np.ndarray
    deposit: np.ndarray
    states: np.ndarray


class Runs(NamedTuple):
    """Runs of voxels of one class along x (:func:`label_runs`): first and last column, the row of
    the first voxel, the class, and the run's box [z lo, z hi, y lo, y hi, x lo, x hi] (um)."""

    i0: np.ndarray
    i1: np.ndarray
    row0: np.ndarray
    cls: np.ndarray
    box: np.ndarray


def grid_geometry(grid: VolumeGrid) -> GridGeometry:
    """The grid as the kernels take it (:class:`GridGeometry`)."""
    (dz, dy, dx), (z0, y0, x0) = grid.spacing_um, grid.origin_um
    n_z, n_y, n_x = (int(n) for n in grid.shape)
    return GridGeometry(float(z0 - dz / 2), float(y0 - dy / 2), float(x0 - dx / 2), float(dz), float(dy), float(dx),
                        n_z, n_y, n_x, float(MIN_CHORD * min(dz, dy, dx)))


def _placeholder(dtype=np.float64) -> np.ndarray:
    return np.zeros(1, dtype)


@numba.njit(cache=True, nogil=True)
def _slab(origin, slope, inv_slope, lo, hi):
    """Depth interval where ``origin + slope z`` lies in [lo, hi] (empty: first > second). A ray
    parallel to the axis lies in the half-open cell [lo, hi), so a ray exactly on a boundary plane
    belongs to one cell, the one the traversal's floor picks. Every depth of a boundary crossing,
    here and in :func:`trace`, is ``(edge - origin) * inv_slope``: one formula, so the two paths
    agree to the last bit."""
    if slope == 0.0:
        if lo <= origin < hi:
            return -np.inf, np.inf
        return np.inf, -np.inf
    a = (lo - origin) * inv_slope
    b = (hi - origin) * inv_slope
    if a < b:
        return a, b
    return b, a


@numba.njit(cache=True, nogil=True)
def _inverse(slope):
    return 1.0 / slope if slope != 0.0 else 0.0


@numba.njit(cache=True, nogil=True)
def trace(y0, x0, sy, sx, geo, k_lo, k_hi, cells):
    """Cells entered by the ray ``(y0 + sy z, x0 + sx z)`` between the planes k_lo and k_hi
    (inclusive), in order; writes cell indices and chord lengths (um) into the buffers ``cells``
    (k, y, x, length; ``Z + Y + X`` entries each) and returns how many."""
    out_k, out_y, out_x, out_len = cells
    za = geo.z_lo + k_lo * geo.dz
    zb = geo.z_lo + (k_hi + 1) * geo.dz
    inv_x, inv_y = _inverse(sx), _inverse(sy)
    a, b = _slab(x0, sx, inv_x, geo.x_lo, geo.x_lo + geo.n_x * geo.dx)
    za, zb = max(za, a), min(zb, b)
    a, b = _slab(y0, sy, inv_y, geo.y_lo, geo.y_lo + geo.n_y * geo.dy)
    za, zb = max(za, a), min(zb, b)
    n = 0
    if not zb > za:
        return n
    norm = math.sqrt(1.0 + sx * sx + sy * sy)  # chord length per um of depth
    # the cell holding the ray just after it enters (the midpoint of a tiny step, clamped to the grid)
    zm = za + min(0.5 * (zb - za), geo.min_chord)
    k = min(max(int(math.floor((zm - geo.z_lo) / geo.dz)), k_lo), k_hi)
    j = min(max(int(math.floor((y0 + sy * zm - geo.y_lo) / geo.dy)), 0), geo.n_y - 1)
    i = min(max(int(math.floor((x0 + sx * zm - geo.x_lo) / geo.dx)), 0), geo.n_x - 1)
    step_y = 1 if sy > 0 else -1
    step_x = 1 if sx > 0 else -1
    z = za
    while True:
        # depth of the next boundary along each axis, from the same edge formulas as the slab test
        z_next_z = geo.z_lo + (k + 1) * geo.dz
        z_next_y = np.inf
        if sy != 0.0:
            z_next_y = (geo.y_lo + (j + (1 if sy > 0 else 0)) * geo.dy - y0) * inv_y
        z_next_x = np.inf
        if sx != 0.0:
            z_next_x = (geo.x_lo + (i + (1 if sx > 0 else 0)) * geo.dx - x0) * inv_x
        z_next = min(z_next_z, z_next_y, z_next_x, zb)
        length = (z_next - z) * norm
        if length > geo.min_chord:
            out_k[n] = k
            out_y[n] = j
            out_x[n] = i
            out_len[n] = length
            n += 1
        if z_next >= zb:
            break
        z = z_next
        # step every axis whose boundary is at this depth (a corner steps two or three at once)
        if z_next_z == z_next:
            k += 1
            if k > k_hi:
                break
        if z_next_y == z_next:
            j += step_y
            if j < 0 or j >= geo.n_y:
                break
        if z_next_x == z_next:
            i += step_x
            if i < 0 or i >= geo.n_x:
                break
    return n


@numba.njit(cache=True, nogil=True)
def _cell_buffers(geo):
    n_buffer = geo.n_z + geo.n_y + geo.n_x + 3
    return (np.empty(n_buffer, np.int64), np.empty(n_buffer, np.int64), np.empty(n_buffer, np.int64),
            np.empty(n_buffer, np.float64))


@numba.njit(parallel=True, cache=True, nogil=True)
def _walk(mode, rays, geo, k_lo, k_hi, rows, intensity, n_parts, out):
    # the arrays are named before the parallel loop: numba's parfors do not write through an
    # array read from a tuple inside the loop (measured: every count stayed 0)
    lens_y, lens_x, slope_y, slope_x, sub_weight, pupil = rays
    counts, indptr, indices, data, deposit, states = out
    row_of_voxel, log_alpha, row_class = rows
    dz = geo.dz
    n_v, n_u, n_q = slope_y.shape
    n_t = lens_y.shape[0]
    n_s = lens_x.shape[0]
    # directions are split into n_parts interleaved sets; each part writes only its own rays'
    # columns of B, its own states and its own deposit buffer, so parts never race
    for part in numba.prange(n_parts):
        cells = _cell_buffers(geo)
        out_k, out_y, out_x, out_len = cells
        for vu in range(part, n_v * n_u, n_parts):
            v = vu // n_u
            u = vu % n_u
            if pupil[v, u] == 0:
                continue  # outside the NA: no light, no column of B, no state
            for t in range(n_t):
                for s in range(n_s):
                    j = (vu * n_t + t) * n_s + s
                    weight = 1.0
                    if mode == DEPOSIT:
                        weight = intensity[j]
                        if weight == 0.0:
                            continue
                    slot = indptr[j] if mode == FILL else 0
                    state = 0
                    for q in range(n_q):
                        w_q = weight * sub_weight[v, u, q]
                        if w_q == 0.0:
                            continue
                        n = trace(lens_y[t], lens_x[s], slope_y[v, u, q], slope_x[v, u, q], geo, k_lo, k_hi, cells)
                        # the cells in order: what the mode does at each voxel the ray sees, with the
                        # log transmission accumulated before it
                        log_t = 0.0
                        for e in range(n):
                            row = row_of_voxel[out_k[e], out_y[e], out_x[e]]
                            if row < 0:
                                continue
                            if log_t == -np.inf:
                                break  # an opaque voxel stopped the ray
                            w = out_len[e] / dz
                            if mode == FILL:
                                indices[slot] = row
                                data[slot] = math.exp(log_t) * w
                            elif mode == DEPOSIT:
                                deposit[part, row] += w_q * w * math.exp(log_t)
                            elif mode == STATES:
                                if row_class[row] == 1:
                                    state |= 1
                                elif state & 1:
                                    state |= 2
                                else:
                                    state |= 6
                            slot += 1
                            la = log_alpha[row]
                            if la != 0.0:
                                log_t += la * w  # alpha^(l/dz); -inf for an opaque voxel
                    if mode == COUNT:
                        counts[j] = slot
                    elif mode == STATES:
                        states[j] = state


def _check_outputs(mode, n_rays, counts, indptr, indices, data) -> None:
    """The kernels write without bounds checks: an output of the wrong size or type would corrupt
    memory, so it is refused here."""
    if mode == COUNT and (counts is None or counts.shape != (n_rays,) or counts.dtype != np.int64):
        raise ValueError(f"counts must be int64 of shape ({n_rays},) (one per ray), got "
                         f"{None if counts is None else (counts.dtype, counts.shape)}")
    if mode == FILL:
        if indptr is None or indptr.shape != (n_rays + 1,) or indptr.dtype != np.int64:
            raise ValueError(f"indptr must be int64 of shape ({n_rays + 1},) (CSC, one column per ray), got "
                             f"{None if indptr is None else (indptr.dtype, indptr.shape)}")
        if (indices is None or data is None or indices.dtype != np.int32 or indices.size < indptr[-1]
                or data.size < indptr[-1]):
            raise ValueError(f"indices (int32) and data must hold indptr[-1] = {int(indptr[-1])} entries")


def walk_rays(mode: int, grid: VolumeGrid, lens_y_um, lens_x_um, slope_y, slope_x, row_of_voxel, log_alpha, *,
              planes=None, row_class=None, intensity=None, counts=None, indptr=None, indices=None, data=None,
              n_rows_out: int = 0, pupil=None, sub_weight=None):
    """Walk every ray (v, u, t, s) through the grid with the exact traversal.

    Parameters
    ----------
    mode : COUNT, FILL, DEPOSIT or STATES
    grid : VolumeGrid
    lens_y_um, lens_x_um : float64 (T,), (S,)
        Where the rays of lenslet row t and column s cross z = 0.
    slope_y, slope_x : float64 (V, U) or (V, U, Q)
        Lateral shift per um of depth; (V, U, Q): Q sub-rays per ray (DEPOSIT only).
    row_of_voxel : int32 (Z, Y, X)
        The row of each voxel the rays see, -1 for voxels they pass without effect.
    log_alpha : float64 (rows,)
        log transmission of each row's voxel per axial crossing (0 transparent, -inf opaque).
    planes : (k_lo, k_hi), optional
        Only the part of each ray between these planes (inclusive) is walked; default all.
    row_class : uint8 (rows,), STATES only
        1 for E, 2 for N.
    intensity : float64 (V*U*T*S,), DEPOSIT only
    counts : int64 (rays,), COUNT only (written)
    indptr, indices, data : FILL only
        CSC arrays of B, written in place.
    n_rows_out : int, DEPOSIT only
        Number of rows; the deposit per row is returned.
    pupil : bool (V, U), optional
        Directions inside the NA; the others are never walked. Default all.
    sub_weight : float64 (V, U, Q), optional
        Share of the ray's intensity each sub-ray carries (DEPOSIT); default 1 / Q each.

    Returns
    -------
    DEPOSIT: float64 (rows,) light per row; STATES: uint8 (V*U*T*S,); COUNT and FILL: None.
    """
    slope_y = np.asarray(slope_y, dtype=np.float64)
    slope_x = np.asarray(slope_x, dtype=np.float64)
    if slope_y.ndim == 2:
        slope_y, slope_x = slope_y[:, :, None], slope_x[:, :, None]
    slope_y, slope_x = np.ascontiguousarray(slope_y), np.ascontiguousarray(slope_x)
    n_v, n_u, n_q = slope_y.shape
    if mode != DEPOSIT and n_q != 1:
        raise ValueError("sub-rays (slopes of shape (V, U, Q > 1)) are for the DEPOSIT mode only")
    rays = RayArrays(np.ascontiguousarray(lens_y_um, dtype=np.float64), np.ascontiguousarray(lens_x_um, dtype=np.float64),
                     slope_y, slope_x,
                     np.full(slope_y.shape, 1.0 / n_q) if sub_weight is None
                     else np.ascontiguousarray(sub_weight, dtype=np.float64),
                     np.ones((n_v, n_u), np.uint8) if pupil is None else np.ascontiguousarray(pupil, dtype=np.uint8))
    n_rays = n_v * n_u * rays.lens_y.size * rays.lens_x.size
    _check_outputs(mode, n_rays, counts, indptr, indices, data)
    if mode == DEPOSIT and (intensity is None or np.size(intensity) != n_rays):
        raise ValueError(f"intensity must hold one value per ray ({n_rays}), got "
                         f"{None if intensity is None else np.size(intensity)}")
    if row_of_voxel.shape != tuple(grid.shape) or np.asarray(log_alpha).size < int(row_of_voxel.max(initial=-1)) + 1:
        raise ValueError(f"row_of_voxel must have the grid's shape {tuple(grid.shape)} and log_alpha a value per row")
    k_lo, k_hi = (0, grid.shape[0] - 1) if planes is None else (int(planes[0]), int(planes[1]))
    n_parts = max(1, min(numba.get_num_threads(), n_v * n_u))
    out = Outputs(_placeholder(np.int64) if counts is None else counts,
                  _placeholder(np.int64) if indptr is None else indptr,
                  _placeholder(np.int32) if indices is None else indices,
                  _placeholder() if data is None else data,
                  np.zeros((n_parts if mode == DEPOSIT else 1, max(1, n_rows_out))),
                  np.zeros(n_rays if mode == STATES else 1, np.uint8))
    rows = Rows(row_of_voxel, np.ascontiguousarray(log_alpha, dtype=np.float64),
                _placeholder(np.uint8) if row_class is None else np.ascontiguousarray(row_class, dtype=np.uint8))
    if k_hi >= k_lo and min(grid.shape) > 0:
        _walk(mode, rays, grid_geometry(grid), k_lo, k_hi, rows,
              _placeholder() if intensity is None else np.ascontiguousarray(intensity, dtype=np.float64).ravel(),
              n_parts, out)
    elif mode == COUNT and counts is not None:
        counts[:] = 0
    if mode == DEPOSIT:
        return out.deposit.sum(axis=0)[:n_rows_out]
    if mode == STATES:
        return out.states
    return None


def ray_cells(grid: VolumeGrid, y0_um: float, x0_um: float, slope_y: float, slope_x: float):
    """The cells one ray enters, in order, and its chord in each: ``(k, j, i)`` int (N, 3) and
    lengths (N,) um. The ray crosses z = 0 at (y0, x0) and moves (slope_y, slope_x) per um of depth."""
    if min(grid.shape) == 0:
        return np.zeros((0, 3), np.int64), np.zeros(0)
    geo = grid_geometry(grid)
    cells = _cell_buffers(geo)
    n = trace(float(y0_um), float(x0_um), float(slope_y), float(slope_x), geo, 0, grid.shape[0] - 1, cells)
    return np.stack([c[:n] for c in cells[:3]], axis=1), cells[3][:n]


@numba.njit(cache=True, nogil=True)
def _reachable_lenslets(box, sy, sx, lens_y, lens_x, inv_dt, inv_ds):
    """The lenslets (t0..t1, s0..s1) whose ray of slope (sy, sx) can reach ``box``: its lateral sweep
    over the box's depth [zl, zh], ``[x + sx zl, x + sx zh]`` sorted by the slope's sign, overlaps
    the box (a hair wider: the slab test decides)."""
    zl, zh, yl, yh, xl, xh = box[0], box[1], box[2], box[3], box[4], box[5]
    sx_lo, sx_hi = (sx, 0.0) if sx < 0 else (0.0, sx)
    sy_lo, sy_hi = (sy, 0.0) if sy < 0 else (0.0, sy)
    lo_x = (xl - (sx_hi * zh + sx_lo * zl) - lens_x[0]) * inv_ds
    hi_x = (xh - (sx_hi * zl + sx_lo * zh) - lens_x[0]) * inv_ds
    lo_y = (yl - (sy_hi * zh + sy_lo * zl) - lens_y[0]) * inv_dt
    hi_y = (yh - (sy_hi * zl + sy_lo * zh) - lens_y[0]) * inv_dt
    s0 = max(0, int(math.ceil(lo_x - 1e-9)))
    s1 = min(lens_x.shape[0] - 1, int(math.floor(hi_x + 1e-9)))
    t0 = max(0, int(math.ceil(lo_y - 1e-9)))
    t1 = min(lens_y.shape[0] - 1, int(math.floor(hi_y + 1e-9)))
    return t0, t1, s0, s1


@numba.njit(cache=True, nogil=True)
def _store_states(first_e, first_n, states, base):
    """Each ray's state from the depths where it first enters E and N (inf: never)."""
    for r in range(first_e.shape[0]):
        state = 0
        if first_e[r] < np.inf:
            state |= 1
        if first_n[r] < np.inf:
            state |= 2
            if first_n[r] < first_e[r]:
                state |= 4
        states[base + r] = state


@numba.njit(cache=True, nogil=True)
def _fill_column(lo, hi, indices, data, entry, chords, log_alpha, dz):
    """One column of B: its voxels ordered by the depth the ray enters them (insertion sort:
    columns are short), then each voxel's transmission up to it times its chord's weight."""
    for a in range(lo + 1, hi):
        key_entry = entry[a]
        key_row = indices[a]
        key_chord = chords[a]
        b = a - 1
        while b >= lo and entry[b] > key_entry:
            entry[b + 1] = entry[b]
            indices[b + 1] = indices[b]
            chords[b + 1] = chords[b]
            b -= 1
        entry[b + 1] = key_entry
        indices[b + 1] = key_row
        chords[b + 1] = key_chord
    log_t = 0.0
    for a in range(lo, hi):
        w = chords[a] / dz
        if log_t == -np.inf:
            data[a] = 0.0  # behind an opaque voxel: no light (dropped from B)
            continue
        value = math.exp(log_t) * w
        # below float32's smallest normal: an exact 0 (dropped), never a denormal
        data[a] = value if value >= 1.1754943508222875e-38 else 0.0
        la = log_alpha[indices[a]]
        if la != 0.0:
            log_t += la * w


@numba.njit(parallel=True, cache=True, nogil=True)
def _voxel_walk(mode, runs, log_alpha, rays, geo, n_parts, out, scratch):
    # the arrays are named before the parallel loop (see _walk)
    counts, indptr, indices, data, _, states = out
    entry, chords = scratch
    run_i0, run_i1, run_row0, run_class, boxes = runs
    lens_y, lens_x, slope_y, slope_x, _, pupil = rays
    n_v, n_u = slope_y.shape
    n_t = lens_y.shape[0]
    n_s = lens_x.shape[0]
    inv_dt = 1.0 / (lens_y[1] - lens_y[0]) if n_t > 1 else 1.0
    inv_ds = 1.0 / (lens_x[1] - lens_x[0]) if n_s > 1 else 1.0
    n_ts = n_t * n_s
    for part in numba.prange(n_parts):
        first_e = np.empty(n_ts)
        first_n = np.empty(n_ts)
        cursor = np.zeros(n_ts, np.int64)
        for vu in range(part, n_v * n_u, n_parts):
            v = vu // n_u
            u = vu % n_u
            if pupil[v, u] == 0:
                continue  # outside the NA: no light, no column of B, no state
            base = vu * n_ts
            if mode == STATES:
                first_e[:] = np.inf
                first_n[:] = np.inf
            elif mode == FILL:
                for r in range(n_ts):
                    cursor[r] = indptr[base + r]
            sy = slope_y[v, u]
            sx = slope_x[v, u]
            inv_x, inv_y = _inverse(sx), _inverse(sy)
            norm = math.sqrt(1.0 + sx * sx + sy * sy)
            for q in range(boxes.shape[0]):
                box = boxes[q]
                t0, t1, s0, s1 = _reachable_lenslets(box, sy, sx, lens_y, lens_x, inv_dt, inv_ds)
                for t in range(t0, t1 + 1):
                    a_y, b_y = _slab(lens_y[t], sy, inv_y, box[2], box[3])
                    za_y = max(box[0], a_y)
                    zb_y = min(box[1], b_y)
                    if not zb_y > za_y:
                        continue
                    for s in range(s0, s1 + 1):
                        x0 = lens_x[s]
                        a_x, b_x = _slab(x0, sx, inv_x, box[4], box[5])
                        za = max(za_y, a_x)
                        zb = min(zb_y, b_x)
                        if (zb - za) * norm <= geo.min_chord:
                            continue
                        r = t * n_s + s
                        if mode == STATES:
                            # entering the run's box is entering its first cell on the ray
                            if run_class[q] == 1:
                                if za < first_e[r]:
                                    first_e[r] = za
                            elif za < first_n[r]:
                                first_n[r] = za
                            continue
                        # the run's cells the ray passes, each with its own slab (same edges)
                        i0, i1 = run_i0[q], run_i1[q]
                        if sx == 0.0:
                            ia = ib = min(max(int(math.floor((x0 - geo.x_lo) / geo.dx)), i0), i1)
                        else:
                            ia = min(max(int(math.floor((x0 + sx * za - geo.x_lo) / geo.dx)), i0), i1)
                            ib = min(max(int(math.floor((x0 + sx * zb - geo.x_lo) / geo.dx)), i0), i1)
                            if ia > ib:
                                ia, ib = ib, ia
                            # a cell the rounding of floor could leave out would hold a chord of
                            # ~1e-15 um, below the touch threshold anyway
                        for i in range(ia, ib + 1):
                            c_a, c_b = _slab(x0, sx, inv_x, geo.x_lo + i * geo.dx, geo.x_lo + (i + 1) * geo.dx)
                            ca = max(za, c_a)
                            chord = (min(zb, c_b) - ca) * norm
                            if chord <= geo.min_chord:
                                continue
                            if mode == COUNT:
                                counts[base + r] += 1
                            else:
                                slot = cursor[r]
                                indices[slot] = run_row0[q] + (i - i0)
                                chords[slot] = chord  # float64: the weights' error adds up along the ray
                                entry[slot] = ca
                                cursor[r] = slot + 1
            if mode == STATES:
                _store_states(first_e, first_n, states, base)
            elif mode == FILL:
                for r in range(n_ts):
                    _fill_column(indptr[base + r], indptr[base + r + 1], indices, data, entry, chords, log_alpha,
                                 geo.dz)


def label_runs(labels) -> tuple[np.ndarray, ...]:

    """Runs of equal non-zero labels along x: (k, j, i0, i1, first row, class) per run, int64 /
    uint8; rows number the labelled voxels in C order (``np.flatnonzero``)."""
    flat = np.asarray(labels).reshape(-1, labels.shape[2])
    padded = np.zeros((flat.shape[0], flat.shape[1] + 2), np.int16)
    padded[:, 1:-1] = flat
    change = np.diff(padded, axis=1) != 0  # (rows, X + 1): a run starts or ends between columns
    rows, cols = np.nonzero(change)
    # a boundary at column c starts a run when labels[c] != 0, and ends the previous run when labels[c-1] != 0
    starts_row, starts_col = rows[padded[rows, cols + 1] != 0], cols[padded[rows, cols + 1] != 0]
    ends_row, ends_col = rows[padded[rows, cols] != 0], cols[padded[rows, cols] != 0] - 1
    order_s = np.lexsort((starts_col, starts_row))
    order_e = np.lexsort((ends_col, ends_row))
    r, i0, i1 = starts_row[order_s], starts_col[order_s], ends_col[order_e]
    counts = np.count_nonzero(flat, axis=1)
    row_start = np.concatenate([[0], np.cumsum(counts)])[:-1]
    # first row of each run: the labelled voxels before it in its (k, j) row
    prefix = np.cumsum(flat != 0, axis=1) - (flat != 0)
    first_row = row_start[r] + prefix[r, i0]
    return (r // labels.shape[1]).astype(np.int64), (r % labels.shape[1]).astype(np.int64), i0.astype(np.int64), \
        i1.astype(np.int64), first_row.astype(np.int64), flat[r, i0].astype(np.uint8)


def walk_voxels(mode: int, grid: VolumeGrid, lens_y_um, lens_x_um, slope_y, slope_x, labels, *, log_alpha=None,
                counts=None, indptr=None, indices=None, data=None, pupil=None):
    """The voxel-driven twin of :func:`walk_rays` for STATES, COUNT and FILL.

    Labelled voxels are grouped into runs of one class along x (boxes). For each direction inside
    the NA and each run, the few lenslets whose ray can reach the box are tested with the same slab
    rule, edges and minimum chord as the traversal; a ray that enters a box enters the run's cells
    its x range covers, each tested with its own slab. So the (ray, voxel) pairs are those of the
    ray walk; FILL then orders each ray's voxels by the depth it enters them and applies the same
    transmissions. Rows are the labelled voxels in C order (``np.flatnonzero``). The cost grows with
    the runs x directions and the pairs found, not with rays x planes.

    Returns STATES: uint8 (V*U*T*S,); COUNT, FILL: None (arrays written in place; FILL's ``data``
    may be float32, the chords and transmissions are computed in float64 all the same).
    """
    slope_y = np.ascontiguousarray(slope_y, dtype=np.float64)
    slope_x = np.ascontiguousarray(slope_x, dtype=np.float64)
    n_v, n_u = slope_y.shape
    rays = RayArrays(np.ascontiguousarray(lens_y_um, dtype=np.float64), np.ascontiguousarray(lens_x_um, dtype=np.float64),
                     slope_y, slope_x, _placeholder(),
                     np.ones((n_v, n_u), np.uint8) if pupil is None else np.ascontiguousarray(pupil, dtype=np.uint8))
    k, j, i0, i1, row0, cls = label_runs(labels)
    # each run's box [z, y, x lo/hi], from the same edge formulas as the traversal
    geo = grid_geometry(grid)
    box = np.stack([geo.z_lo + k * geo.dz, geo.z_lo + (k + 1) * geo.dz, geo.y_lo + j * geo.dy,
                    geo.y_lo + (j + 1) * geo.dy, geo.x_lo + i0 * geo.dx, geo.x_lo + (i1 + 1) * geo.dx], axis=1)
    n_rays = n_v * n_u * rays.lens_y.size * rays.lens_x.size
    _check_outputs(mode, n_rays, counts, indptr, indices, data)
    if mode == FILL and (log_alpha is None or np.size(log_alpha) < int(np.count_nonzero(labels))):
        raise ValueError("log_alpha must hold a value per labelled voxel (FILL)")
    out = Outputs(_placeholder(np.int64) if counts is None else counts,
                  _placeholder(np.int64) if indptr is None else indptr,
                  _placeholder(np.int32) if indices is None else indices,
                  _placeholder() if data is None else data, np.zeros((1, 1)),
                  np.zeros(n_rays if mode == STATES else 1, np.uint8))
    scratch = (np.empty(data.size), np.empty(data.size)) if data is not None else (_placeholder(), _placeholder())
    _voxel_walk(mode, Runs(i0, i1, row0, cls, box), _placeholder() if log_alpha is None
                else np.ascontiguousarray(log_alpha, np.float64), rays, geo,
                max(1, min(numba.get_num_threads(), n_v * n_u)), out, scratch)
    return out.states if mode == STATES else None
