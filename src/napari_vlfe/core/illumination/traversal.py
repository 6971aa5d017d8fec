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

One traversal (:func:`_follow`) serves all four, inlined into a walk compiled for each mode, so
the voxels B counts, the values it stores, the light the simulator deposits and the voxels the ray
cast tests can never disagree. The ray cast and B also have a voxel-driven path
(:func:`walk_voxels`, the cheaper one wherever labels are a small part of the volume) that tests
the labelled voxels' boxes against the rays that can reach them with the same slab rule, edges and
chord threshold; tests hold the two equal, and both against a brute-force reference written
independently in the tests.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np

from napari_vlfe.core.grid import VolumeGrid

__all__ = ["ray_cells", "MIN_CHORD"]

COUNT, FILL, DEPOSIT, STATES, TRACE = 0, 1, 2, 3, 4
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
    """Runs of voxels of one class along x (:func:`label_runs`), in C order: first and last column,
    the row of B of the first voxel, the first run of each line (k, j) of the volume (Z * Y + 1
    entries) and each run's box [z lo, z hi, y lo, y hi, x lo, x hi] (um)."""

    i0: np.ndarray
    i1: np.ndarray
    row0: np.ndarray
    first_of_line: np.ndarray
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


@numba.njit(cache=True, nogil=True, inline="always")
def _follow(mode, every_voxel, y0, x0, sy, sx, geo, k_lo, k_hi, cells, rows, w_q, out, slot, part):
    """Follow the ray ``(y0 + sy z, x0 + sx z)`` between the planes k_lo and k_hi (inclusive)
    through every cell it enters, in order, and do the walk's ``mode`` at each as it is entered
    (no buffer of cells read again). Inlined where it is called, always with a constant mode (and
    ``every_voxel``): the compiler drops the other modes' code from the loop (measured 1.3x the
    time per step with every mode's tests in it). ``every_voxel``: every voxel is its own row
    (flat C order), with no table to look rows up in (the simulator's walk). TRACE writes the
    cells and their chords (um) into ``cells`` (k, y, x, length; ``Z + Y + X`` entries each); the
    other modes act on the cells the ray sees (a row in ``rows``) with the log transmission
    accumulated before each, stopping at an opaque one, and at the first cell after which the
    ray's state can no longer change (STATES). Returns ``(entries, state)``: cells written
    (TRACE), B's entries counted or written from ``slot`` (COUNT, FILL; returned as the next
    slot), or the ray's state bits (STATES)."""
    row_of_voxel, log_alpha, row_class = rows
    counts, indptr, indices, data, deposit, states = out
    n = slot
    state = 0
    za = geo.z_lo + k_lo * geo.dz
    zb = geo.z_lo + (k_hi + 1) * geo.dz
    inv_x, inv_y = _inverse(sx), _inverse(sy)
    a, b = _slab(x0, sx, inv_x, geo.x_lo, geo.x_lo + geo.n_x * geo.dx)
    za, zb = max(za, a), min(zb, b)
    a, b = _slab(y0, sy, inv_y, geo.y_lo, geo.y_lo + geo.n_y * geo.dy)
    za, zb = max(za, a), min(zb, b)
    if not zb > za:
        return n, state
    norm = math.sqrt(1.0 + sx * sx + sy * sy)  # chord length per um of depth
    # the cell holding the ray just after it enters (the midpoint of a tiny step, clamped to the grid)
    zm = za + min(0.5 * (zb - za), geo.min_chord)
    k = min(max(int(math.floor((zm - geo.z_lo) / geo.dz)), k_lo), k_hi)
    j = min(max(int(math.floor((y0 + sy * zm - geo.y_lo) / geo.dy)), 0), geo.n_y - 1)
    i = min(max(int(math.floor((x0 + sx * zm - geo.x_lo) / geo.dx)), 0), geo.n_x - 1)
    step_y = 1 if sy > 0 else -1
    step_x = 1 if sx > 0 else -1
    # the cell's far edge along y and x: its upper edge when the ray moves up, its lower one when down
    edge_y = 1 if sy > 0 else 0
    edge_x = 1 if sx > 0 else 0
    # depth of the next boundary along each axis, from the same edge formulas as the slab test;
    # each is computed again only when the ray steps along its axis
    z_next_z = geo.z_lo + (k + 1) * geo.dz
    z_next_y = (geo.y_lo + (j + edge_y) * geo.dy - y0) * inv_y if sy != 0.0 else np.inf
    z_next_x = (geo.x_lo + (i + edge_x) * geo.dx - x0) * inv_x if sx != 0.0 else np.inf
    log_t = 0.0
    z = za
    while True:
        z_next = min(z_next_z, z_next_y, z_next_x, zb)
        length = (z_next - z) * norm
        if length > geo.min_chord:
            if mode == TRACE:
                cells[0][n] = k
                cells[1][n] = j
                cells[2][n] = i
                cells[3][n] = length
                n += 1
            else:
                row = (k * geo.n_y + j) * geo.n_x + i if every_voxel else row_of_voxel[k, j, i]
                if every_voxel or row >= 0:
                    w = length / geo.dz
                    if mode == FILL:
                        indices[n] = row
                        data[n] = math.exp(log_t) * w
                    elif mode == DEPOSIT:
                        deposit[part, row] += w_q * w * math.exp(log_t)
                    elif mode == STATES:
                        if row_class[row] == 1:
                            state |= 1
                        elif state & 1:
                            state |= 2
                        else:
                            state |= 6
                        if state & 3 == 3:
                            break  # E and N both met: nothing further changes the state
                    n += 1
                    la = log_alpha[row]
                    if la != 0.0:
                        log_t += la * w  # alpha^(l/dz); -inf for an opaque voxel
                        if log_t == -np.inf:
                            break  # an opaque voxel stopped the ray: no light beyond it
        if z_next >= zb:
            break
        z = z_next
        # step every axis whose boundary is at this depth (a corner steps two or three at once)
        if z_next_z == z_next:
            k += 1
            if k > k_hi:
                break
            z_next_z = geo.z_lo + (k + 1) * geo.dz
        if z_next_y == z_next:
            j += step_y
            if j < 0 or j >= geo.n_y:
                break
            z_next_y = (geo.y_lo + (j + edge_y) * geo.dy - y0) * inv_y
        if z_next_x == z_next:
            i += step_x
            if i < 0 or i >= geo.n_x:
                break
            z_next_x = (geo.x_lo + (i + edge_x) * geo.dx - x0) * inv_x
    return n, state


def _no_rows():
    """Rows for a walk that reads none (TRACE, or every voxel its own row): placeholders."""
    return Rows(np.full((1, 1, 1), -1, np.int32), _placeholder(), _placeholder(np.uint8))


def _no_outputs():
    """Outputs for a walk that writes none of them (TRACE): placeholders."""
    return Outputs(_placeholder(np.int64), _placeholder(np.int64), _placeholder(np.int32), _placeholder(),
                   np.zeros((1, 1)), np.zeros(1, np.uint8))


@numba.njit(cache=True, nogil=True)
def trace(y0, x0, sy, sx, geo, k_lo, k_hi, cells, rows, out):
    """Cells entered by the ray ``(y0 + sy z, x0 + sx z)`` between the planes k_lo and k_hi
    (inclusive), in order; writes cell indices and chord lengths (um) into the buffers ``cells``
    (k, y, x, length; ``Z + Y + X`` entries each) and returns how many. ``rows`` and ``out`` are
    unused placeholders (:func:`_no_rows`, :func:`_no_outputs`), made once by the caller."""
    n, _ = _follow(TRACE, False, y0, x0, sy, sx, geo, k_lo, k_hi, cells, rows, 1.0, out, 0, 0)
    return n


@numba.njit(cache=True, nogil=True)
def _cell_buffers(geo):
    n_buffer = geo.n_z + geo.n_y + geo.n_x + 3
    return (np.empty(n_buffer, np.int64), np.empty(n_buffer, np.int64), np.empty(n_buffer, np.int64),
            np.empty(n_buffer, np.float64))


def _make_walk(mode, every_voxel):
    """Every ray's walk for one ``mode`` (and ``every_voxel``), compiled for it alone: the two are
    constants of the closure, so :func:`_follow` is inlined with them."""

    @numba.njit(parallel=True, cache=True, nogil=True)
    def walk(rays, geo, k_lo, k_hi, rows, intensity, n_parts, out):
        # the arrays are named before the parallel loop: numba's parfors do not write through an
        # array read from a tuple inside the loop (measured: every count stayed 0)
        lens_y, lens_x, slope_y, slope_x, sub_weight, pupil = rays
        counts, indptr, indices, data, deposit, states = out
        n_v, n_u, n_q = slope_y.shape
        n_t = lens_y.shape[0]
        n_s = lens_x.shape[0]
        # directions are split into n_parts interleaved sets; each part writes only its own rays'
        # columns of B, its own states and its own deposit buffer, so parts never race
        for part in numba.prange(n_parts):
            cells = _cell_buffers(geo)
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
                            slot, state = _follow(mode, every_voxel, lens_y[t], lens_x[s], slope_y[v, u, q],
                                                  slope_x[v, u, q], geo, k_lo, k_hi, cells, rows, w_q, out, slot,
                                                  part)
                        if mode == COUNT:
                            counts[j] = slot
                        elif mode == STATES:
                            states[j] = state

    return walk


_WALK = {(mode, every): _make_walk(mode, every) for mode in (COUNT, FILL, DEPOSIT, STATES) for every in (False, True)}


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
    row_of_voxel : int32 (Z, Y, X) or None
        The row of each voxel the rays see, -1 for voxels they pass without effect; None: every
        voxel is its own row, in flat C order (no table read at each step).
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
    every_voxel = row_of_voxel is None
    n_rows = int(np.prod(grid.shape)) if every_voxel else int(row_of_voxel.max(initial=-1)) + 1
    if (not every_voxel and row_of_voxel.shape != tuple(grid.shape)) or np.asarray(log_alpha).size < n_rows:
        raise ValueError(f"row_of_voxel must have the grid's shape {tuple(grid.shape)} (or be None: every voxel a "
                         "row) and log_alpha a value per row")
    k_lo, k_hi = (0, grid.shape[0] - 1) if planes is None else (int(planes[0]), int(planes[1]))
    n_parts = max(1, min(numba.get_num_threads(), n_v * n_u))
    out = Outputs(_placeholder(np.int64) if counts is None else counts,
                  _placeholder(np.int64) if indptr is None else indptr,
                  _placeholder(np.int32) if indices is None else indices,
                  _placeholder() if data is None else data,
                  np.zeros((n_parts if mode == DEPOSIT else 1, max(1, n_rows_out))),
                  np.zeros(n_rays if mode == STATES else 1, np.uint8))
    rows = Rows(_no_rows().row_of_voxel if every_voxel else row_of_voxel,
                np.ascontiguousarray(log_alpha, dtype=np.float64),
                _placeholder(np.uint8) if row_class is None else np.ascontiguousarray(row_class, dtype=np.uint8))
    if k_hi >= k_lo and min(grid.shape) > 0:
        _WALK[mode, every_voxel](rays, grid_geometry(grid), k_lo, k_hi, rows,
                                 _placeholder() if intensity is None
                                 else np.ascontiguousarray(intensity, dtype=np.float64).ravel(), n_parts, out)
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
    n = trace(float(y0_um), float(x0_um), float(slope_y), float(slope_x), geo, 0, grid.shape[0] - 1, cells,
              _no_rows(), _no_outputs())
    return np.stack([c[:n] for c in cells[:3]], axis=1), cells[3][:n]


@numba.njit(cache=True, nogil=True)
def _reachable_range(lo, hi, zl, zh, slope, first, n, inv_pitch):
    """The lenslets (a..b along one axis: n of them from ``first``, 1 / inv_pitch apart) whose ray of
    this slope can reach [lo, hi] at some depth in [zl, zh]: its lateral sweep over the depths,
    ``[x + slope zl, x + slope zh]`` sorted by the slope's sign, overlaps the interval (a hair
    wider: the slab test decides)."""
    s_lo, s_hi = (slope, 0.0) if slope < 0 else (0.0, slope)
    lo_i = (lo - (s_hi * zh + s_lo * zl) - first) * inv_pitch
    hi_i = (hi - (s_hi * zl + s_lo * zh) - first) * inv_pitch
    return max(0, int(math.ceil(lo_i - 1e-9))), min(n - 1, int(math.floor(hi_i + 1e-9)))


@numba.njit(cache=True, nogil=True)
def _reachable_ranges(lo, hi, zl, zh, slope, first, n, inv_pitch, out_a, out_b):
    """:func:`_reachable_range` of every box along one axis (its bounds ``lo``, ``hi``, ``zl``,
    ``zh`` as arrays) into ``out_a``, ``out_b``: one loop over the boxes with nothing else in it,
    which the compiler vectorises (measured 1.3-1.6x the dense scene's states against the ranges
    taken box by box among the slab tests)."""
    for q in range(lo.shape[0]):
        out_a[q], out_b[q] = _reachable_range(lo[q], hi[q], zl[q], zh[q], slope, first, n, inv_pitch)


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
def _grow(array, needed):
    """``array``, or a copy at least twice as long when ``needed`` entries do not fit."""
    if needed <= array.size:
        return array
    bigger = np.empty(max(needed, 2 * array.size), array.dtype)
    for a in range(array.size):  # element by element: a slice assignment costs seconds to compile
        bigger[a] = array[a]
    return bigger


@numba.njit(cache=True, nogil=True)
def _voxel_states(vu0, vu1, boxes, box_class, rays, geo, states):
    """The ray states of the directions vu0 <= vu < vu1 (serially: threads take ranges), from boxes
    that each lie inside one class (:func:`_label_boxes`): a ray enters a class where it first enters
    one of its boxes, so its first E and N depths are minima over the boxes it enters (boxes may
    overlap). Written into ``states``."""
    lens_y, lens_x, slope_y, slope_x, _, pupil = rays
    n_u = slope_y.shape[1]
    n_t = lens_y.shape[0]
    n_s = lens_x.shape[0]
    inv_dt = 1.0 / (lens_y[1] - lens_y[0]) if n_t > 1 else 1.0
    inv_ds = 1.0 / (lens_x[1] - lens_x[0]) if n_s > 1 else 1.0
    n_ts = n_t * n_s
    first = np.empty((2, n_ts))  # the depth each ray first enters E (0) and N (1); inf: never
    x_enter = np.empty(n_s)  # per lenslet column: the box's depth range inside its x slab
    x_leave = np.empty(n_s)
    # the boxes' bounds as columns, and each direction's reachable lenslets of every box
    zl, zh = np.ascontiguousarray(boxes[:, 0]), np.ascontiguousarray(boxes[:, 1])
    yl, yh = np.ascontiguousarray(boxes[:, 2]), np.ascontiguousarray(boxes[:, 3])
    xl, xh = np.ascontiguousarray(boxes[:, 4]), np.ascontiguousarray(boxes[:, 5])
    n_boxes = boxes.shape[0]
    t_first, t_last = np.empty(n_boxes, np.int64), np.empty(n_boxes, np.int64)
    s_first, s_last = np.empty(n_boxes, np.int64), np.empty(n_boxes, np.int64)
    for vu in range(vu0, vu1):
        v = vu // n_u
        u = vu % n_u
        if pupil[v, u] == 0:
            continue  # outside the NA: no light, no state
        first[:] = np.inf
        sy = slope_y[v, u]
        sx = slope_x[v, u]
        inv_x, inv_y = _inverse(sx), _inverse(sy)
        norm = math.sqrt(1.0 + sx * sx + sy * sy)
        _reachable_ranges(yl, yh, zl, zh, sy, lens_y[0], n_t, inv_dt, t_first, t_last)
        _reachable_ranges(xl, xh, zl, zh, sx, lens_x[0], n_s, inv_ds, s_first, s_last)
        for q in range(n_boxes):
            t0, t1, s0, s1 = t_first[q], t_last[q], s_first[q], s_last[q]
            if s1 < s0:
                continue
            depth = first[box_class[q] - 1]
            for s in range(s0, s1 + 1):
                a_x, b_x = _slab(lens_x[s], sx, inv_x, xl[q], xh[q])
                x_enter[s] = max(zl[q], a_x)
                x_leave[s] = min(zh[q], b_x)
            for t in range(t0, t1 + 1):
                a_y, b_y = _slab(lens_y[t], sy, inv_y, yl[q], yh[q])
                row = t * n_s
                # without branches: most candidates enter the box, and the loop is short
                for s in range(s0, s1 + 1):
                    za = max(a_y, x_enter[s])
                    zb = min(b_y, x_leave[s])
                    now = depth[row + s]
                    depth[row + s] = za if (zb - za) * norm > geo.min_chord and za < now else now
        _store_states(first[0], first[1], states, vu * n_ts)


# ln 2 split in two (the high part has trailing zero bits, so k ln2_hi is exact for |k| < 2^11)
_LN2_HI = 0.693147180369123816490
_LN2_LO = 1.90821492927058770002e-10
_INV_LN2 = 1.4426950408889634


@numba.njit(cache=True, nogil=True)
def _exp_into(x, out):
    """``out[i] = exp(x[i])`` in a loop the compiler vectorises (numba's ``math.exp`` is a scalar
    libm call: 4.3 ns a value here against 1.1 ns). Range reduction ``x = k ln 2 + r`` with
    |r| <= ln 2 / 2, a degree-13 Taylor polynomial in r (truncation below 1e-17 relative), and k
    added to the result's exponent bits: within 1 ulp of numpy's exp (tested). ``x`` is clamped to
    [-708, 708], where the result stays a normal float64; a transmission that small is dropped by
    the caller anyway (below float32's smallest normal)."""
    bits = out.view(np.int64)
    for n in range(x.shape[0]):
        v = min(max(x[n], -708.0), 708.0)
        k = math.floor(v * _INV_LN2 + 0.5)
        r = (v - k * _LN2_HI) - k * _LN2_LO
        p = 1.0 / 6227020800.0
        p = p * r + 1.0 / 479001600.0
        p = p * r + 1.0 / 39916800.0
        p = p * r + 1.0 / 3628800.0
        p = p * r + 1.0 / 362880.0
        p = p * r + 1.0 / 40320.0
        p = p * r + 1.0 / 5040.0
        p = p * r + 1.0 / 720.0
        p = p * r + 1.0 / 120.0
        p = p * r + 1.0 / 24.0
        p = p * r + 1.0 / 6.0
        p = p * r + 0.5
        p = p * r + 1.0
        out[n] = p * r + 1.0
        bits[n] += np.int64(k) << 52  # times 2^k
    return out


@numba.njit(cache=True, nogil=True)
def _direction_pairs(runs, log_alpha, lens_y, lens_x, sy, sx, geo, y_enter, y_leave, x_enter, x_leave, log_t,
                     pair_ray, pair_row, pair_weight, pair_log_t):
    """The (ray, voxel) pairs of one direction (slopes sy, sx), each with its entry of B.

    The runs are taken plane by plane, and within a plane line by line and cell by cell in the
    direction the rays move (lines in y reversed where sy < 0, cells in x where sx < 0): a ray's
    cells within one plane form a staircase monotone in y and x, so every ray meets its voxels in
    the order it enters them, and its transmission ``log_t`` is carried from pair to pair with no
    sort. Each pair gets its chord weight ``l / dz`` and the log transmission before the voxel; the
    caller takes the exponentials of a whole direction in one vectorised pass (:func:`_exp_into`:
    one libm call per pair was a fifth of the build). Returns how many pairs, or -1 when the
    buffers are too short (the caller grows them and asks again: arrays never reassigned in this
    loop keep it fast)."""
    run_i0, run_i1, run_row0, first_of_line, boxes = runs
    n_t = lens_y.shape[0]
    n_s = lens_x.shape[0]
    inv_dt = 1.0 / (lens_y[1] - lens_y[0]) if n_t > 1 else 1.0
    inv_ds = 1.0 / (lens_x[1] - lens_x[0]) if n_s > 1 else 1.0
    inv_x, inv_y = _inverse(sx), _inverse(sy)
    norm = math.sqrt(1.0 + sx * sx + sy * sy)
    inv_dx = 1.0 / geo.dx  # a multiplication, not a division, per pair: the cells are tested below anyway
    size = pair_ray.shape[0]
    log_t[:] = 0.0
    n_pairs = 0
    for k in range(geo.n_z):
        # the plane's and each line's part of the search, shared by the runs of the line
        zl = geo.z_lo + k * geo.dz
        zh = geo.z_lo + (k + 1) * geo.dz
        for jj in range(geo.n_y):
            j = jj if sy >= 0.0 else geo.n_y - 1 - jj
            line = k * geo.n_y + j
            first, last = first_of_line[line], first_of_line[line + 1]
            if first == last:
                continue
            yl = geo.y_lo + j * geo.dy
            yh = geo.y_lo + (j + 1) * geo.dy
            t0, t1 = _reachable_range(yl, yh, zl, zh, sy, lens_y[0], n_t, inv_dt)
            if t1 < t0:
                continue
            for t in range(t0, t1 + 1):
                y_enter[t], y_leave[t] = _slab(lens_y[t], sy, inv_y, yl, yh)
            for qq in range(last - first):
                q = first + qq if sx >= 0.0 else last - 1 - qq
                xl, xh = boxes[q, 4], boxes[q, 5]
                s0, s1 = _reachable_range(xl, xh, zl, zh, sx, lens_x[0], n_s, inv_ds)
                if s1 < s0:
                    continue
                for s in range(s0, s1 + 1):
                    a_x, b_x = _slab(lens_x[s], sx, inv_x, xl, xh)
                    x_enter[s] = max(zl, a_x)
                    x_leave[s] = min(zh, b_x)
                i0, i1 = run_i0[q], run_i1[q]
                for t in range(t0, t1 + 1):
                    a_y, b_y = y_enter[t], y_leave[t]
                    for s in range(s0, s1 + 1):
                        za = max(a_y, x_enter[s])
                        zb = min(b_y, x_leave[s])
                        if (zb - za) * norm <= geo.min_chord:
                            continue
                        r = t * n_s + s
                        if log_t[r] == -np.inf:
                            continue  # behind an opaque voxel: no light
                        # the run's cells the ray passes, each with its own slab (same edges)
                        x0 = lens_x[s]
                        if sx == 0.0:
                            ia = ib = min(max(int(math.floor((x0 - geo.x_lo) * inv_dx)), i0), i1)
                        else:
                            ia = min(max(int(math.floor((x0 + sx * za - geo.x_lo) * inv_dx)), i0), i1)
                            ib = min(max(int(math.floor((x0 + sx * zb - geo.x_lo) * inv_dx)), i0), i1)
                            if ia > ib:
                                ia, ib = ib, ia
                            # a cell the rounding of floor could leave out would hold a chord of
                            # ~1e-15 um, below the touch threshold anyway
                        if n_pairs + ib - ia + 1 > size:
                            return -1
                        for ii in range(ib - ia + 1):
                            i = ia + ii if sx >= 0.0 else ib - ii
                            if ia == ib:
                                chord = (zb - za) * norm  # the ray stays in one cell of the run
                            else:
                                c_a, c_b = _slab(x0, sx, inv_x, geo.x_lo + i * geo.dx, geo.x_lo + (i + 1) * geo.dx)
                                chord = (min(zb, c_b) - max(za, c_a)) * norm
                                if chord <= geo.min_chord:
                                    continue
                            row = run_row0[q] + (i - i0)
                            w = chord / geo.dz  # chords in float64: their error adds up along the ray
                            now = log_t[r]
                            pair_ray[n_pairs] = r
                            pair_row[n_pairs] = row
                            pair_weight[n_pairs] = w
                            pair_log_t[n_pairs] = now
                            n_pairs += 1
                            la = log_alpha[row]
                            if la != 0.0:
                                log_t[r] = now + la * w  # alpha^(l/dz); -inf for an opaque voxel
    return n_pairs


@numba.njit(cache=True, nogil=True)
def _voxel_fill(vu0, vu1, runs, log_alpha, rays, geo, counts, indices, data):
    """B's columns for the directions vu0 <= vu < vu1 (serially: threads take ranges): the entries
    of each ray into ``counts`` (all rays), row indices and values in column order into ``indices``
    and ``data`` (numpy's: its large allocations fault in huge pages, numba's in 4 KiB ones, ~5x
    the time), grown when short; returns them and how many entries were written. The pairs of one
    direction are found in one search (:func:`_direction_pairs`) into a scratch that stays in cache
    (not one the length of B), then placed column by column (a counting sort by ray, which keeps
    each ray's depth order)."""
    lens_y, lens_x, slope_y, slope_x, _, pupil = rays
    n_u = slope_y.shape[1]
    n_ts = lens_y.shape[0] * lens_x.shape[0]
    x_enter = np.empty(lens_x.shape[0])  # per lenslet column: the run's depth range inside its x slab
    x_leave = np.empty(lens_x.shape[0])
    y_enter = np.empty(lens_y.shape[0])  # per lenslet row: the line's y slab
    y_leave = np.empty(lens_y.shape[0])
    log_t = np.empty(n_ts)
    size = 4096
    pair_ray = np.empty(size, np.int32)
    pair_row = np.empty(size, np.int32)
    pair_weight = np.empty(size)  # l / dz, then the entry of B
    pair_log_t = np.empty(size)  # log transmission before the voxel
    pair_t = np.empty(size)  # its exponential (a buffer apart: aliased, the loop would not vectorise)
    start = np.empty(n_ts + 1, np.int64)
    n_out = 0
    for vu in range(vu0, vu1):
        v = vu // n_u
        u = vu % n_u
        if pupil[v, u] == 0:
            continue  # outside the NA: no light, no column of B
        while True:
            n_pairs = _direction_pairs(runs, log_alpha, lens_y, lens_x, slope_y[v, u], slope_x[v, u], geo, y_enter,
                                       y_leave, x_enter, x_leave, log_t, pair_ray, pair_row, pair_weight, pair_log_t)
            if n_pairs >= 0:
                break
            size *= 2
            pair_ray = np.empty(size, np.int32)
            pair_row = np.empty(size, np.int32)
            pair_weight = np.empty(size)
            pair_log_t = np.empty(size)
            pair_t = np.empty(size)
        _exp_into(pair_log_t[:n_pairs], pair_t[:n_pairs])
        base = vu * n_ts
        kept = 0
        for p in range(n_pairs):
            value = pair_t[p] * pair_weight[p]
            pair_weight[p] = value
            # below float32's smallest normal: an exact 0, not stored (never a denormal)
            if value >= 1.1754943508222875e-38:
                counts[base + pair_ray[p]] += 1
                kept += 1
        indices = _grow(indices, n_out + kept)
        data = _grow(data, n_out + kept)
        start[0] = n_out
        for r in range(n_ts):
            start[r + 1] = start[r] + counts[base + r]
        for p in range(n_pairs):
            if pair_weight[p] >= 1.1754943508222875e-38:
                r = pair_ray[p]
                slot = start[r]
                indices[slot] = pair_row[p]
                data[slot] = pair_weight[p]
                start[r] = slot + 1
        n_out += kept
    return indices, data, n_out


@numba.njit(cache=True, nogil=True)
def _all_of_class(labels, k0, k1, j0, j1, i0, i1, c):
    """Whether every voxel of the block [k0..k1] x [j0..j1] x [i0..i1] has class c."""
    for k in range(k0, k1 + 1):
        for j in range(j0, j1 + 1):
            for i in range(i0, i1 + 1):
                if labels[k, j, i] != c:
                    return False
    return True


@numba.njit(cache=True, nogil=True)
def _label_boxes(labels):
    """Boxes that cover every labelled voxel, each inside one class: from each voxel no box covers
    yet (C order), grown along x, then y, then z while the whole face added has its class (it may
    overlap boxes before it). (k0, k1, j0, j1, i0, i1, class) per box, inclusive."""
    n_z, n_y, n_x = labels.shape
    covered = np.zeros(labels.shape, np.uint8)
    out = np.empty((16, 7), np.int64)
    n = 0
    for k in range(n_z):
        for j in range(n_y):
            for i in range(n_x):
                c = labels[k, j, i]
                if c == 0 or covered[k, j, i]:
                    continue
                i1 = i
                while i1 + 1 < n_x and labels[k, j, i1 + 1] == c:
                    i1 += 1
                j1 = j
                while j1 + 1 < n_y and _all_of_class(labels, k, k, j1 + 1, j1 + 1, i, i1, c):
                    j1 += 1
                k1 = k
                while k1 + 1 < n_z and _all_of_class(labels, k1 + 1, k1 + 1, j, j1, i, i1, c):
                    k1 += 1
                for kk in range(k, k1 + 1):
                    for jj in range(j, j1 + 1):
                        for ii in range(i, i1 + 1):
                            covered[kk, jj, ii] = 1
                if n == out.shape[0]:
                    bigger = np.empty((2 * n, 7), np.int64)
                    # element by element: a slice assignment here cost numba 2.6 s to compile
                    for a in range(n):
                        for b in range(7):
                            bigger[a, b] = out[a, b]
                    out = bigger
                out[n, 0], out[n, 1], out[n, 2], out[n, 3], out[n, 4], out[n, 5], out[n, 6] = k, k1, j, j1, i, i1, c
                n += 1
    return out[:n]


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


def _concatenate_releasing(parts: list, dtype) -> np.ndarray:
    """``np.concatenate(parts)``, each part dropped from ``parts`` (the list is emptied) as soon as
    it is copied: the peak is the result and one part, not twice the result, and the pages a
    copied part frees are the ones the next part's copy takes (fresh pages cost up to 4 ms per MB
    on a virtual machine whose host has taken back the guest's free memory). Used for the threads'
    parts of :func:`walk_voxels`' FILL (the thin-line B); B_beam copies each direction row into
    its matrix as it comes (:mod:`~napari_vlfe.core.illumination._beam`)."""
    out = np.empty(sum(int(np.size(p)) for p in parts), dtype)
    at = 0
    for n in range(len(parts)):
        part, parts[n] = parts[n], None
        out[at:at + part.size] = part
        at += part.size
        del part
    parts.clear()
    return out


def _direction_ranges(pupil: np.ndarray, n_ranges: int, work=None) -> list[tuple[int, int]]:
    """Contiguous ranges of the flat directions (v * U + u) with about equal work (``work`` per
    direction, default 1) inside the pupil (the walked ones), at most ``n_ranges``, none empty."""
    inside = pupil.ravel() != 0
    if not inside.any():
        return []
    walked = np.cumsum(inside * (1.0 if work is None else np.ravel(work)))
    total = float(walked[-1])
    n_ranges = max(1, min(n_ranges, int(inside.sum())))
    # the range ends where the walked work passes each equal share
    ends = np.searchsorted(walked, np.linspace(0, total, n_ranges + 1)[1:-1], side="left") + 1
    bounds = np.unique(np.concatenate([[0], ends, [walked.size]]))
    return [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]


def walk_voxels(mode: int, grid: VolumeGrid, lens_y_um, lens_x_um, slope_y, slope_x, labels, *, log_alpha=None,
                pupil=None, threads: int | None = None):
    """The voxel-driven twin of :func:`walk_rays` for STATES and FILL.

    Labelled voxels are grouped into runs of one class along x (boxes). For each direction inside
    the NA and each run, the few lenslets whose ray can reach the box are tested with the same slab
    rule, edges and minimum chord as the traversal; a ray that enters a box enters the run's cells
    its x range covers, each tested with its own slab. So the (ray, voxel) pairs are those of the
    ray walk. STATES needs only the depth where a ray first enters each class: it tests boxes that
    each lie inside one class and together cover it (:func:`_label_boxes`, grown along x, y and z:
    about a third as many as the runs in a dense scene), the first entry being the minimum over the
    boxes a ray enters. FILL finds the pairs once per direction (one search, no count pass) in the
    order each ray enters its voxels (:func:`_direction_pairs`), carrying the same transmissions,
    then groups them by ray. Rows are the labelled voxels in C order (``np.flatnonzero``). The cost grows with the runs x
    directions and the pairs found, not with rays x planes. Directions are split into contiguous
    ranges over ``threads`` threads (default: numba's thread count for this thread).

    Returns
    -------
    STATES: uint8 (V*U*T*S,). FILL: B's CSC arrays ``(indptr int64 (rays + 1,), indices int32, data
    float32)``, without the entries that are exactly 0 (behind an opaque voxel, or below float32's
    smallest normal); chords and transmissions are computed in float64.
    """
    if mode not in (STATES, FILL):
        raise ValueError(f"walk_voxels computes STATES ({STATES}) or FILL ({FILL}), got mode {mode!r}")
    slope_y = np.ascontiguousarray(slope_y, dtype=np.float64)
    slope_x = np.ascontiguousarray(slope_x, dtype=np.float64)
    n_v, n_u = slope_y.shape
    rays = RayArrays(np.ascontiguousarray(lens_y_um, dtype=np.float64), np.ascontiguousarray(lens_x_um, dtype=np.float64),
                     slope_y, slope_x, _placeholder(),
                     np.ones((n_v, n_u), np.uint8) if pupil is None else np.ascontiguousarray(pupil, dtype=np.uint8))
    n_labelled = int(np.count_nonzero(labels))
    if mode == FILL and (log_alpha is None or np.size(log_alpha) < n_labelled):
        raise ValueError("log_alpha must hold a value per labelled voxel (FILL)")
    geo = grid_geometry(grid)

    def edges(k0, k1, j0, j1, i0, i1):
        # each box's [z, y, x lo/hi], from the same edge formulas as the traversal
        return np.ascontiguousarray(np.stack([geo.z_lo + k0 * geo.dz, geo.z_lo + (k1 + 1) * geo.dz,
                                              geo.y_lo + j0 * geo.dy, geo.y_lo + (j1 + 1) * geo.dy,
                                              geo.x_lo + i0 * geo.dx, geo.x_lo + (i1 + 1) * geo.dx], axis=1))

    n_ts = rays.lens_y.size * rays.lens_x.size
    n_rays = n_v * n_u * n_ts
    states = np.zeros(n_rays if mode == STATES else 1, np.uint8)
    counts = np.zeros(n_rays if mode == FILL else 1, np.int64)
    if mode == STATES:
        # the states need only where a ray first enters each class: boxes inside a class, far fewer
        # than the runs (and each met by fewer rays than the runs it covers)
        found = _label_boxes(np.ascontiguousarray(labels, dtype=np.uint8))
        boxes = edges(found[:, 0], found[:, 1], found[:, 2], found[:, 3], found[:, 4], found[:, 5])
        box_class = np.ascontiguousarray(found[:, 6], dtype=np.uint8)
    else:
        k, j, i0, i1, row0, _ = label_runs(labels)
        # runs come in C order: the first run of each line (k, j) of the volume
        first_of_line = np.searchsorted(k * labels.shape[1] + j, np.arange(labels.shape[0] * labels.shape[1] + 1))
        runs = Runs(i0, i1, row0, first_of_line.astype(np.int64), edges(k, k, j, j, i0, i1))
        log_alpha = np.ascontiguousarray(log_alpha, np.float64)
    n_threads = max(1, int(threads if threads is not None else numba.get_num_threads()))
    # a few ranges per thread, so a thread that finishes early takes another, split by their work:
    # oblique directions cross more cells per plane
    dz, dy, dx = grid.spacing_um
    work = 1.0 + dz * (np.abs(slope_y) / dy + np.abs(slope_x) / dx)
    ranges = _direction_ranges(rays.pupil, 4 * n_threads if n_threads > 1 else 1, work)

    def walk(bounds):
        if mode == STATES:
            _voxel_states(bounds[0], bounds[1], boxes, box_class, rays, geo, states)
            return None
        n_walked = int(np.count_nonzero(rays.pupil.ravel()[bounds[0]:bounds[1]]))
        # a first guess of the range's entries (each labelled voxel met by ~2 rays per direction),
        # capped: the buffers grow when it is short; pages never written are never mapped
        capacity = min(max(1024, 2 * n_labelled * n_walked), 2**24)
        indices, data, n_out = _voxel_fill(bounds[0], bounds[1], runs, log_alpha, rays, geo, counts,
                                           np.empty(capacity, np.int32), np.empty(capacity, np.float32))
        return indices[:n_out], data[:n_out]

    if len(ranges) > 1 and n_threads > 1:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(max_workers=min(n_threads, len(ranges))) as pool:
            parts = list(pool.map(walk, ranges))
    else:
        parts = [walk(bounds) for bounds in ranges]
    if mode == STATES:
        return states
    indptr = np.zeros(n_rays + 1, np.int64)
    np.cumsum(counts, out=indptr[1:])
    if len(parts) == 1:
        return indptr, parts[0][0], parts[0][1]
    index_parts = [p[0] for p in parts]
    data_parts = [p[1] for p in parts]
    parts.clear()
    return indptr, _concatenate_releasing(index_parts, np.int32), _concatenate_releasing(data_parts, np.float32)
