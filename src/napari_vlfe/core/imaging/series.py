"""Time series: one calibration, every frame reconstructed, the (T, Z, Y, X) result written to OME-Zarr.

Labs record light fields at 10-100 frames per second; a minute of 2048 x 2048 frames is gigabytes.
Frames are read lazily (a multi-page TIFF through tifffile's zarr view, a folder file by file, or a
dask array), each frame is one dask task that decodes and reconstructs it with the shared
calibration (and, in wave mode, the shared PSF and its model, computed once), and the volumes go
straight into the OME-Zarr store frame by frame (:func:`~napari_vlfe.core.io.ome_zarr.write_ome_zarr`):
no process holds more than the frames it is working on, and the series runs on the local threads
or on a ``dask.distributed`` cluster (local or remote, by its ``Client``) alike.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from napari_vlfe.core.imaging.calibration import LensletGrid
from napari_vlfe.core.imaging.lightfield import directions_per_lenslet
from napari_vlfe.core.optics.sampling import OpticalSide
from napari_vlfe.core.progress import ProgressCallback, report
from napari_vlfe.core.threads import limits_threads, one_thread_per_task

__all__ = ["open_frames", "reconstruct_series"]


def _read_page(path: str, series: int, index: int) -> np.ndarray:
    import tifffile

    return tifffile.imread(path, series=int(series), key=int(index))


def _read_all_frames(path: str, count: int, shape: tuple[int, int]) -> np.ndarray:
    import tifffile

    return np.asarray(tifffile.imread(path)).reshape(count, *shape)


def _read_file(path: str) -> np.ndarray:
    from napari_vlfe.core.imaging.raw_io import read_raw_image

    return read_raw_image(path)


def open_frames(source, *, exclude=()) -> tuple:
    """A lazy (T, H, W) dask array of raw frames, one chunk per frame, and their names.

    Parameters
    ----------
    source : ndarray, dask array, path or list of paths
        A (T, H, W) array; a multi-page TIFF (one frame per page); a folder (its images in name
        order); or a list of image files.
    exclude : iterable of paths
        Files to leave out of a folder (its white and dark frames).
    """
    import dask
    import dask.array as da

    from napari_vlfe.core.imaging.raw_io import RAW_SUFFIXES

    if isinstance(source, da.Array) or isinstance(source, np.ndarray):
        frames = source if isinstance(source, da.Array) else da.from_array(source, chunks=(1, *source.shape[1:]))
        if frames.ndim != 3:
            raise ValueError(f"frames must be (T, H, W), got shape {frames.shape}")
        return frames.rechunk((1, *frames.shape[1:])), [f"frame {t}" for t in range(frames.shape[0])]
    if isinstance(source, (str, os.PathLike)):
        # absolute before any task is built: a dask worker resolves a relative path in its own folder
        source = Path(os.path.abspath(source))
    if isinstance(source, (str, os.PathLike)) and Path(source).is_dir():
        excluded = {Path(p).resolve() for p in exclude}
        files = [f for f in sorted(Path(source).iterdir()) if f.is_file() and f.suffix.lower() in RAW_SUFFIXES
                 and f.resolve() not in excluded]
        if not files:
            raise ValueError(f"no frames ({', '.join(RAW_SUFFIXES)}) in {source}")
    elif isinstance(source, (str, os.PathLike)):
        from napari_vlfe.core.imaging.raw_io import tiff_frames

        path = Path(source)
        if not path.is_file():
            raise FileNotFoundError(f"frames not found: {path}")
        if path.suffix.lower() not in (".tif", ".tiff"):
            raise ValueError(f"{path.name}: a time series in one file is a TIFF; expected .tif or .tiff "
                             "(or a folder of frames)")
        # every layout tifffile writes: one series of N pages, N series of one page, ImageJ hyperstacks
        held = tiff_frames(path)
        if held.where is not None:
            # one page per frame: each task reads its own page
            read = dask.delayed(_read_page, pure=True)
            frames = da.stack([da.from_delayed(read(str(path), series, page), shape=held.shape, dtype=held.dtype)
                               for series, page in held.where])
        else:
            # frames stored in fewer pages (e.g. as samples of one page): read once, lazily
            whole = dask.delayed(_read_all_frames, pure=True)(str(path), held.count, held.shape)
            frames = da.from_delayed(whole, shape=(held.count, *held.shape), dtype=held.dtype).rechunk(
                (1, *held.shape))
        return frames, [f"{path.name} frame {t}" for t in range(held.count)]
    else:
        files = [Path(os.path.abspath(f)) for f in source]
        if not files:
            raise ValueError("an empty list of frames")
    first = _read_file(str(files[0]))
    read = dask.delayed(_read_file, pure=True)
    frames = da.stack([da.from_delayed(read(str(f)), shape=first.shape, dtype=first.dtype) for f in files])
    return frames, [f.name for f in files]


@one_thread_per_task
def _fast_frame(raw, side, grid, white, dark, depths, supersample, n_iter, mode="fast"):
    """One frame in a ray-model mode ("fast" or "rays"): the in-memory pipeline's."""
    from napari_vlfe.core.imaging.pipeline import reconstruct

    result = reconstruct(np.asarray(raw), side, lenslet_grid=grid, white=white, dark=dark, depths_um=depths,
                         supersample=supersample, n_iter=n_iter, mode=mode, allow_outside_range=True)
    return np.asarray(result.zstack.data, dtype=np.float32)


@one_thread_per_task
def _wave_frame(raw, side, grid, white, dark, setup, n_iter):
    from napari_vlfe.core.imaging.lightfield import decode_lightfield
    from napari_vlfe.core.imaging.raw_io import correct_raw
    from napari_vlfe.core.imaging.wave_deconvolution import wave_richardson_lucy

    psf, model, observed = setup
    lightfield = decode_lightfield(correct_raw(np.asarray(raw), dark, white), grid, side, psf.n_pixels)
    volume = wave_richardson_lucy(lightfield, psf, n_iter, observed=observed, model=model)
    return np.asarray(volume.data, dtype=np.float32)


@limits_threads(blas=1)
def reconstruct_series(frames, side: OpticalSide, lenslet_grid: LensletGrid, out, *, white: np.ndarray,
                       dark: np.ndarray | None = None, depths_um=None, supersample: int | None = None,
                       n_iter: int | None = None, mode: str = "rays", time_interval_s: float | None = None,
                       n_directions: int | None = None, client=None, overwrite: bool = False,
                       threads: int | None = None, progress: ProgressCallback = None):
    """Reconstruct every frame of a series with one calibration into a (T, Z, Y, X) OME-Zarr store.

    Parameters
    ----------
    frames : (T, H, W) array, dask array, multi-page TIFF, folder or list of files
        See :func:`open_frames`; read lazily, frame by frame.
    side : OpticalSide
    lenslet_grid : LensletGrid
        The calibration, fitted once (on the white frame).
    out : path-like
        The OME-Zarr store to write (``*.ome.zarr``).
    white, dark : ndarray (H, W)
        The white (radiometry) and dark frames of the series.
    depths_um, supersample, n_iter, mode
        As in :func:`~.pipeline.reconstruct`.
    time_interval_s : float, optional
        Time between frames, written as the t axis's scale (1 s when not known).
    client : distributed.Client, optional
        Run on this cluster (the store must be on a file system its workers share).
    threads : int, optional
        Threads for numba, BLAS, FFTs and dask's local scheduler (:func:`~napari_vlfe.core.threads.thread_limits`);
        default :func:`~napari_vlfe.core.threads.default_threads` (the free CPUs; 1 in a dask worker).

    Returns
    -------
    (Path, VolumeGrid)
        The store and the grid of one frame's volume.

    Notes
    -----
    Each frame is independent (its light field deconvolved alone), so the result equals
    :func:`~.pipeline.reconstruct` frame by frame; the cost grows linearly with T.
    """
    import dask
    import dask.array as da

    from napari_vlfe.core.imaging.pipeline import DEFAULT_SUPERSAMPLE, MODES, default_iterations
    from napari_vlfe.core.io.ome_zarr import write_ome_zarr

    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if white is None:
        raise ValueError("white: the series' white (radiometry) frame is needed to normalise its frames")
    supersample = DEFAULT_SUPERSAMPLE[mode] if supersample is None else int(supersample)
    n_iter = default_iterations(mode) if n_iter is None else int(n_iter)
    if mode == "rays" and supersample != 1:
        raise ValueError(f"the rays mode deconvolves on the lenslet grid: supersample must be 1, got {supersample}")
    stack, names = open_frames(frames)
    if tuple(stack.shape[1:]) != tuple(np.shape(white)):
        raise ValueError(f"frames are {tuple(stack.shape[1:])} px but the white frame is {np.shape(white)}")
    report(progress, 0, 3, f"series: {stack.shape[0]} frames, setting up the {mode} mode")
    white = np.asarray(white)
    dark = None if dark is None else np.asarray(dark)
    n = directions_per_lenslet(lenslet_grid, n_directions)

    def share(*values):
        # the calibration every frame uses: sent to the cluster once (not embedded in the graph,
        # which would copy the white and dark frames into every submission). Not content-hashed:
        # a second series with the same frames would name the same keys while the first's release
        # them (measured: "lost dependencies" on the second of repeated runs)
        if client is not None:
            return [client.scatter(v, broadcast=True, hash=False) if v is not None else None for v in values]
        return [dask.delayed(v) for v in values]

    # one frame's volume grid follows from the calibration and the mode, before any frame is read
    if mode in ("fast", "rays"):
        from napari_vlfe.core.imaging.lightfield import LightField
        from napari_vlfe.core.imaging.refocus import check_depths
        from napari_vlfe.core.optics.rays import pupil_mask

        geometry = LightField(np.broadcast_to(np.float32(0), (n, n, lenslet_grid.n_t, lenslet_grid.n_s)), side,
                              pupil_mask(n, n))
        depths = check_depths(geometry, depths_um, allow_outside_range=True)
        grid = geometry.lateral_grid(depths, supersample)
        shared = share(side, lenslet_grid, white, dark)
        task = dask.delayed(_fast_frame, pure=True)
        volumes = [task(stack[t], *shared, depths, supersample, n_iter, mode) for t in range(stack.shape[0])]
    else:
        from napari_vlfe.core.imaging.wave_deconvolution import wave_model, wave_volume_grid

        depths = side.default_depths_um() if depths_um is None else np.asarray(depths_um, dtype=np.float64)
        grid = wave_volume_grid(side, (lenslet_grid.n_t, lenslet_grid.n_s), depths, supersample)
        shared = share(side, lenslet_grid, white, dark)
        # the PSF and its model (hundreds of MB) are a task of the graph, built once where it runs
        # and handed to the frames' tasks, never data embedded in the graph
        side_d, grid_d, white_d, dark_d = shared
        setup = dask.delayed(wave_model, pure=True)(side_d, grid_d, depths, supersample, n, white=white_d, dark=dark_d)
        task = dask.delayed(_wave_frame, pure=True)
        volumes = [task(stack[t], *shared, setup, n_iter) for t in range(stack.shape[0])]
    series = da.stack([da.from_delayed(v, shape=grid.shape, dtype=np.float32) for v in volumes])
    report(progress, 1, 3, f"series: reconstructing {stack.shape[0]} frames into {Path(out).name}")
    attributes = {"mode": mode, "iterations": n_iter, "supersample": supersample, "frames": names,
                  "z_um": [float(z) for z in grid.z_um], "origin_um": [float(grid.z_um[0]), float(grid.y_um[0]),
                                                                     float(grid.x_um[0])]}
    kwargs = dict(time_interval_s=time_interval_s, attributes=attributes, overwrite=overwrite,
                  name=f"{mode}-mode z-stacks", origin_um=attributes["origin_um"])
    if client is not None:
        with client.as_current():
            path = write_ome_zarr(out, series, grid.spacing_um, **kwargs)
    else:
        path = write_ome_zarr(out, series, grid.spacing_um, **kwargs)
    report(progress, 3, 3, f"series: written to {path}")
    return path, grid
