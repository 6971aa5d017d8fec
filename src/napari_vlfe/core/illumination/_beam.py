"""B_beam: the transport matrix of the beam model (:mod:`~napari_vlfe.core.optics.beams`).

Column j of B_beam is the light ray j's beam delivers to the E and N voxels: the sum over its
``q x q`` sub-rays (each walked with the exact traversal of
:mod:`~napari_vlfe.core.illumination.traversal`, weight w_q, attenuated by the E and N voxels it
crossed before) of the chord weight ``l / dz`` in every cell it enters, spread in that cell's plane
by the lenslet aperture's box integrated over the voxels (``beam_kernel(dy, d, 0)`` x
``beam_kernel(dx, d, 0)``). This is, term by term, what the simulator's ``diffraction`` effect
computes for a mask (sub-rays deposited, then every plane convolved with the same box), so
``B_beam @ r`` is the simulator's light at E and N with attenuation + diffraction.

Columns are built one direction row v at a time by a serial kernel (numba, no GIL) on a pool of
``current_threads()`` threads (:mod:`napari_vlfe.core.threads`): each ray's sub-rays deposit into a scratch volume (only the
cells whose box reaches an E or N voxel), which the box then spreads onto the E and N rows, plane
by plane, so that each column's rows come out ascending. What a cell is (labelled, near one, or
neither) and where its box spreads are tabled once per build (:func:`_beam_cells`), not looked up
per column (measured 1.2x the build on the dense scene). A row's value below float32's smallest
normal is dropped, never kept as a denormal. Each direction row is written into one of a few output
buffers reused from row to row and copied into the matrix's arrays in row order, so the 573 MiB of
the dense scene's matrix are written into new memory once, not twice (parts, then their join):
1.3x the dense build here, where a first touch of memory costs 2-4 ms per MB.

Each sub-ray is traced from its own lenslet although, on a grid where p lenslets span m whole voxels
(the Fig. 2 grid: 5 lenslets, 6 voxels), a ray's trace is another lenslet's moved by whole voxels.
A kernel that traced one period's lenslets per direction (25 of 1,610) and built each column plane
by plane from that table (no per-column bucketing) was measured against this one, the two timed in
turn on one thread on the dense scene: no faster (6.1-7.2 s against 5.9-6.6 s), and no faster with
the per-cell tables packed side by side or with a plane's cells and rows kept in short lists instead
of stamped tables. Walking the table's entries alone (no deposit, no spread) took 2.1 s: the cost is
per cell entered and per row written, not in the traversal. A kernel whose sub-rays deposit as the
traversal enters each cell (a mode of its own, the cells' flat index kept as it steps, no buffer of
cells read back) was no faster either: the kernel alone on five direction rows of the dense scene,
the two run in alternate processes six times each, took 1.79-2.25 s (median 1.86) against this
one's 1.81-2.59 s (median 1.88). Timed within one process, one after the other, such variants read 0.8-0.9x of this
one: the order misleads there, so variants are timed in processes of their own.
"""

from __future__ import annotations

import math
import queue
import threading
from concurrent.futures import ThreadPoolExecutor

import numba
import numpy as np
from scipy import ndimage, sparse

from napari_vlfe.core.grid import VolumeGrid
from napari_vlfe.core.illumination.traversal import (
    STATES,
    _cell_buffers,
    _grow,
    _no_outputs,
    _no_rows,
    grid_geometry,
    trace,
    walk_voxels,
)
from napari_vlfe.core.optics.beams import beam_kernel, beam_sub_rays
from napari_vlfe.core.optics.rays import RayBundle
from napari_vlfe.core.progress import ProgressCallback, report
from napari_vlfe.core.threads import current_threads

FLOAT32_TINY = float(np.finfo(np.float32).tiny)
#: where at least this share of the middle sub-ray's rays enters a near cell, every sub-ray is walked
ALL_CANDIDATES_FRACTION = 0.9


@numba.njit(cache=True, nogil=True)
def _beam_cells(near, row_of_voxel, kernel_y, kernel_x):
    """What the columns' kernel looks up per cell, flat in C order: ``kind`` (int32: the cell's row
    where it is labelled, -1 where only its box reaches a labelled voxel, -2 where neither: one
    lookup per step of a sub-ray instead of two), and each near cell's spread onto the labelled
    voxels of its plane (CSR: ``start`` int64, then rows ascending and ``kernel_y[a] kernel_x[b]``):
    the aperture's box, its bounds and zero taps resolved once, not per column."""
    n_z, n_y, n_x = near.shape
    half_y = kernel_y.shape[0] // 2
    half_x = kernel_x.shape[0] // 2
    n_cells = n_z * n_y * n_x
    kind = np.full(n_cells, -2, np.int32)
    start = np.zeros(n_cells + 1, np.int64)
    rows = np.empty(1024, np.int32)
    weights = np.empty(1024)
    n = 0
    for k in range(n_z):
        for j in range(n_y):
            for i in range(n_x):
                flat = (k * n_y + j) * n_x + i
                if near[k, j, i]:
                    kind[flat] = max(row_of_voxel[k, j, i], -1)
                    rows = _grow(rows, n + kernel_y.shape[0] * kernel_x.shape[0])
                    weights = _grow(weights, n + kernel_y.shape[0] * kernel_x.shape[0])
                    for a in range(kernel_y.shape[0]):
                        jj = j + a - half_y
                        if 0 <= jj < n_y and kernel_y[a] != 0.0:
                            for b in range(kernel_x.shape[0]):
                                ii = i + b - half_x
                                if 0 <= ii < n_x and kernel_x[b] != 0.0 and row_of_voxel[k, jj, ii] >= 0:
                                    rows[n] = row_of_voxel[k, jj, ii]
                                    weights[n] = kernel_y[a] * kernel_x[b]
                                    n += 1
                elif row_of_voxel[k, j, i] >= 0:
                    kind[flat] = row_of_voxel[k, j, i]  # attenuates, spreads nowhere
                start[flat + 1] = n
    rows = rows[:n].copy()
    weights = weights[:n].copy()
    return kind, start, rows, weights


def _beam_scratch(n_cells: int, geo, n_q: int, n_rows: int) -> tuple:
    """One thread's scratch for :func:`_beam_columns`, kept from one direction row to the next (the
    stamps name rays, never repeated within a build): the beam's light per cell and per row with the
    ray that last wrote it, the touched cells (flat index and plane), their order by plane, each
    plane's start, and one plane's rows."""
    n_cells_max = n_q * (geo.n_z + geo.n_y + geo.n_x + 3)
    return (np.zeros(n_cells), np.full(n_cells, -1, np.int64), np.empty(n_cells_max, np.int64),
            np.empty(n_cells_max, np.int64), np.empty(n_cells_max, np.int64), np.zeros(geo.n_z + 1, np.int64),
            np.zeros(n_rows), np.full(n_rows, -1, np.int64), np.empty(n_rows, np.int64))


@numba.njit(cache=True, nogil=True)
def _beam_columns(v, first, n_out, geo, k_lo, k_hi, lens_y, lens_x, slope_y, slope_x, sub_weight, pupil, kind,
                  spread_start, spread_row, spread_weight, log_alpha, no_rows, no_outputs, candidate, scratch,
                  counts, indices, data):
    """The columns of direction row v (U x T x S rays, in mask order) from column ``first`` on:
    each column's count into ``counts`` and its row indices and values (float32) into ``indices``
    and ``data`` from ``n_out`` on, in column order, each column's rows ascending. Returns
    ``(n_out, next column)``; the next column is U x T x S when all are written, else the first that
    did not fit (the caller grows the buffers and asks again from there: numpy's allocations fault
    in huge pages, numba's in 4 KiB ones, and every entry is copied into the matrix's arrays after).

    Rows are the labelled voxels in C order and the aperture's box spreads a cell's light within
    its plane only, so the rows of plane k all come before those of plane k + 1: a column's cells
    are bucketed by plane (a counting sort), spread plane by plane (:func:`_beam_cells`' table),
    and the few rows of one plane sorted among themselves (scipy's sort of all rows afterwards
    took a fifth of the build)."""
    n_u = slope_y.shape[1]
    n_q = slope_y.shape[2]
    n_t = lens_y.shape[0]
    n_s = lens_x.shape[0]
    n_z, n_y, n_x = geo.n_z, geo.n_y, geo.n_x
    n_ts = n_t * n_s
    n_columns = n_u * n_ts
    cells = _cell_buffers(geo)
    out_k, out_y, out_x, out_len = cells
    inv_dz = 1.0 / geo.dz
    cell_value, cell_stamp, touched_cells, touched_k, by_plane, plane_start, row_value, row_stamp, plane_rows = scratch
    for column in range(first, n_columns):
        u = column // n_ts
        if pupil[v, u] == 0:
            continue  # outside the NA: an empty column
        t = (column // n_s) % n_t
        s = column % n_s
        ray = v * n_columns + column  # the stamp: unique within the build
        n_touched = 0
        for q in range(n_q):
            w_q = sub_weight[v, u, q]
            if w_q == 0.0 or candidate[q, column] == 0:
                continue  # outside the NA, or it deposits nothing the box takes to E or N
            n = trace(lens_y[t], lens_x[s], slope_y[v, u, q], slope_x[v, u, q], geo, k_lo, k_hi, cells,
                      no_rows, no_outputs)
            log_t = 0.0
            # w_q times the transmission so far over dz: recomputed only where a labelled
            # voxel changed the transmission
            scale = w_q * inv_dz
            for e in range(n):
                k = out_k[e]
                flat = (k * n_y + out_y[e]) * n_x + out_x[e]
                row = kind[flat]
                if row == -2:
                    continue  # its box reaches no E or N voxel, and it attenuates nothing
                if cell_stamp[flat] != ray:
                    cell_stamp[flat] = ray
                    cell_value[flat] = 0.0
                    touched_cells[n_touched] = flat
                    touched_k[n_touched] = k
                    n_touched += 1
                cell_value[flat] += scale * out_len[e]
                if row >= 0:
                    la = log_alpha[row]
                    if la != 0.0:
                        log_t += la * (out_len[e] * inv_dz)  # alpha^(l/dz); -inf for an opaque voxel
                        if log_t == -np.inf:
                            break  # an opaque voxel stopped the sub-ray
                        scale = w_q * inv_dz * math.exp(log_t)
        if n_touched == 0:
            continue
        # room for the column: at most its touched cells' boxes of rows
        needed = n_out
        for c in range(n_touched):
            flat = touched_cells[c]
            needed += spread_start[flat + 1] - spread_start[flat]
        if needed > indices.shape[0]:
            for c in range(n_touched):
                cell_stamp[touched_cells[c]] = -1  # asked again, the column starts afresh
            return n_out, column
        # the touched cells by plane: counts, starts, then each cell into its plane's slots
        plane_start[:] = 0
        for c in range(n_touched):
            plane_start[touched_k[c] + 1] += 1
        for k in range(n_z):
            plane_start[k + 1] += plane_start[k]
        for c in range(n_touched):
            k = touched_k[c]
            by_plane[plane_start[k]] = c
            plane_start[k] += 1
        # (each start has moved to the next plane's: plane k is [start(k - 1), start(k)))
        kept = 0
        begin = 0
        for k in range(n_z):
            stop = plane_start[k]
            n_plane = 0
            # the aperture's box in this plane, onto the E and N rows
            for p in range(begin, stop):
                flat = touched_cells[by_plane[p]]
                value = cell_value[flat]
                if value == 0.0:
                    continue
                for m0 in range(spread_start[flat], spread_start[flat + 1]):
                    row = spread_row[m0]
                    if row_stamp[row] != ray:
                        row_stamp[row] = ray
                        row_value[row] = 0.0
                        # insertion into this plane's rows, kept ascending (a few per plane)
                        m = n_plane
                        while m > 0 and plane_rows[m - 1] > row:
                            plane_rows[m] = plane_rows[m - 1]
                            m -= 1
                        plane_rows[m] = row
                        n_plane += 1
                    row_value[row] += value * spread_weight[m0]
            begin = stop
            for m in range(n_plane):
                r = plane_rows[m]
                value = row_value[r]
                if value >= 1.1754943508222875e-38:
                    indices[n_out + kept] = r
                    data[n_out + kept] = value
                    kept += 1
        n_out += kept
        counts[column] = kept
    return n_out, n_columns


def _first_capacity(n_rows: int, n_directions: int) -> int:
    """A first guess of one direction row's entries: a few per labelled voxel and ray that can see it."""
    return int(min(2**28, max(1024, 4 * n_rows * n_directions)))


#: the matrix's arrays are sized at this times the entries the rows done so far foretell
_OUTPUT_HEADROOM = 1.25


def _keeping(array: np.ndarray, n: int, size: int) -> np.ndarray:
    """A longer buffer (``size``) holding ``array[:n]``; the rest never written, so never mapped."""
    grown = np.empty(size, array.dtype)
    grown[:n] = array[:n]
    return grown


def beam_rows_near(labels: np.ndarray, kernel_y: np.ndarray, kernel_x: np.ndarray) -> np.ndarray:
    """The cells whose aperture box (in their plane) reaches an E or N voxel: labels dilated by
    the kernel's footprint, uint8 (Z, Y, X)."""
    footprint = np.zeros((1, kernel_y.size, kernel_x.size), bool)
    footprint[0] = (kernel_y[:, None] > 0) & (kernel_x[None, :] > 0)
    return ndimage.binary_dilation(labels > 0, structure=footprint).astype(np.uint8)


def _candidates(near: np.ndarray, grid: VolumeGrid, rays: RayBundle, slope_y, slope_x, weight) -> np.ndarray:
    """Which sub-rays can reach a cell of ``near``, uint8 (V, Q, U*T*S): the sub-ray enters one,
    found from the voxels' side with the traversal's own slab rule and minimum chord (cheap for
    sparse labels). The others deposit nothing where the box reaches E or N, so they are not walked.
    Every sub-ray is a candidate where at least ``ALL_CANDIDATES_FRACTION`` of the middle sub-ray's
    rays are (walking one that deposits nothing costs time, never accuracy)."""
    n_v, n_u, n_q = slope_y.shape
    out = np.zeros((n_v, n_q, n_u * rays.n_t * rays.n_s), np.uint8)
    pupil = rays.pupil()
    labels = near.astype(np.uint8)
    # the middle sub-ray first: where nearly every one of its rays enters a near cell (dense labels)
    # the others would be walked almost all, and finding which costs more than walking them all
    # (the dense scene: 97 % of the sub-rays kept, found in 0.3 s at q = 3 and 1.7 s at q = 8)
    middle = n_q // 2
    walked = pupil & (weight[:, :, middle] > 0)
    if n_q > 1 and walked.any():
        states = walk_voxels(STATES, grid, rays.lenslet_y_um(), rays.lenslet_x_um(), slope_y[:, :, middle],
                             slope_x[:, :, middle], labels, pupil=walked)
        n_hits = np.count_nonzero(states)
        if n_hits >= ALL_CANDIDATES_FRACTION * np.count_nonzero(walked) * rays.n_t * rays.n_s:
            out[:] = 1
            return out
    for q in range(n_q):
        walked = pupil & (weight[:, :, q] > 0)
        if walked.any():
            states = walk_voxels(STATES, grid, rays.lenslet_y_um(), rays.lenslet_x_um(), slope_y[:, :, q],
                                 slope_x[:, :, q], labels, pupil=walked)
            out[:, q] = (states != 0).reshape(n_v, -1)
    return out


def beam_matrix(labels: np.ndarray, grid: VolumeGrid, rays: RayBundle, row_of_voxel: np.ndarray,
                log_alpha: np.ndarray, planes: tuple[int, int], directions_per_pixel: int,
                progress: ProgressCallback = None) -> sparse.csc_matrix:
    """B_beam (rows: the labelled voxels in C order, columns: every ray) for checked labels."""
    slope_y, slope_x, weight = beam_sub_rays(rays, directions_per_pixel)
    _, dy, dx = grid.spacing_um
    box = rays.lenslet_spacing_um
    kernel_y, kernel_x = beam_kernel(dy, box, 0.0), beam_kernel(dx, box, 0.0)
    near = beam_rows_near(labels, kernel_y, kernel_x)
    candidate = _candidates(near, grid, rays, slope_y, slope_x, weight)
    n_rows = log_alpha.size
    n_v = rays.n_directions
    n_cols = rays.n_rays
    k_lo, k_hi = planes
    lens_y, lens_x = (np.ascontiguousarray(a, np.float64) for a in (rays.lenslet_y_um(), rays.lenslet_x_um()))
    pupil = rays.pupil().astype(np.uint8)
    kind, spread_start, spread_row, spread_weight = _beam_cells(near, row_of_voxel, kernel_y, kernel_x)
    args = (grid_geometry(grid), int(k_lo), int(k_hi), lens_y, lens_x, np.ascontiguousarray(slope_y),
            np.ascontiguousarray(slope_x), np.ascontiguousarray(weight), pupil, kind, spread_start, spread_row,
            spread_weight, np.ascontiguousarray(log_alpha, np.float64),
            # what the traversal's other modes would read and write: unused when it only lists cells
            _no_rows(), _no_outputs())
    capacity = _first_capacity(n_rows, rays.n_directions)
    counts = np.zeros(n_cols, np.int64)
    block = n_cols // n_v
    n_q = slope_y.shape[2]
    local = threading.local()

    workers = max(1, min(current_threads(), n_v))
    # each direction row is written into an output buffer that an earlier row used (memory touched
    # once stays mapped: a first touch costs 2-4 ms per MB on this VM), then copied into the matrix's
    # own arrays in row order and handed back; a new one only when none is free (never waiting: a
    # row could wait for buffers held by the rows done ahead of it, which are copied only after it,
    # or, after a cancel, for buffers never handed back)
    outputs: queue.SimpleQueue = queue.SimpleQueue()

    def columns_of(v):
        scratch = getattr(local, "scratch", None)
        if scratch is None:
            scratch = local.scratch = _beam_scratch(kind.size, args[0], n_q, n_rows)
        try:
            indices, data = outputs.get_nowait()
        except queue.Empty:
            indices, data = np.empty(capacity, np.int32), np.empty(capacity, np.float32)
        n_out, column = 0, 0
        while True:
            n_out, column = _beam_columns(v, column, n_out, *args, candidate[v], scratch,
                                          counts[v * block:(v + 1) * block], indices, data)
            if column == block:
                return indices, data, n_out
            # grown by numpy, keeping what is written: doubled (and by at least one column's distinct
            # rows) until the column that stopped fits
            size = max(2 * indices.size, n_out + n_rows)
            indices, data = _keeping(indices, n_out, size), _keeping(data, n_out, size)

    # the matrix's arrays: sized from the rows done so far (their entries per lit ray) with headroom,
    # grown when short; pages never written are never mapped, so the surplus costs address space only
    lit = rays.pupil().sum(axis=1) * (rays.n_t * rays.n_s)  # lit rays per direction row
    indices, data = np.empty(0, np.int32), np.empty(0, np.float32)
    n_total = 0
    report(progress, 0, n_v, "beam transport B_beam")
    if k_hi >= k_lo and n_rows:
        with ThreadPoolExecutor(max_workers=workers) as pool:
            for v, (part_indices, part_data, n_out) in enumerate(pool.map(columns_of, range(n_v))):
                if n_total + n_out > indices.size:
                    per_ray = (n_total + n_out) / max(1, int(lit[:v + 1].sum()))
                    size = max(2 * indices.size, int(_OUTPUT_HEADROOM * per_ray * lit.sum()), n_total + n_out)
                    indices, data = _keeping(indices, n_total, size), _keeping(data, n_total, size)
                indices[n_total:n_total + n_out] = part_indices[:n_out]
                data[n_total:n_total + n_out] = part_data[:n_out]
                n_total += n_out
                outputs.put((part_indices, part_data))
                report(progress, v + 1, n_v, "beam transport B_beam")
    indices, data = indices[:n_total], data[:n_total]
    indptr = np.zeros(n_cols + 1, np.int64)
    np.cumsum(counts, out=indptr[1:])
    indptr = indptr.astype(np.int32) if indptr[-1] < 2**31 else indptr
    matrix = sparse.csc_matrix((data, indices, indptr), shape=(n_rows, n_cols), copy=False)
    matrix.has_sorted_indices = True  # each column's rows ascending, no row twice (the kernel's order)
    return matrix
