"""Ray-cast illumination masks S1, S2, S3 (paper: Masked Light-Field Illumination).

Every ray of the light field is followed through a labelled volume (0 = O ignore, 1 = E excite,
2 = N do not excite), from the objective (z index 0) into the sample:

* **S1** lights every ray that passes through E;
* **S2** lights those of them that pass through no N;
* **S3** lights those that pass through no N *before* their first E.

One pass computes all three from a 3-bit state per ray (hit E, hit N, N before the first E).
"""

from __future__ import annotations

import warnings

import numba
import numpy as np

from napari_vlfe.core.grid import VolumeGrid, check_allocation
from napari_vlfe.core.illumination.traversal import STATES, walk_rays
from napari_vlfe.core.optics.rays import RayBundle
from napari_vlfe.core.progress import ProgressCallback, report

__all__ = ["LABEL_O", "LABEL_E", "LABEL_N", "STRATEGIES", "check_labels", "ray_states", "raycast_mask", "raycast_masks"]

LABEL_O, LABEL_E, LABEL_N = 0, 1, 2
STRATEGIES = ("S1", "S2", "S3")
HIT_E, HIT_N, N_BEFORE_E = 1, 2, 4


def check_labels(labels, grid: VolumeGrid) -> np.ndarray:
    """Validate a label volume against its grid; returns it as a C-contiguous uint8 array."""
    labels = np.asarray(labels)
    if labels.shape != grid.shape:
        raise ValueError(f"labels have shape {labels.shape}; expected the volume grid's shape {grid.shape}")
    if not (np.issubdtype(labels.dtype, np.integer) or labels.dtype == bool):
        raise ValueError(f"labels must be integers 0 (O), 1 (E), 2 (N); got dtype {labels.dtype}")
    if labels.size and (labels.min() < 0 or labels.max() > 2):
        bad = np.unique(labels[(labels < 0) | (labels > 2)])[:5]
        raise ValueError(f"labels must be 0 (O), 1 (E) or 2 (N); found {bad.tolist()}")
    return np.ascontiguousarray(labels, dtype=np.uint8)


@numba.njit(parallel=True, cache=True)
def _states_kernel(iy, inverse_x, row_start, label_x, label_value, n_u, n_s):
    """For every ray row r = (v, t) and plane k, visit only the labelled voxels of voxel row
    (k, iy[k, r]) and, through ``inverse_x[k, x, u]`` (the s whose ray (u, s) samples column x in
    plane k, or -1), the rays that see them. Planes run in order, so "N before the first E" holds."""
    n_z = iy.shape[0]
    n_rows = iy.shape[1]
    n_y = row_start.shape[0] // n_z
    states = np.zeros((n_rows, n_u * n_s), dtype=np.uint8)
    for r in numba.prange(n_rows):
        out = states[r]
        for k in range(n_z):
            y = iy[k, r]
            if y < 0:
                continue
            begin = row_start[k * n_y + y]
            end = row_start[k * n_y + y + 1]
            if begin == end:
                continue
            for q in range(begin, end):
                inv = inverse_x[k, label_x[q]]
                is_e = label_value[q] == 1
                for u in range(n_u):
                    s = inv[u]
                    if s < 0:
                        continue
                    c = u * n_s + s
                    if is_e:
                        out[c] |= 1
                    elif out[c] & 1:
                        out[c] |= 2
                    else:
                        out[c] |= 6
    return states


def _inverse_x(ix: np.ndarray, n_u: int, n_s: int, n_x: int) -> np.ndarray:
    """``inverse[k, x, u]``: the lenslet s whose ray of direction u samples column x in plane k.

    Illumination lenslets are at least as wide as the volume's voxels in every use here, so each
    (k, u, x) is sampled by at most one s; where several would be (a coarse voxel grid), the
    forward tables are used instead (see :func:`ray_states`)."""
    n_z = ix.shape[0]
    inverse = np.full((n_z, n_x, n_u), -1, dtype=np.int32)
    cols = ix.reshape(n_z, n_u, n_s)
    kk, uu, ss = np.nonzero(cols >= 0)
    inverse[kk, cols[kk, uu, ss], uu] = ss
    return inverse


def _one_ray_per_column(ix: np.ndarray, n_u: int, n_s: int) -> bool:
    cols = ix.reshape(ix.shape[0], n_u, n_s)
    sorted_cols = np.sort(np.where(cols >= 0, cols, -1 - np.arange(n_s)), axis=2)
    return bool(np.all(np.diff(sorted_cols, axis=2) != 0))


def _ray_states_2d(labels, grid: VolumeGrid, rays: RayBundle, tables=None) -> np.ndarray:
    """States in the (V*T, U*S) layout of the kernels; ``tables``: ``rays.index_tables(grid)`` if
    the caller has them already."""
    iy, ix = rays.index_tables(grid) if tables is None else tables
    n_u, n_s = rays.n_directions, rays.n_s
    if _one_ray_per_column(ix, n_u, n_s):
        # sparse path: per voxel row, the list of its labelled voxels (CSR over rows (k, y))
        flat = labels.reshape(-1, labels.shape[2])
        kz, xs = np.nonzero(flat)
        row_start = np.zeros(flat.shape[0] + 1, dtype=np.int64)
        np.cumsum(np.bincount(kz, minlength=flat.shape[0]), out=row_start[1:])
        states = _states_kernel(iy, _inverse_x(ix, n_u, n_s, labels.shape[2]), row_start, xs.astype(np.int32),
                                flat[kz, xs], n_u, n_s)
        # rays outside the NA carry no light: the walk skips them, the voxel-driven path clears them
        states *= rays.from_lightfield_layout(np.broadcast_to(rays.pupil()[:, :, None, None], rays.shape)).astype(np.uint8)
        return states
    # the shared ray-driven traversal, every ray through every labelled plane
    voxel_index = np.flatnonzero(labels.ravel())
    row_of_voxel = np.full(labels.shape, -1, dtype=np.int32)
    row_of_voxel.ravel()[voxel_index] = np.arange(voxel_index.size, dtype=np.int32)
    planes = np.flatnonzero(labels.any(axis=(1, 2)))
    return walk_rays(STATES, iy, ix, planes, row_of_voxel, np.zeros(voxel_index.size), n_u=n_u, n_t=rays.n_t,
                     n_s=n_s, row_class=labels.ravel()[voxel_index], pupil=rays.pupil())


def ray_states(labels, grid: VolumeGrid, rays: RayBundle, progress: ProgressCallback = None) -> np.ndarray:
    """The 3-bit state of every ray, uint8 (V, U, T, S): bit 0 hit E, bit 1 hit N, bit 2 N before the first E.

    Notes
    -----
    Sampling: one nearest-voxel lookup per grid plane (step dz / cos(theta) along the ray), the same
    sampling as the transport matrix B (:func:`~.transport.transport_matrix`). The work visits only
    labelled voxels: for each voxel row crossed by a ray row (v, t), its labelled voxels are mapped
    back to the rays (u, s) that sample them, so the cost grows with the number of E and N voxels,
    not with rays x planes. Where voxels are wider than lenslets (several rays per voxel column), a
    dense kernel over every ray and labelled plane gives the same states.
    """
    labels = check_labels(labels, grid)
    report(progress, 0, 1, "ray cast: S1/S2/S3")
    states = _ray_states_2d(labels, grid, rays)
    report(progress, 1, 1, "ray cast: S1/S2/S3")
    return np.ascontiguousarray(rays.to_lightfield_layout(states))


def check_overlap(grid: VolumeGrid, rays: RayBundle, tables=None) -> None:
    """Raise if no ray crosses any voxel of the grid: the light field's optics do not match the volume."""
    iy, ix = rays.index_tables(grid) if tables is None else tables
    if not np.any((iy >= 0).any(axis=1) & (ix >= 0).any(axis=1)):
        raise ValueError(
            "no ray of this light field crosses the volume grid: its optics (field of view, depth) do not match "
            f"the volume (origin {grid.origin_um} um, shape {grid.shape})"
        )


def _mask_from_states(states: np.ndarray, strategy: str) -> np.ndarray:
    # S1: E hit; S2: E hit, no N; S3: E hit, no N before it. The bits make each one comparison.
    if strategy == "S1":
        lit = (states & HIT_E) == HIT_E
    elif strategy == "S2":
        lit = (states & (HIT_E | HIT_N)) == HIT_E
    elif strategy == "S3":
        lit = (states & (HIT_E | N_BEFORE_E)) == HIT_E
    else:
        raise ValueError(f"strategy must be one of {STRATEGIES}, got {strategy!r}")
    return lit.astype(np.float32)


def raycast_masks(labels, grid: VolumeGrid, rays: RayBundle, strategies=STRATEGIES,
                  progress: ProgressCallback = None) -> dict[str, np.ndarray]:
    """Binary masks (float32 (V, U, T, S) in {0, 1}) of several strategies from one ray-cast pass.

    An empty E set gives all-dark masks and a warning; rays that hit nothing stay dark, and so do
    rays whose direction lies outside the NA (they carry no light).
    """
    labels = check_labels(labels, grid)
    check_allocation(5.0 * rays.n_rays, f"ray-casting {rays.n_rays:,} rays")  # states and float32 masks
    for strategy in strategies:
        if strategy not in STRATEGIES:
            raise ValueError(f"strategy must be one of {STRATEGIES}, got {strategy!r}")
    if not np.any(labels == LABEL_E):
        warnings.warn("no E (excite) voxels in the labels: the masks are all dark", stacklevel=2)
    tables = rays.index_tables(grid)  # once, for the overlap check and the cast
    check_overlap(grid, rays, tables)
    report(progress, 0, 1, "ray cast: S1/S2/S3")
    states = _ray_states_2d(labels, grid, rays, tables)
    report(progress, 1, 1, "ray cast: S1/S2/S3")
    if np.any(labels == LABEL_E) and not np.any(states & HIT_E):
        warnings.warn("no ray reaches any E voxel: the masks are all dark", stacklevel=2)
    return {s: np.ascontiguousarray(rays.to_lightfield_layout(_mask_from_states(states, s))) for s in strategies}


def raycast_mask(labels, grid: VolumeGrid, rays: RayBundle, strategy: str = "S2",
                 progress: ProgressCallback = None) -> np.ndarray:
    """The binary mask of one strategy; see :func:`raycast_masks`."""
    return raycast_masks(labels, grid, rays, (strategy,), progress)[strategy]
