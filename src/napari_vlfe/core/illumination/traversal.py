"""The one ray traversal shared by the ray cast, the transport matrix B and the simulator.

A ray (v, u, t, s) visits, plane by plane from the objective into the sample, the voxel its index
tables give (:meth:`~napari_vlfe.core.optics.rays.RayBundle.index_tables`: nearest voxel, one sample
per plane). Of those voxels it *sees* the ones that have a row in ``row_of_voxel`` (E and N voxels
for the ray cast and B; every voxel for the simulator). Along the way it carries the log of the
transmission of the voxels it has crossed, so thousands of factors neither underflow to garbage nor
lose precision, and an opaque voxel (alpha = 0) stops it. What it does at each voxel it sees is
the walk's ``mode``:

``COUNT``    count the voxels (the column lengths of B);
``FILL``     write each voxel's row and the transmission up to it into B's CSC slots;
``DEPOSIT``  add the ray's intensity times that transmission to the voxel (the simulator's light;
             dark rays are skipped, which is also what makes the geometric model cheap);
``STATES``   set the ray-cast bits: hit E, hit N, N before the first E.

Rays whose direction lies outside the NA (``kx^2 + ky^2 > (NA/n)^2``, DESIGN.md) are not walked in
any mode: they carry no light.

One kernel serves all four, so the voxels B counts, the values it stores, the light the simulator
deposits and the voxels the ray cast tests can never disagree. The ray cast also has a voxel-driven
fast path for sparse labels (:mod:`~napari_vlfe.core.illumination.raycast`) that visits the same
(ray, voxel) pairs from the voxel side; a test holds the two equal.
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["COUNT", "FILL", "DEPOSIT", "STATES", "walk_rays"]

COUNT, FILL, DEPOSIT, STATES = 0, 1, 2, 3


@numba.njit(parallel=True, cache=True)
def _walk(mode, iy, ix, planes, row_of_voxel, log_alpha, row_class, intensity, pupil, n_u, n_t, n_s, n_parts,
          counts, indptr, indices, data, deposit, states):
    n_rows = iy.shape[1]
    n_cols = ix.shape[1]
    # rays are split into n_parts interleaved sets of ray rows; each part writes only its own
    # columns of B, its own states and its own deposit buffer, so parts never race
    for part in numba.prange(n_parts):
        for r in range(part, n_rows, n_parts):
            v = r // n_t
            t = r % n_t
            for c in range(n_cols):
                if pupil[v, c // n_s] == 0:
                    continue  # outside the NA: no light, no column of B, no state
                weight = 1.0
                if mode == DEPOSIT:
                    weight = intensity[r, c]
                    if weight == 0.0:
                        continue
                u = c // n_s
                s = c % n_s
                j = ((v * n_u + u) * n_t + t) * n_s + s
                slot = indptr[j] if mode == FILL else 0
                log_t = 0.0
                state = 0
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
                    if mode == FILL:
                        indices[slot] = row
                        data[slot] = math.exp(log_t)  # transmission of everything before this voxel
                    elif mode == DEPOSIT:
                        deposit[part, row] += weight * math.exp(log_t)
                    elif mode == STATES:
                        if row_class[row] == 1:
                            state |= 1
                        elif state & 1:
                            state |= 2
                        else:
                            state |= 6
                    slot += 1
                    log_t += log_alpha[row]
                if mode == COUNT:
                    counts[j] = slot
                elif mode == STATES:
                    states[r, c] = state


def walk_rays(mode: int, iy, ix, planes, row_of_voxel, log_alpha, *, n_u: int, n_t: int, n_s: int,
              row_class=None, intensity=None, counts=None, indptr=None, indices=None, data=None,
              n_rows_out: int = 0, pupil=None):
    """Walk every ray of the index tables ``iy`` (Z, V*T) and ``ix`` (Z, U*S) through ``planes``.

    Parameters
    ----------
    mode : COUNT, FILL, DEPOSIT or STATES
    row_of_voxel : int32 (Z, Y, X)
        The row of each voxel the rays see, -1 for voxels they pass without effect.
    log_alpha : float64 (rows,)
        log transmission of each row's voxel (0 transparent, -inf opaque).
    row_class : uint8 (rows,), STATES only
        1 for E, 2 for N.
    intensity : float64 (V*T, U*S), DEPOSIT only
    counts : int64 (rays,), COUNT only (written)
    indptr, indices, data : FILL only
        CSC arrays of B, written in place.
    n_rows_out : int, DEPOSIT only
        Number of rows; the deposit per row is returned.
    pupil : bool (V, U), optional
        Directions inside the NA (``RayBundle.pupil()``); the others are never walked. Default all.

    Returns
    -------
    DEPOSIT: float64 (rows,) light per row; STATES: uint8 (V*T, U*S); COUNT and FILL: None.
    """
    int_1 = np.zeros(1, np.int64)
    n_rays_rows, n_cols = iy.shape[1], ix.shape[1]
    n_parts = max(1, min(numba.get_num_threads(), n_rays_rows))
    deposit = np.zeros((n_parts if mode == DEPOSIT else 1, max(1, n_rows_out)))
    states = np.zeros((n_rays_rows, n_cols) if mode == STATES else (1, 1), np.uint8)
    _walk(mode, iy, ix, np.ascontiguousarray(planes, dtype=np.int64), row_of_voxel,
          np.ascontiguousarray(log_alpha, dtype=np.float64),
          np.zeros(1, np.uint8) if row_class is None else np.ascontiguousarray(row_class, dtype=np.uint8),
          np.zeros((1, 1)) if intensity is None else np.ascontiguousarray(intensity, dtype=np.float64),
          np.ones((n_rays_rows // n_t, n_u), np.uint8) if pupil is None else np.ascontiguousarray(pupil, dtype=np.uint8),
          n_u, n_t, n_s, n_parts, int_1 if counts is None else counts, int_1 if indptr is None else indptr,
          np.zeros(1, np.int32) if indices is None else indices, np.zeros(1) if data is None else data, deposit, states)
    if mode == DEPOSIT:
        return deposit.sum(axis=0)[:n_rows_out]
    if mode == STATES:
        return states
    return None
