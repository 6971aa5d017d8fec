"""The imaging pipeline as one dask graph, in bands of lenslet rows and lateral tiles.

Every step works on bands of lenslet rows or lateral tiles:

* **decode**: each band of lenslet rows reads only the sensor rows under it (dark and white
  correction are per pixel, so they run on the same band);
* **refocus**: each band contributes its rays to every plane; the contributions are summed by a
  dask tree reduction and normalised by the ray count, which needs no data;
* **deconvolve**: :func:`~.deconvolution.richardson_lucy_dask` over lateral tiles.

What this saves is the decoding's and refocusing's working set: a few bands, not the whole light
field. It is not out of core: each band's contribution is a whole (Z, Y, X) stack, the focal stack
is persisted whole, the raw frame enters the graph as one array, and the result is assembled in one
process; the deconvolution's working set is the whole stack (``docs/imaging_benchmark.md`` measures
the peak). The result equals :func:`~.pipeline.reconstruct` with the same lenslet grid (a test
checks it).
"""

from __future__ import annotations

import numpy as np

from napari_vlfe.core.grid import Volume
from napari_vlfe.core.imaging._projector import back_project_planes, ray_counts
from napari_vlfe.core.imaging.calibration import LensletGrid
from napari_vlfe.core.imaging.deconvolution import focal_stack_psf, richardson_lucy_dask
from napari_vlfe.core.imaging.lightfield import LightField, decode_rows, directions_per_lenslet, rows_needed
from napari_vlfe.core.imaging.raw_io import correct_raw, white_statistics
from napari_vlfe.core.imaging.refocus import check_depths, normalised_by_ray_count
from napari_vlfe.core.optics.rays import pupil_mask
from napari_vlfe.core.optics.sampling import OpticalSide
from napari_vlfe.core.progress import ProgressCallback

__all__ = ["reconstruct_chunked"]


def _band_partial(raw_rows, dark_rows, white_rows, white_stats, first_row, grid, n, t0, t1, slope_y, slope_x, n_s, n_t,
                  d, depths, y_axis, x_axis):
    """Decode one band of lenslet rows and return its unnormalised contribution to every plane."""
    corrected = correct_raw(raw_rows, dark_rows, white_rows, white_stats=white_stats)
    lf = decode_rows(corrected, first_row, grid, n, t0, t1)  # (V, U, tb, S)
    planes, _ = back_project_planes(lf, pupil_mask(n, n), slope_y, slope_x, d, depths, y_axis, x_axis, n_t_total=n_t,
                                    t_lo=t0, want_count=False)
    return planes.astype(np.float32)


def _normalise(total, aperture, slope_y, slope_x, n_t, n_s, d, depths, y_axis, x_axis):
    """The summed band contributions divided by the ray count, plane by plane (as in refocus)."""
    counts = ray_counts(aperture, slope_y, slope_x, d, depths, y_axis, x_axis, n_t, n_s)  # needs no data
    return normalised_by_ray_count(total, counts, aperture).astype(np.float32)


def reconstruct_chunked(
    raw,
    side: OpticalSide,
    lenslet_grid: LensletGrid,
    *,
    white=None,
    dark=None,
    depths_um=None,
    n_iter: int = 30,
    n_directions: int | None = None,
    lenslet_rows_per_chunk: int = 2,
    tile: tuple[int, int] | None = None,
    white_stats: tuple[float, float] | None = None,
    client=None,
    progress: ProgressCallback = None,
) -> tuple[Volume, Volume]:
    """Decode, refocus and deconvolve a frame in bands and tiles; returns (focal stack, z-stack).

    Parameters
    ----------
    raw, white, dark : ndarray or dask array (H, W)
        The frames; a dask array (e.g. from a memory-mapped TIFF) is read band by band.
    lenslet_grid : LensletGrid
        A saved calibration (calibration runs once per set-up, on the white image).
    lenslet_rows_per_chunk : int
        Lenslet rows decoded and refocused per task.
    tile : (ny, nx), optional
        Lateral tile of the deconvolution. Default: the whole plane when the PSF's half width is at
        least half the plane (tiles would then carry halos larger than the volume), else 128 x 128.
    white_stats : (threshold, scale), optional
        :func:`~.raw_io.white_statistics` of the white frame, saved with the calibration; computed
        from ``white`` when not given (which reads the white frame once, whole).
    client : dask.distributed.Client, optional
        Run the graph on this cluster.
    """
    import dask
    import dask.array as da

    if raw.ndim != 2:
        raise ValueError(f"raw must be a 2D frame (H, W), got shape {raw.shape}")
    if lenslet_grid.image_shape not in ((0, 0), tuple(raw.shape)):
        raise ValueError(f"the lenslet grid was calibrated on a {lenslet_grid.image_shape} image; the frame is {raw.shape}")
    if int(lenslet_rows_per_chunk) < 1:
        raise ValueError(f"lenslet_rows_per_chunk must be a positive integer, got {lenslet_rows_per_chunk!r}")
    n = directions_per_lenslet(lenslet_grid, n_directions)
    n_t, n_s = lenslet_grid.n_t, lenslet_grid.n_s
    # the geometry of the light field without its samples (a zero-stride view holds no memory)
    geometry = LightField(np.broadcast_to(np.float32(0), (n, n, n_t, n_s)), side, pupil_mask(n, n))
    if white is not None and white_stats is None:
        # the frame-wide white statistics (calibration data, read once) so every band agrees
        white_stats = white_statistics(np.asarray(white), None if dark is None else np.asarray(dark))
    depths = check_depths(geometry, depths_um)
    grid = geometry.lateral_grid(depths)
    slope_y, slope_x = geometry.slopes()
    d = geometry.lenslet_spacing_um
    y_axis, x_axis = grid.y_um, grid.x_um

    partials = []
    band = dask.delayed(_band_partial, pure=True)
    for t0 in range(0, n_t, int(lenslet_rows_per_chunk)):
        t1 = min(n_t, t0 + int(lenslet_rows_per_chunk))
        r0, r1 = rows_needed(lenslet_grid, n, t0, t1, raw.shape[0])
        def rows(frame, r0=r0, r1=r1):
            return None if frame is None else frame[r0:r1]

        value = band(rows(raw), rows(dark), rows(white), white_stats, r0, lenslet_grid, n, t0, t1, slope_y, slope_x, n_s, n_t, d,
                     depths, y_axis, x_axis)
        partials.append(da.from_delayed(value, shape=grid.shape, dtype=np.float32))
    total = da.stack(partials).sum(axis=0, split_every=4)
    stack = da.map_blocks(_normalise, total.rechunk(grid.shape), geometry.aperture, slope_y, slope_x, n_t, n_s, d,
                          depths, y_axis, x_axis, dtype=np.float32)
    stack = (client.persist(stack) if client is not None else stack.persist())
    psf = focal_stack_psf(geometry, grid)
    if tile is None:
        half = psf.shape[1] // 2
        tile = (grid.shape[1], grid.shape[2]) if 2 * half >= min(grid.shape[1:]) else (128, 128)
    zstack = richardson_lucy_dask(stack, psf, n_iter, chunks=tile, client=client, progress=progress)
    focal_np = client.compute(stack).result() if client is not None else stack.compute()
    return Volume(np.asarray(focal_np), grid, kind="focal stack"), Volume(zstack, grid, kind="z-stack")
