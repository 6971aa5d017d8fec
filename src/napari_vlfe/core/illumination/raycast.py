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

import numpy as np

from napari_vlfe.core.grid import VolumeGrid, check_allocation
from napari_vlfe.core.illumination.traversal import STATES, walk_rays, walk_voxels
from napari_vlfe.core.labels import LABEL_E, check_labels
from napari_vlfe.core.optics.rays import RayBundle
from napari_vlfe.core.progress import ProgressCallback, report

__all__ = ["STRATEGIES", "ray_states", "raycast_mask", "raycast_masks"]

#: the paper's ray casts: every ray through E; and through no N; and no N before its first E
STRATEGIES = ("S1", "S2", "S3")
HIT_E, HIT_N, N_BEFORE_E = 1, 2, 4


def cost_estimates(labels, grid: VolumeGrid, rays: RayBundle, planes) -> tuple[float, float]:
    """Rough work of the voxel-driven path (runs of labelled voxels x directions x candidate
    lenslets) and of the ray-driven walk (rays x cells entered), to pick the cheaper; both give the
    same (ray, voxel) pairs."""
    dz, dy, dx = grid.spacing_um
    d = rays.lenslet_spacing_um
    slope_y, slope_x = rays.slopes()
    pupil = rays.pupil()
    ay, ax = np.abs(slope_y[pupil]), np.abs(slope_x[pupil])
    flat = labels.reshape(-1, labels.shape[-1])
    n_labelled = np.count_nonzero(flat)
    n_runs = np.count_nonzero(flat[:, 0]) + np.count_nonzero((flat[:, 1:] != 0) & (flat[:, 1:] != flat[:, :-1]))
    run_um = dx * n_labelled / max(n_runs, 1)
    candidates = float(np.sum(((run_um + dz * ax) / d + 1) * ((dy + dz * ay) / d + 1)))
    voxel_work = n_runs * candidates
    n_planes = planes[1] - planes[0] + 1
    steps = n_planes * float((1.0 + dz * (ay / dy + ax / dx)).mean()) if ay.size else 0.0
    ray_work = rays.n_rays_in_pupil * steps * 2.0  # a step costs about twice a slab test
    return voxel_work, ray_work


def _ray_states_flat(labels, grid: VolumeGrid, rays: RayBundle, path: str = "auto") -> np.ndarray:
    """States of every ray, flat in (V, U, T, S) order (uint8). ``path``: "voxel", "ray" or "auto"."""
    occupied = np.flatnonzero(labels.any(axis=(1, 2)))
    if occupied.size == 0:
        return np.zeros(rays.n_rays, np.uint8)
    planes = (int(occupied[0]), int(occupied[-1]))
    slope_y, slope_x = rays.slopes()
    if path == "auto":
        voxel_work, ray_work = cost_estimates(labels, grid, rays, planes)
        path = "voxel" if voxel_work <= ray_work else "ray"
    if path == "voxel":
        return walk_voxels(STATES, grid, rays.lenslet_y_um(), rays.lenslet_x_um(), slope_y, slope_x, labels,
                           pupil=rays.pupil())
    if path != "ray":
        raise ValueError(f"path must be 'auto', 'voxel' or 'ray', got {path!r}")
    voxel_index = np.flatnonzero(labels.ravel())
    row_of_voxel = np.full(labels.shape, -1, dtype=np.int32)
    row_of_voxel.ravel()[voxel_index] = np.arange(voxel_index.size, dtype=np.int32)
    return walk_rays(STATES, grid, rays.lenslet_y_um(), rays.lenslet_x_um(), slope_y, slope_x, row_of_voxel,
                     np.zeros(voxel_index.size), planes=planes, row_class=labels.ravel()[voxel_index],
                     pupil=rays.pupil())


def ray_states(labels, grid: VolumeGrid, rays: RayBundle, progress: ProgressCallback = None, *,
               path: str = "auto") -> np.ndarray:
    """The 3-bit state of every ray, uint8 (V, U, T, S): bit 0 hit E, bit 1 hit N, bit 2 N before the first E.

    Notes
    -----
    A ray "passes through" a voxel when it enters it (chord longer than
    :data:`~.traversal.MIN_CHORD` of a spacing): the exact traversal of
    :mod:`~napari_vlfe.core.illumination.traversal`, shared with B and the simulator. Two paths
    give the same states: the ray-driven walk (every ray through the labelled planes; cost grows
    with rays x planes) and a voxel-driven one (each labelled voxel against the few rays per
    direction that can reach it; cost grows with the number of E and N voxels). ``path="auto"``
    picks the cheaper from an estimate of both.
    """
    labels = check_labels(labels, grid)
    report(progress, 0, 1, "ray cast: S1/S2/S3")
    states = _ray_states_flat(labels, grid, rays, path)
    report(progress, 1, 1, "ray cast: S1/S2/S3")
    return states.reshape(rays.shape)


def check_overlap(grid: VolumeGrid, rays: RayBundle) -> None:
    """Raise if no ray crosses any voxel of the grid: the light field's optics do not match the volume."""
    (dz, dy, dx), (z0, y0, x0) = grid.spacing_um, grid.origin_um
    n_z, n_y, n_x = grid.shape
    z_a, z_b = z0 - dz / 2, z0 + (n_z - 0.5) * dz
    slope_y, slope_x = rays.slopes()
    pupil = rays.pupil()
    sy, sx = slope_y[pupil], slope_x[pupil]
    # lateral reach of the whole bundle over the grid's depth: lenslets plus the most oblique shifts
    def reach(lens, slopes, lo, hi):
        low = lens.min() + min(0.0, (slopes * z_a).min(), (slopes * z_b).min())
        high = lens.max() + max(0.0, (slopes * z_a).max(), (slopes * z_b).max())
        return high >= lo and low <= hi

    inside = sy.size > 0 and reach(rays.lenslet_y_um(), sy, y0 - dy / 2, y0 + (n_y - 0.5) * dy) and reach(
        rays.lenslet_x_um(), sx, x0 - dx / 2, x0 + (n_x - 0.5) * dx)
    if not inside:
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

    References
    ----------
    .. [1] D. C. Schedl and O. Bimber, "Volumetric Light-Field Excitation", Sci. Rep. 6, 29193 (2016), Masked Light-Field Illumination (S1, S2, S3).

    Examples
    --------
    S2 keeps the rays of S1 that miss N; here N shadows part of E, so S2 lights fewer rays than S1:

    >>> import numpy as np
    >>> from napari_vlfe.core import shadowed_target
    >>> labels, grid, rays = shadowed_target()  # E deep in the sample, N in front of it
    >>> masks = raycast_masks(labels, grid, rays)
    >>> bool(0 < masks["S2"].sum() < masks["S1"].sum()), bool(np.all(masks["S2"] <= masks["S1"]))
    (True, True)
    """
    labels = check_labels(labels, grid)
    check_allocation(5.0 * rays.n_rays, f"ray-casting {rays.n_rays:,} rays")  # states and float32 masks
    for strategy in strategies:
        if strategy not in STRATEGIES:
            raise ValueError(f"strategy must be one of {STRATEGIES}, got {strategy!r}")
    if not np.any(labels == LABEL_E):
        warnings.warn("no E (excite) voxels in the labels: the masks are all dark", stacklevel=2)
    check_overlap(grid, rays)
    report(progress, 0, 1, "ray cast: S1/S2/S3")
    states = _ray_states_flat(labels, grid, rays).reshape(rays.shape)
    report(progress, 1, 1, "ray cast: S1/S2/S3")
    if np.any(labels == LABEL_E) and not np.any(states & HIT_E):
        warnings.warn("no ray reaches any E voxel: the masks are all dark", stacklevel=2)
    return {s: _mask_from_states(states, s) for s in strategies}


def raycast_mask(labels, grid: VolumeGrid, rays: RayBundle, strategy: str = "S2",
                 progress: ProgressCallback = None) -> np.ndarray:
    """The binary mask of one strategy; see :func:`raycast_masks`."""
    return raycast_masks(labels, grid, rays, (strategy,), progress)[strategy]
