"""Synthetic-aperture refocusing: a focal stack from a 4D light field (paper Fig. 2, step 2).

The plane at depth z collects every ray where it crosses z: each perspective view (v, u) shifted by
``z (slope_y, slope_x)[v, u]`` (the 2D sine condition) and interpolated bilinearly, summed, and
normalised by the number of rays that reach each output pixel so that borders are not darkened.
"""

from __future__ import annotations

import numba
import numpy as np

from napari_vlfe.core.grid import Volume
from napari_vlfe.core.imaging._projector import back_project_planes, padded_views
from napari_vlfe.core.imaging.lightfield import LightField
from napari_vlfe.core.progress import ProgressCallback, report
from napari_vlfe.core.threads import one_thread_per_task

__all__ = ["focal_stack", "focal_stack_dask"]


def check_depths(lightfield: LightField, depths_um, allow_outside_range: bool = False) -> np.ndarray:
    """Validate refocus depths: finite, increasing, evenly spaced and within the focusable range F."""
    if depths_um is None:
        return lightfield.side.default_depths_um()
    depths = np.atleast_1d(np.asarray(depths_um, dtype=np.float64))
    if depths.ndim != 1 or depths.size == 0 or not np.all(np.isfinite(depths)):
        raise ValueError("depths_um must be a non-empty 1D sequence of finite depths in um")
    if depths.size > 1 and np.any(np.diff(depths) <= 0):
        raise ValueError("depths_um must increase strictly (z grows into the sample)")
    half = 0.5 * lightfield.side.focusable_range_um()
    if not allow_outside_range and np.any(np.abs(depths) > half * (1 + 1e-9)):
        worst = depths[np.argmax(np.abs(depths))]
        raise ValueError(
            f"depth {worst:g} um is outside the focusable range +/-{half:.3f} um (F = {2 * half:.3f} um) of this "
            "light field; pass allow_outside_range=True to refocus there anyway"
        )
    return depths


def normalised_by_ray_count(plane: np.ndarray, count: np.ndarray, aperture: np.ndarray) -> np.ndarray:
    """Divide a back-projected plane (Y, X) by the number of rays inside the NA landing on each
    pixel, so borders are not dark; pixels (almost) no ray reaches are 0, not a division by ~0."""
    valid = count > 1e-6 * max(float(np.sum(aperture)), 1.0)
    return np.where(valid, plane / np.where(valid, count, 1.0), 0.0)


@one_thread_per_task
def _refocus_block(data, aperture, slope_y, slope_x, d, z_values, y_axis, x_axis) -> np.ndarray:
    """Refocused planes for the given depths on the (y_axis, x_axis) tile; float32 (nz, ny, nx)."""
    planes, counts = back_project_planes(data, aperture, slope_y, slope_x, d, z_values, y_axis, x_axis)
    return normalised_by_ray_count(planes, counts, aperture).astype(np.float32)


# view samples gathered per kernel call of focal_stack (progress and cancel come between calls)
BATCH_TAPS = 2 * 10**8


def _prepare(lightfield: LightField):
    """The light field's samples (float32, checked finite) and slopes. Views outside the pupil need
    no zeroing: the projector reads only the views inside it."""
    data = np.asarray(lightfield.data, dtype=np.float32)
    if not np.all(np.isfinite(data)):
        raise ValueError("light field contains NaN or inf samples; expected finite values")
    slope_y, slope_x = lightfield.slopes()
    return data, slope_y, slope_x


def focal_stack(
    lightfield: LightField,
    depths_um=None,
    *,
    supersample: int = 1,
    allow_outside_range: bool = False,
    chunks: tuple[int, int, int] | None = None,
    client=None,
    progress: ProgressCallback = None,
) -> Volume:
    """Refocus a light field to a focal stack.

    Parameters
    ----------
    lightfield : LightField
    depths_um : sequence of float, optional
        Plane depths in um, evenly spaced and increasing; default spacing S over the focusable
        range F of the imaging side (:meth:`OpticalSide.default_depths_um`).
    supersample : int
        Output pixels per lenslet along x and y (1: the lenslet grid, spacing m/M).
    allow_outside_range : bool
        Refocus beyond F/2 without raising.
    chunks : (nz, ny, nx), optional
        Compute with dask in blocks of this size (see :func:`focal_stack_dask`).
    client : dask.distributed.Client, optional
        Run the chunked graph on this cluster (implies ``chunks``, default one block per plane).
    progress : callable, optional
        ``progress(done, total, message)``; raise :class:`~.progress.Cancelled` in it to stop.

    Returns
    -------
    Volume
        float32 (Z, Y, X) on a :class:`VolumeGrid` in um.

    Notes
    -----
    Ray (v, u, t, s) crosses depth z at ``x = (s - (S-1)/2) d + z slope_x[v, u]`` and
    ``y = (t - (T-1)/2) d + z slope_y[v, u]`` with ``slope = k / sqrt(1 - kx^2 - ky^2)`` (DESIGN.md),
    so plane z is ``I_z(y, x) = sum_{v,u,t,s} w_y w_x a_vu L[v,u,t,s] / sum w_y w_x a_vu`` with
    lenslet-wide linear-hat weights w and the pupil mask a: the synthetic-aperture rendering of Levoy
    et al. (2006) used in the paper's Fig. 2, step 2. Each view is shifted by z times its slope and
    interpolated bilinearly: O(V U Y X) operations per plane.

    References
    ----------
    .. [1] M. Levoy et al., "Light field microscopy", ACM Trans. Graph. 25, 924-934 (2006).
    .. [2] R. Ng et al., "Light field photography with a hand-held plenoptic camera", Stanford CSTR 2005-02.

    Examples
    --------
    A sphere at z = 0 is in focus on the plane z = 0 only:

    >>> from napari_vlfe.core import paper_60x_setup, synthetic_microsphere_sample
    >>> sample = synthetic_microsphere_sample(paper_60x_setup().imaging, (16, 16), seed=None)
    >>> stack = focal_stack(sample.lightfield, [-10.0, 0.0, 10.0])
    >>> peaks = stack.data.max(axis=(1, 2))
    >>> bool(peaks[1] > 3 * max(peaks[0], peaks[2]))
    True
    """
    depths = check_depths(lightfield, depths_um, allow_outside_range)
    grid = lightfield.lateral_grid(depths, supersample)
    if chunks is not None or client is not None:
        stack = focal_stack_dask(lightfield, depths, supersample=supersample, allow_outside_range=True,
                                 chunks=chunks or (1, grid.shape[1], grid.shape[2]))
        if client is not None:
            data = client.compute(stack.data).result()
        else:
            data = _compute_with_progress(stack.data, progress, "refocus")
        return Volume(np.asarray(data), grid, kind="focal stack")
    data, slope_y, slope_x = _prepare(lightfield)
    out = np.empty(grid.shape, dtype=np.float32)
    d = lightfield.lenslet_spacing_um
    # the views inside the pupil, zero-bordered (the others carry no light and are not read)
    padded = padded_views(data, lightfield.aperture)
    # planes in batches of about BATCH_TAPS view samples (a tenth of a second or so): progress, and
    # a chance to cancel, between batches; fewer, larger calls keep the kernel's threads busy
    per_plane = max(1, padded.shape[0] * grid.shape[1] * grid.shape[2])
    batch = max(numba.get_num_threads(), BATCH_TAPS // per_plane)
    batch = max(1, min(batch, depths.size))
    for k0 in range(0, depths.size, batch):
        k1 = min(depths.size, k0 + batch)
        report(progress, k0, depths.size, f"refocus: planes {k0 + 1}-{k1} of {depths.size}")
        planes, counts = back_project_planes(data, lightfield.aperture, slope_y, slope_x, d, depths[k0:k1],
                                             grid.y_um, grid.x_um, padded=padded)
        out[k0:k1] = normalised_by_ray_count(planes, counts, lightfield.aperture)
    report(progress, depths.size, depths.size, "refocus: done")
    return Volume(out, grid, kind="focal stack")


def focal_stack_dask(
    lightfield: LightField,
    depths_um=None,
    *,
    supersample: int = 1,
    allow_outside_range: bool = False,
    chunks: tuple[int, int, int] = (1, 256, 256),
    client=None,
    progress: ProgressCallback = None,
) -> Volume:
    """The chunked twin of :func:`focal_stack`, with its keywords: a Volume whose data is a dask array
    of planes x tiles (lazy; persisted on ``client``'s workers when one is given).

    The light field enters the graph once (one key), so a distributed scheduler ships it to each
    worker once; every block refocuses its planes on its lateral tile only. ``progress`` is told
    when the graph is built (and, with ``client``, computed); the blocks run when the array is.
    """
    import dask
    import dask.array as da

    depths = check_depths(lightfield, depths_um, allow_outside_range)
    grid = lightfield.lateral_grid(depths, supersample)
    if len(chunks) != 3 or any(int(c) < 1 for c in chunks):
        raise ValueError(f"chunks must be three positive block sizes (nz, ny, nx), got {chunks!r}")
    data, slope_y, slope_x = _prepare(lightfield)
    shared = dask.delayed(data, pure=True)
    d = lightfield.lenslet_spacing_um
    z_axis, y_axis, x_axis = grid.z_um, grid.y_um, grid.x_um
    block = dask.delayed(_refocus_block, pure=True)
    rows = []
    for z0 in range(0, grid.shape[0], int(chunks[0])):
        zs = z_axis[z0:z0 + int(chunks[0])]
        plane_row = []
        for y0 in range(0, grid.shape[1], int(chunks[1])):
            ys = y_axis[y0:y0 + int(chunks[1])]
            tile_row = []
            for x0 in range(0, grid.shape[2], int(chunks[2])):
                xs = x_axis[x0:x0 + int(chunks[2])]
                value = block(shared, lightfield.aperture, slope_y, slope_x, d, zs, ys, xs)
                tile_row.append(da.from_delayed(value, shape=(zs.size, ys.size, xs.size), dtype=np.float32))
            plane_row.append(tile_row)
        rows.append(plane_row)
    report(progress, 0, 1, "refocus: graph built")
    stack = da.block(rows)
    if client is not None:
        from napari_vlfe.core.cluster import persist_and_wait

        stack = persist_and_wait(stack, client)
    report(progress, 1, 1, "refocus: done")
    return Volume(stack, grid, kind="focal stack")


def _compute_with_progress(array, progress: ProgressCallback, step: str):
    """Compute a dask array on the local scheduler, reporting finished tasks to ``progress``."""
    if progress is None:
        return array.compute()
    from dask.callbacks import Callback

    class _Report(Callback):
        def _start_state(self, dsk, state):
            self.total = max(1, len(state["ready"]) + len(state["waiting"]) + len(state["finished"]))
            self.done = 0

        def _posttask(self, key, result, dsk, state, worker_id):
            self.done += 1
            report(progress, self.done, self.total, f"{step}: dask tasks")

    with _Report():
        return array.compute()
