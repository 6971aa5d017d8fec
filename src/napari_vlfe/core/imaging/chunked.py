"""The imaging pipeline as one dask graph, in bands of lenslet rows and lateral tiles.

Every step works on bands of lenslet rows or lateral tiles:

* **decode**: each band of lenslet rows reads only the sensor rows under it (dark and white
  correction are per pixel, so they run on the same band);
* **fast mode**: each band contributes its rays to every plane (decoded and back-projected a
  few lenslet rows at a time into one sum per band); the contributions are summed by a dask tree
  reduction and normalised by the ray count, which needs no data; the focal stack is deconvolved
  in blocks of planes (:func:`~.deconvolution.richardson_lucy_planes_dask`: its PSF spans the
  depth range, so lateral tiles would need halos as wide as the plane), or in lateral tiles given
  ``tile`` (:func:`~.deconvolution.richardson_lucy_dask`);
* **wave mode**: the decoded bands form the light field as a dask array, deconvolved by
  :func:`~.wave_deconvolution.wave_richardson_lucy_dask` in lateral tiles that exchange halos
  every iteration: a worker holds a few tiles and one tile's model, never the whole frame's.

Frames given as dask arrays (:func:`~.raw_io.lazy_raw_image`: a TIFF read by rows) are read band
by band where the bands run; numpy frames are scattered to the cluster in blocks of rows, one per
band, spread over the workers (or wrapped, on threads), never embedded in the graph. In fast mode
the frames are released once the focal stack is made. With ``out`` the z-stack is written to
OME-Zarr block by block from the workers.

Where it is out of core: in wave mode, whose working set (the model: depths x supersample^2 x
pixels x lenslets) grows with the frame, the memory a worker needs grows with the tile instead.
In fast mode a worker holds a band's rows and buffers, its share of the focal stack's blocks and
one block's spectra: well under a quarter of the whole frame's working set at 2048 x 2048 and 61
planes (``docs/scaling.md``). Both equal :func:`~.pipeline.reconstruct` with the same lenslet grid
(tests check it).
"""

from __future__ import annotations

import numpy as np

from napari_vlfe.core.cluster import persist_and_wait, scattered_array
from napari_vlfe.core.grid import Volume
from napari_vlfe.core.imaging._projector import back_project_planes, ray_counts
from napari_vlfe.core.imaging.calibration import LensletGrid
from napari_vlfe.core.imaging.deconvolution import (
    focal_stack_psf,
    richardson_lucy_dask,
    richardson_lucy_planes_dask,
)
from napari_vlfe.core.imaging.lightfield import LightField, decode_rows, directions_per_lenslet, rows_needed
from napari_vlfe.core.imaging.raw_io import correct_raw, white_statistics
from napari_vlfe.core.imaging.refocus import check_depths, normalised_by_ray_count
from napari_vlfe.core.optics.rays import pupil_mask
from napari_vlfe.core.optics.sampling import OpticalSide
from napari_vlfe.core.progress import ProgressCallback
from napari_vlfe.core.threads import limits_threads, one_thread_per_task

__all__ = ["reconstruct_chunked"]

# output planes per deconvolution task when the fast mode's PSF is as wide as the plane
PLANES_PER_CHUNK = 8
# lenslet rows decoded and back-projected at once inside a band task (its buffers' size)
ROWS_PER_PASS = 2
# the wave mode's lateral tile (lenslets) when none is given
WAVE_TILE_LENSLETS = (32, 32)


@one_thread_per_task
def _band_partial(raw_rows, dark_rows, white_rows, white_stats, first_row, grid, n, t0, t1, slope_y, slope_x, n_s, n_t,
                  d, depths, y_axis, x_axis):
    """Decode one band of lenslet rows and return its unnormalised contribution to every plane.

    The band is decoded and back-projected ``ROWS_PER_PASS`` lenslet rows at a time into one sum:
    a task's buffers stay those of a few rows, while its output (a whole stack, since defocus
    spreads every row over most of each plane) is one per task, not one per few rows, so the
    stacks waiting to be summed stay few."""
    planes = np.zeros((len(depths), len(y_axis), len(x_axis)))
    aperture = pupil_mask(n, n)
    height = raw_rows.shape[0]
    for a in range(t0, t1, ROWS_PER_PASS):
        b = min(t1, a + ROWS_PER_PASS)
        r0, r1 = (r - first_row for r in rows_needed(grid, n, a, b, first_row + height))
        rows = [None if f is None else f[r0:r1] for f in (raw_rows, dark_rows, white_rows)]
        corrected = correct_raw(rows[0], rows[1], rows[2], white_stats=white_stats)
        lf = decode_rows(corrected, first_row + r0, grid, n, a, b)  # (V, U, b - a, S)
        back_project_planes(lf, aperture, slope_y, slope_x, d, depths, y_axis, x_axis, n_t_total=n_t, t_lo=a,
                            want_count=False, out=planes)
    return planes.astype(np.float32)


@one_thread_per_task
def _normalise(total, aperture, slope_y, slope_x, n_t, n_s, d, depths, y_axis, x_axis):
    """The summed band contributions divided by the ray count, plane by plane (as in refocus)."""
    counts = ray_counts(aperture, slope_y, slope_x, d, depths, y_axis, x_axis, n_t, n_s)  # needs no data
    return normalised_by_ray_count(total, counts, aperture).astype(np.float32)


@one_thread_per_task
def _decode_band(raw_rows, dark_rows, white_rows, white_stats, first_row, grid, n, t0, t1):
    """Decode one band of lenslet rows (V, U, t1 - t0, S), white- and dark-corrected."""
    return decode_rows(correct_raw(raw_rows, dark_rows, white_rows, white_stats=white_stats), first_row, grid, n, t0, t1)


@limits_threads(blas=1)
def reconstruct_chunked(
    raw,
    side: OpticalSide,
    lenslet_grid: LensletGrid,
    *,
    white=None,
    dark=None,
    depths_um=None,
    mode: str = "fast",
    n_iter: int | None = None,
    supersample: int | None = None,
    n_directions: int | None = None,
    lenslet_rows_per_chunk: int = 8,
    tile: tuple[int, int] | None = None,
    white_stats: tuple[float, float] | None = None,
    antialias: bool = False,
    out=None,
    client=None,
    threads: int | None = None,
    progress: ProgressCallback = None,
) -> tuple[Volume | None, Volume]:
    """Decode, refocus and deconvolve a frame in bands and tiles; returns (focal stack, z-stack).

    Parameters
    ----------
    raw, white, dark : ndarray or dask array (H, W)
        The frames; a dask array (e.g. from a memory-mapped TIFF) is read band by band.
    lenslet_grid : LensletGrid
        A saved calibration (calibration runs once per set-up, on the white image).
    mode : {"fast", "wave"}
        As in :func:`~.pipeline.reconstruct`; ``n_iter`` and ``supersample`` default per mode.
    lenslet_rows_per_chunk : int
        Lenslet rows decoded (and, in fast mode, refocused) per task.
    tile : (ny, nx), optional
        Lateral tile of the deconvolution: voxels in fast mode (default: no lateral tiles, chunks
        of planes instead), lenslets in wave mode (default 32 x 32).
    white_stats : (threshold, scale), optional
        :func:`~.raw_io.white_statistics` of the white frame, saved with the calibration; computed
        from ``white`` when not given (which reads the white frame once, whole).
    antialias : bool
        Wave mode, as in :func:`~.pipeline.reconstruct`.
    out : path-like, optional
        Write the z-stack to this OME-Zarr store, block by block where the blocks are (the
        workers, with ``client``); the returned z-stack then reads the store lazily.
    client : dask.distributed.Client, optional
        Run the graph on this cluster (default: the client this process made current, if any;
        else the threaded scheduler).
    threads : int, optional
        Threads for numba, BLAS, FFTs and dask's local scheduler (:func:`~napari_vlfe.core.threads.thread_limits`);
        default :func:`~napari_vlfe.core.threads.default_threads` (the free CPUs; 1 in a dask worker).

    Returns
    -------
    (Volume or None, Volume)
        The focal stack (fast mode; None in wave mode, which makes none) and the z-stack.
    """
    import dask
    import dask.array as da

    from napari_vlfe.core.cluster import current_client
    from napari_vlfe.core.imaging.pipeline import DEFAULT_SUPERSAMPLE, default_iterations

    client = current_client(client)
    if mode not in ("fast", "wave"):
        raise ValueError(f"mode must be 'fast' or 'wave' out of core, got {mode!r} (the rays mode runs in memory: "
                         "reconstruct(), or a series frame by frame)")
    if raw.ndim != 2:
        raise ValueError(f"raw must be a 2D frame (H, W), got shape {raw.shape}")
    if lenslet_grid.image_shape not in ((0, 0), tuple(raw.shape)):
        raise ValueError(f"the lenslet grid was calibrated on a {lenslet_grid.image_shape} image; the frame is {raw.shape}")
    if int(lenslet_rows_per_chunk) < 1:
        raise ValueError(f"lenslet_rows_per_chunk must be a positive integer, got {lenslet_rows_per_chunk!r}")
    if mode == "wave" and white is None:
        raise ValueError("white: wave mode needs the white frame (its lit pixels and normalisation)")
    n_iter = default_iterations(mode) if n_iter is None else int(n_iter)
    supersample = DEFAULT_SUPERSAMPLE[mode] if supersample is None else int(supersample)
    n = directions_per_lenslet(lenslet_grid, n_directions)
    n_t = lenslet_grid.n_t
    if white is not None and white_stats is None:
        # the frame-wide white statistics (calibration data, read once) so every band agrees
        white_stats = white_statistics(np.asarray(white), None if dark is None else np.asarray(dark))
    band_rows = []  # (first lenslet row, last + 1, first sensor row, last + 1) per task
    for t0 in range(0, n_t, int(lenslet_rows_per_chunk)):
        t1 = min(n_t, t0 + int(lenslet_rows_per_chunk))
        band_rows.append((t0, t1, *rows_needed(lenslet_grid, n, t0, t1, raw.shape[0])))
    # numpy frames go to the cluster in blocks of rows, one per band, spread over the workers (a
    # band reads its block and the few rows of the next one its lenslets reach): no worker is sent
    # a whole frame
    starts = sorted({0, *(r0 for _, _, r0, _ in band_rows[1:])})
    scattered: list = []  # held until the frames are read
    frames = [scattered_array(f, client, scattered, row_starts=starts) for f in (raw, dark, white)]

    def bands(function, *extra):
        """One task per band of lenslet rows, reading the sensor rows under it."""
        for t0, t1, r0, r1 in band_rows:
            rows = [None if f is None else f[r0:r1] for f in frames]
            yield t0, t1, dask.delayed(function, pure=True)(*rows, white_stats, r0, lenslet_grid, n, t0, t1, *extra)

    def release_frames():
        # once the bands are computed nothing reads the frames: their blocks leave the workers
        frames.clear()
        scattered.clear()

    if mode == "wave":
        zstack = _wave_chunked(bands, side, lenslet_grid, frames, depths_um, supersample, n_iter, n, tile, antialias,
                               client, progress)
        focal = None
    else:
        focal, zstack = _fast_chunked(bands, side, lenslet_grid, depths_um, supersample, n_iter, n, tile, client,
                                      progress, release_frames)
    if out is not None:
        from napari_vlfe.core.io.ome_zarr import read_ome_zarr, write_ome_zarr

        grid = zstack.grid
        attributes = {"mode": mode, "iterations": n_iter, "supersample": supersample,
                      "z_um": [float(z) for z in grid.z_um],
                      "origin_um": [float(grid.z_um[0]), float(grid.y_um[0]), float(grid.x_um[0])]}
        data = da.asarray(zstack.data)
        chunks = (data.shape[0], max(data.chunks[1]), max(data.chunks[2]))
        if client is not None:
            with client.as_current():
                write_ome_zarr(out, data, grid.spacing_um, chunks=chunks, attributes=attributes, overwrite=True,
                               name=f"{mode}-mode z-stack", origin_um=attributes["origin_um"])
        else:
            write_ome_zarr(out, data, grid.spacing_um, chunks=chunks, attributes=attributes, overwrite=True,
                           name=f"{mode}-mode z-stack", origin_um=attributes["origin_um"])
        zstack = Volume(read_ome_zarr(out).data, grid, kind="z-stack")
    elif isinstance(zstack.data, da.Array):
        data = client.compute(zstack.data).result() if client is not None else zstack.data.compute()
        zstack = Volume(np.asarray(data), zstack.grid, kind="z-stack")
    return focal, zstack


def _fast_chunked(bands, side, lenslet_grid, depths_um, supersample, n_iter, n, tile, client, progress,
                  release_frames):
    import dask.array as da

    if supersample != 1:
        raise ValueError("supersample: the chunked fast mode refocuses one voxel per lenslet (supersample=1)")
    n_t, n_s = lenslet_grid.n_t, lenslet_grid.n_s
    # the geometry of the light field without its samples (a zero-stride view holds no memory)
    geometry = LightField(np.broadcast_to(np.float32(0), (n, n, n_t, n_s)), side, pupil_mask(n, n))
    depths = check_depths(geometry, depths_um)
    grid = geometry.lateral_grid(depths)
    slope_y, slope_x = geometry.slopes()
    d = geometry.lenslet_spacing_um
    y_axis, x_axis = grid.y_um, grid.x_um
    partials = [da.from_delayed(task, shape=grid.shape, dtype=np.float32)
                for _, _, task in bands(_band_partial, slope_y, slope_x, n_s, n_t, d, depths, y_axis, x_axis)]
    total = da.stack(partials).sum(axis=0, split_every=4)
    stack = da.map_blocks(_normalise, total.rechunk(grid.shape), geometry.aperture, slope_y, slope_x, n_t, n_s, d,
                          depths, y_axis, x_axis, dtype=np.float32)
    stack = persist_and_wait(stack, client)
    del partials, total
    release_frames()
    psf = focal_stack_psf(geometry, grid)
    if tile is None:
        # The PSF spans every defocus of the depth range: lateral tiles would carry halos about as
        # wide as the plane (measured at 4096 x 4096, 61 planes: 128-voxel tiles held more per
        # worker than the whole frame), so the planes are the chunks
        zstack = richardson_lucy_planes_dask(stack, psf, n_iter, planes_per_chunk=PLANES_PER_CHUNK, client=client,
                                             progress=progress)
    else:
        zstack = richardson_lucy_dask(stack, psf, n_iter, chunks=tile, client=client, progress=progress)
    focal_np = client.compute(stack).result() if client is not None else stack.compute()
    return Volume(np.asarray(focal_np), grid, kind="focal stack"), Volume(zstack, grid, kind="z-stack")


def _wave_chunked(bands, side, lenslet_grid, frames, depths_um, supersample, n_iter, n, tile, antialias, client,
                  progress):
    import dask
    import dask.array as da

    from napari_vlfe.core.imaging.wave_deconvolution import observed_pixels, wave_richardson_lucy_dask
    from napari_vlfe.core.imaging.wave_psf import wave_lightfield_psf

    n_s = lenslet_grid.n_s
    depths = side.default_depths_um() if depths_um is None else np.asarray(depths_um, dtype=np.float64)
    _, dark, white = frames
    # calibration data, once per set-up: the PSF (here) and the pixels the white frame lights (a task)
    lit = dask.delayed(observed_pixels, pure=True)(side, lenslet_grid, n, white=white, dark=dark)
    observed = np.asarray(client.compute(lit).result() if client is not None else lit.compute())
    psf = wave_lightfield_psf(side, n, depths, supersample)
    blocks = [da.from_delayed(task, shape=(n, n, t1 - t0, n_s), dtype=np.float32)
              for t0, t1, task in bands(_decode_band)]
    lightfield = LightField(da.concatenate(blocks, axis=2), side, pupil_mask(n, n))
    return wave_richardson_lucy_dask(lightfield, psf, n_iter, tile_lenslets=tile or WAVE_TILE_LENSLETS, observed=observed,
                                     antialias=antialias, client=client, progress=progress)
