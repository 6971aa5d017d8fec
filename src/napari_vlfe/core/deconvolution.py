"""3D deconvolution of a focal stack (paper Fig. 2, step 3): focal-stack PSF and Richardson-Lucy.

The focal-stack PSF is the focal stack of a point source, computed through the same geometry as the
data (forward projection, then refocusing). In the ray model refocusing a point at z' onto plane z
depends only on z - z', so the PSF is shift-invariant and deconvolution is a 3D convolution
problem solved with Richardson-Lucy and FFTs (scipy.fft, the PSF transformed once).
"""

from __future__ import annotations

import math

import numpy as np
from scipy import fft as sp_fft

from .forward import project_volume
from .grid import Volume, VolumeGrid
from .lightfield import LightField
from .progress import ProgressCallback, report
from .refocus import focal_stack

__all__ = ["focal_stack_psf", "richardson_lucy", "richardson_lucy_dask", "FFTConvolver"]


def focal_stack_psf(lightfield: LightField, grid: VolumeGrid, supersample: int = 1) -> np.ndarray:
    """Focal stack of a point source, normalised to unit sum, shape (2Z - 1, 2R + 1, 2R + 1).

    The point sits on the optical axis at the middle plane of a grid with the spacing of ``grid``;
    R covers the widest defocus blur, ``(Z - 1) dz tan(theta_max) / dx`` pixels, plus one.
    """
    n_z = grid.shape[0]
    dz, _, dx = grid.spacing_um
    tan_max = float(np.max(np.abs(lightfield.tangents()[1])))
    radius_px = int(math.ceil((n_z - 1) * dz * tan_max / dx)) + 1
    # a lenslet grid large enough to hold the blur, odd so that a lenslet centre is on the axis
    radius_lenslets = int(math.ceil(radius_px / supersample)) + 1
    n_lenslets = 2 * radius_lenslets + 1
    depths = (np.arange(2 * n_z - 1) - (n_z - 1)) * dz
    point_grid = VolumeGrid.centred(depths, n_lenslets, n_lenslets, lightfield.lenslet_spacing_um, lightfield.lenslet_spacing_um)
    point = np.zeros(point_grid.shape, dtype=np.float32)
    point[n_z - 1, radius_lenslets, radius_lenslets] = 1.0
    n_dirs = lightfield.data.shape[0]
    point_lf = project_volume(Volume(point, point_grid), lightfield.side, (n_lenslets, n_lenslets), n_dirs)
    stack = focal_stack(point_lf, depths, supersample=supersample, allow_outside_range=True).data
    centre = radius_lenslets * supersample
    psf = stack[:, centre - radius_px:centre + radius_px + 1, centre - radius_px:centre + radius_px + 1]
    psf = np.clip(psf, 0, None).astype(np.float64)
    return (psf / psf.sum()).astype(np.float32)


class FFTConvolver:
    """Linear ('same'-size, zero boundary) 3D convolution with a fixed PSF, its transform cached per shape."""

    def __init__(self, psf: np.ndarray, workers: int | None = None):
        psf = np.asarray(psf, dtype=np.float64)
        if psf.ndim != 3 or any(n % 2 == 0 for n in psf.shape):
            raise ValueError(f"psf must be 3D with odd sizes (centred), got shape {psf.shape}")
        self.psf = psf
        self.mirror = psf[::-1, ::-1, ::-1].copy()
        self.workers = workers if workers is not None else -1
        self._cache: dict[tuple, tuple] = {}

    @property
    def half(self) -> tuple[int, int, int]:
        return tuple(n // 2 for n in self.psf.shape)

    def _transforms(self, shape):
        if shape not in self._cache:
            full = tuple(sp_fft.next_fast_len(s + p - 1, real=True) for s, p in zip(shape, self.psf.shape))
            self._cache[shape] = (
                full,
                sp_fft.rfftn(self.psf, s=full, workers=self.workers),
                sp_fft.rfftn(self.mirror, s=full, workers=self.workers),
            )
        return self._cache[shape]

    def __call__(self, volume: np.ndarray, mirrored: bool = False) -> np.ndarray:
        shape = volume.shape
        full, h, h_mirror = self._transforms(shape)
        spectrum = sp_fft.rfftn(volume, s=full, workers=self.workers)
        out = sp_fft.irfftn(spectrum * (h_mirror if mirrored else h), s=full, workers=self.workers)
        c = self.half
        return out[c[0]:c[0] + shape[0], c[1]:c[1] + shape[1], c[2]:c[2] + shape[2]]


def _validate(stack: np.ndarray, psf: np.ndarray, n_iter: int) -> None:
    if stack.ndim != 3:
        raise ValueError(f"stack must be 3D (Z, Y, X), got shape {stack.shape}")
    if psf.ndim != 3:
        raise ValueError(f"psf must be 3D, got shape {psf.shape}")
    if isinstance(n_iter, bool) or int(n_iter) != n_iter or n_iter < 0:
        raise ValueError(f"n_iter must be a non-negative integer, got {n_iter!r}")
    if not np.isfinite(psf).all() or psf.min() < 0 or psf.sum() <= 0:
        raise ValueError("psf must be finite, non-negative and not all zero")


def _rl_update(estimate, observed, blurred, convolve_mirrored, eps):
    # Richardson-Lucy: x <- x * H^T (y / H x); a ratio over a vanishing blur is set to 0, not inf.
    ratio = np.where(blurred > eps, observed / np.maximum(blurred, eps), 0.0)
    return estimate * convolve_mirrored(ratio)


def richardson_lucy(
    stack,
    psf: np.ndarray,
    n_iter: int = 30,
    *,
    workers: int | None = None,
    progress: ProgressCallback = None,
    history: list | None = None,
):
    """Richardson-Lucy deconvolution of a focal stack with its focal-stack PSF.

    Parameters
    ----------
    stack : Volume or ndarray (Z, Y, X)
        Focal stack, non-negative (negative values are clipped to 0).
    psf : ndarray
        From :func:`focal_stack_psf` (odd sizes, centred), normalised to unit sum.
    n_iter : int
        Iterations (0 returns the flat start estimate's first blur-consistent form: the input mean).
    workers : int, optional
        Threads for scipy.fft (default: all cores).
    progress : callable, optional
        ``progress(done, total, message)`` after each iteration; raise ``Cancelled`` to stop.
    history : list, optional
        If given, the relative change ``||x_k - x_{k-1}|| / ||x_k||`` of each iteration is appended.

    Returns
    -------
    Volume or ndarray
        Same type as ``stack``: the non-negative z-stack, float32.

    Notes
    -----
    ``x_{k+1} = x_k . H^T (y / (H x_k))`` (Richardson 1972; Lucy 1974) with H the 3D convolution by
    the PSF and H^T the convolution by its mirror image. Multiplicative updates keep x >= 0; the
    PSF's unit sum keeps total flux. Accumulation is float64.
    """
    volume = stack if isinstance(stack, Volume) else None
    observed = np.asarray(volume.data if volume is not None else stack, dtype=np.float64)
    psf = np.asarray(psf, dtype=np.float64)
    _validate(observed, psf, n_iter)
    if not np.isfinite(observed).all():
        raise ValueError("stack contains NaN or inf; expected finite values")
    observed = np.clip(observed, 0.0, None)
    convolve = FFTConvolver(psf / psf.sum(), workers=workers)
    scale = float(observed.max()) if observed.size else 0.0
    eps = max(scale, 1e-30) * 1e-12
    estimate = np.full(observed.shape, observed.mean() if observed.size else 0.0)
    n_iter = int(n_iter)
    for k in range(n_iter):
        report(progress, k, n_iter, "deconvolve: Richardson-Lucy iterations")
        blurred = convolve(estimate)
        updated = _rl_update(estimate, observed, blurred, lambda r: convolve(r, mirrored=True), eps)
        updated = np.clip(updated, 0.0, None)
        if history is not None:
            history.append(float(np.linalg.norm(updated - estimate) / max(np.linalg.norm(updated), 1e-300)))
        estimate = updated
    report(progress, n_iter, n_iter, "deconvolve: Richardson-Lucy iterations")
    result = estimate.astype(np.float32)
    if volume is not None:
        return Volume(result, volume.grid, kind="z-stack")
    return result


def richardson_lucy_dask(
    stack,
    psf: np.ndarray,
    n_iter: int = 30,
    *,
    chunks: tuple[int, int] = (128, 128),
    progress: ProgressCallback = None,
    client=None,
):
    """Chunked Richardson-Lucy for stacks larger than memory; equal to :func:`richardson_lucy`.

    The stack is split into lateral tiles (all planes in each); every convolution is a dask
    ``map_overlap`` whose halo is the PSF's half width (derived from the PSF, not guessed) with a
    zero boundary, which is exactly the linear convolution of the in-memory version. Each iteration
    is persisted, so memory holds a few tiles' worth of work, not the graph of every iteration.

    Parameters
    ----------
    stack : Volume, ndarray or dask array (Z, Y, X)
    chunks : (ny, nx)
        Lateral tile size; tiles smaller than the PSF half width are widened by dask.
    client : dask.distributed.Client, optional
        Persist and compute on this cluster.

    Returns
    -------
    Volume or ndarray
        float32; a numpy array (or Volume) computed from the chunked graph.
    """
    import dask.array as da

    volume = stack if isinstance(stack, Volume) else None
    data = volume.data if volume is not None else stack
    psf = np.asarray(psf, dtype=np.float64)
    _validate(data if hasattr(data, "ndim") else np.asarray(data), psf, n_iter)
    half = tuple(n // 2 for n in psf.shape)
    ny, nx = (int(c) for c in chunks)
    if ny < 1 or nx < 1:
        raise ValueError(f"chunks must be two positive tile sizes (ny, nx), got {chunks!r}")
    # dask widens tiles smaller than the halo (the PSF half width) itself
    observed = da.asarray(data).astype(np.float64).rechunk((data.shape[0], ny, nx))
    observed = da.clip(observed, 0.0, None)
    if client is not None:
        observed = client.persist(observed)
    else:
        observed = observed.persist()
    convolve = FFTConvolver(psf / psf.sum(), workers=1)
    scale = float(observed.max().compute()) if observed.size else 0.0
    eps = max(scale, 1e-30) * 1e-12
    mean = float(observed.mean().compute()) if observed.size else 0.0
    estimate = da.full(observed.shape, mean, chunks=observed.chunks, dtype=np.float64)
    # a halo wider than the array holds only zeros beyond it: n - 1 is then already exact
    depth = {0: 0, 1: min(half[1], max(observed.shape[1] - 1, 0)), 2: min(half[2], max(observed.shape[2] - 1, 0))}

    def blur(block):
        # the axis-0 PSF extent is handled inside the block (all planes present, zero boundary)
        return convolve(block)

    def blur_mirrored(block):
        return convolve(block, mirrored=True)

    n_iter = int(n_iter)
    for k in range(n_iter):
        report(progress, k, n_iter, "deconvolve: Richardson-Lucy iterations (dask)")
        blurred = estimate.map_overlap(blur, depth=depth, boundary=0, dtype=np.float64)
        ratio = da.where(blurred > eps, observed / da.maximum(blurred, eps), 0.0)
        correction = ratio.map_overlap(blur_mirrored, depth=depth, boundary=0, dtype=np.float64)
        estimate = da.clip(estimate * correction, 0.0, None)
        estimate = client.persist(estimate) if client is not None else estimate.persist()
    report(progress, n_iter, n_iter, "deconvolve: Richardson-Lucy iterations (dask)")
    if client is not None:
        result = client.compute(estimate.astype(np.float32)).result()
    else:
        result = estimate.astype(np.float32).compute()
    if volume is not None:
        return Volume(np.asarray(result), volume.grid, kind="z-stack")
    return np.asarray(result)
