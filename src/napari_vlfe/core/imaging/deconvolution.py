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

from napari_vlfe.core.cluster import persist_and_wait
from napari_vlfe.core.grid import Volume, VolumeGrid
from napari_vlfe.core.imaging._projector import hat_weights
from napari_vlfe.core.imaging.lightfield import LightField
from napari_vlfe.core.progress import ProgressCallback, report

__all__ = ["focal_stack_psf", "richardson_lucy", "richardson_lucy_dask", "richardson_lucy_planes_dask", "FFTConvolver"]


def focal_stack_psf(lightfield: LightField, grid: VolumeGrid, supersample: int = 1) -> np.ndarray:
    """Focal stack of a point source, normalised to unit sum, shape (2Z - 1, 2R + 1, 2R + 1).

    The point sits on the optical axis at the middle plane of a grid with the spacing of ``grid``;
    R covers the widest defocus blur, ``(Z - 1) dz max|slope| / dx`` pixels, plus one lenslet.

    Notes
    -----
    A point on the axis lights exactly the central lenslet's rays (one per direction), so the focal
    stack of its light field is a sum over directions: plane dz is
    ``sum_{v,u} a_vu P_y[v, u, y] P_x[v, u, x] / sum(a)`` with
    ``P_x[v, u, x] = hat((dz slope_x[v, u] - x) / d)`` the refocusing weights of the central
    lenslet (the 2D sine condition: the x shift depends on v too) and a the pupil mask. This equals projecting the point with
    :func:`~.forward.project_volume` and refocusing it with :func:`~.refocus.focal_stack` (a test
    checks it) at a cost of O(Z U X) instead of O(Z U^2 S^2 X).
    """
    n_z = grid.shape[0]
    dz, _, dx = grid.spacing_um
    slope_y, slope_x = lightfield.slopes()
    tan_max = float(max(np.max(np.abs(slope_x)), np.max(np.abs(slope_y))))
    # the widest defocus shift, plus the refocusing hat (one lenslet = supersample pixels)
    radius_px = int(math.ceil((n_z - 1) * dz * tan_max / dx)) + supersample
    d = lightfield.lenslet_spacing_um
    axis = (np.arange(2 * radius_px + 1) - radius_px) * (d / supersample)
    aperture = lightfield.aperture.astype(np.float64)
    # Away from the borders of the lenslet array every output pixel is reached by one ray of each
    # direction (the hat weights over s sum to 1), so the refocusing count is the pupil's size: the
    # PSF is that of an unbounded lenslet array, the shift-invariant kernel deconvolution assumes.
    # With supersampling the hats are a lenslet wide, so the count is the same for every pixel of
    # the finer grid (its sub-lenslet phase does not matter).
    count = aperture.sum()
    # float32 storage, each plane computed in float64; normalised in place (no full-size copies)
    psf = np.empty((2 * n_z - 1, axis.size, axis.size), dtype=np.float32)
    for k, delta_z in enumerate((np.arange(2 * n_z - 1) - (n_z - 1)) * dz):
        # weights of the central lenslet's rays (x0 = 0) on the output axis
        px = hat_weights(delta_z * slope_x, axis, width=d)  # (V, U, X), the refocusing hat of one lenslet
        py = hat_weights(delta_z * slope_y, axis, width=d)  # (V, U, Y)
        psf[k] = np.clip(np.einsum("vu,vuy,vux->yx", aperture, py, px, optimize=True) / count, 0, None)
    psf /= np.float32(psf.sum(dtype=np.float64))
    return psf


class FFTConvolver:
    """Linear ('same'-size, zero boundary) 3D convolution with a fixed PSF, its transform cached per shape.

    The FFT length per axis is ``N + (M - 1) / 2`` (N data, M kernel), not ``N + M - 1``: for the
    'same' window of a centred kernel the wrapped-around part of a circular convolution of that
    length falls only on the discarded samples, so the result is the linear convolution, with up
    to 3x fewer samples per transform when the kernel is as large as the data.
    """

    def __init__(self, psf: np.ndarray, workers: int | None = None, dtype=np.float64):
        self.dtype = np.dtype(dtype)
        if self.dtype not in (np.float32, np.float64):
            raise ValueError(f"dtype must be float32 or float64, got {dtype}")
        psf = np.array(psf, dtype=self.dtype)  # a copy, normalised to unit sum in place
        if psf.ndim != 3 or any(n % 2 == 0 for n in psf.shape):
            raise ValueError(f"psf must be 3D with odd sizes (centred), got shape {psf.shape}")
        psf /= psf.dtype.type(psf.sum(dtype=np.float64))
        self.psf = psf
        mirror = psf[::-1, ::-1, ::-1]
        # a point-symmetric PSF (every focal-stack PSF is) is its own mirror: one transform serves both
        difference = mirror - psf
        np.abs(difference, out=difference)
        self.symmetric = bool(difference.max() <= 1e-5 * float(psf.max() or 1.0))
        del difference
        self.mirror = psf if self.symmetric else mirror.copy()
        self.workers = workers if workers is not None else -1
        self._cache: dict[tuple, tuple] = {}

    @property
    def half(self) -> tuple[int, int, int]:
        return tuple(n // 2 for n in self.psf.shape)

    def _transforms(self, shape):
        if shape not in self._cache:
            full = tuple(sp_fft.next_fast_len(s + p // 2, real=True) for s, p in zip(shape, self.psf.shape))
            h = sp_fft.rfftn(self.psf, s=full, workers=self.workers)
            h_mirror = h if self.symmetric else sp_fft.rfftn(self.mirror, s=full, workers=self.workers)
            self._cache[shape] = (full, h, h_mirror)
        return self._cache[shape]

    def __call__(self, volume: np.ndarray, mirrored: bool = False) -> np.ndarray:
        shape = volume.shape
        full, h, h_mirror = self._transforms(shape)
        spectrum = sp_fft.rfftn(np.asarray(volume, dtype=self.dtype), s=full, workers=self.workers)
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
    if not np.issubdtype(psf.dtype, np.number) or not np.isfinite(psf).all() or psf.min() < 0 or psf.sum() <= 0:
        raise ValueError("psf must be finite, non-negative and not all zero")


def boundary_padding(psf: np.ndarray, share: float = 0.995) -> tuple[int, int, int]:
    """Per axis, the half width of the centred window that holds ``share`` of the PSF's light: how
    far beyond the stack the extended estimate reaches (light from farther out is negligible)."""
    psf = np.asarray(psf, dtype=np.float64)
    total = psf.sum()
    pad = []
    for axis in range(3):
        marginal = psf.sum(axis=tuple(a for a in range(3) if a != axis))
        c = marginal.size // 2
        held = np.array([marginal[c - r:c + r + 1].sum() for r in range(c + 1)])
        pad.append(int(np.argmax(held >= share * total)) if total > 0 else 0)
    return tuple(pad)


def _extension(shape, psf: np.ndarray, boundary: str):
    """How far the estimate extends beyond the stack per axis under ``boundary`` (see
    :func:`richardson_lucy`), the stack's slices inside the extended estimate, and its shape."""
    pad = {"extended": boundary_padding(psf), "lateral": (0,) + boundary_padding(psf)[1:]}.get(boundary, (0, 0, 0))
    inner = tuple(slice(p, p + n) for p, n in zip(pad, shape))
    return pad, inner, tuple(n + 2 * p for n, p in zip(shape, pad))


def richardson_lucy(
    stack,
    psf: np.ndarray,
    n_iter: int = 30,
    *,
    workers: int | None = None,
    precision: str = "float32",
    progress: ProgressCallback = None,
    history: list | None = None,
    boundary: str = "lateral",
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
    precision : {"float32", "float64"}
        Arithmetic of the FFTs and updates; float32 is about twice as fast and agrees with float64
        to ~1e-4 relative (tested). Flux sums are always float64.
    progress : callable, optional
        ``progress(done, total, message)`` after each iteration; raise ``Cancelled`` to stop.
    history : list, optional
        If given, the relative change ``||x_k - x_{k-1}|| / ||x_k||`` of each iteration is appended.
    boundary : {"lateral", "extended", "zero"}
        "lateral" (default): the estimate extends beyond the stack's lateral faces by the half width
        that holds 99.5 % of the PSF's light (:func:`boundary_padding`), only the measured voxels are
        compared, and the update is normalised by ``H^T M`` over them (Bertero & Boccacci 2005), so
        light from a sample that continues past the field of view is not piled onto the volume's
        sides (the bright frame). "extended": the same on the axial faces too, for a sample that
        continues above and below the stack (on GUV it widens the ring by 1 um against napari-LF's
        reconstruction: a stack of few planes does not hold the extension). "zero": the object is
        taken as zero outside the stack.

    Returns
    -------
    Volume or ndarray
        Same type as ``stack``: the non-negative z-stack, float32.

    Notes
    -----
    ``x_{k+1} = x_k . H^T (M y / (H x_k)) / H^T M`` (Richardson 1972; Lucy 1974) with H the 3D
    convolution by the PSF, H^T the convolution by its mirror image and M the measured region (all
    of it with ``boundary="zero"``, where ``H^T M = 1``). Multiplicative updates keep x >= 0.
    """
    if precision not in ("float32", "float64"):
        raise ValueError(f"precision must be 'float32' or 'float64', got {precision!r}")
    dtype = np.dtype(precision)
    volume = stack if isinstance(stack, Volume) else None
    observed = np.asarray(volume.data if volume is not None else stack)
    psf = np.asarray(psf)
    _validate(observed, psf, n_iter)
    if not np.isfinite(observed).all():
        raise ValueError("stack contains NaN or inf; expected finite values")
    if boundary not in ("lateral", "extended", "zero"):
        raise ValueError(f"boundary must be 'lateral', 'extended' or 'zero', got {boundary!r}")
    observed = np.clip(observed.astype(dtype), 0.0, None)
    convolve = FFTConvolver(psf, workers=workers, dtype=dtype)
    scale = float(observed.max()) if observed.size else 0.0
    # relative guard, well above float32's smallest normal number
    eps = max(scale, 1e-30) * (1e-7 if dtype == np.float32 else 1e-12)
    mean = float(observed.mean(dtype=np.float64)) if observed.size else 0.0
    pad, inner, extended = _extension(observed.shape, psf, boundary)
    if boundary != "zero":
        measured = np.zeros(extended, dtype=dtype)
        measured[inner] = 1.0
        # H^T M: how much of each voxel's light lands on measured voxels; voxels (almost) no
        # measurement sees keep their value instead of a division by ~0
        sensitivity = convolve(measured, mirrored=True)
        sensitivity = np.where(sensitivity > 1e-3, sensitivity, np.inf).astype(dtype)
    estimate = np.full(extended, mean, dtype=dtype)
    ratio = np.zeros(extended, dtype=dtype)
    n_iter = int(n_iter)
    for k in range(n_iter):
        report(progress, k, n_iter, "deconvolve: Richardson-Lucy iterations")
        blurred = convolve(estimate)[inner]
        # a ratio over a vanishing blur is set to 0, not inf
        ratio[inner] = np.where(blurred > eps, observed / np.maximum(blurred, eps), 0.0)
        correction = convolve(ratio, mirrored=True)
        if boundary != "zero":
            correction = correction / sensitivity
        updated = np.clip(estimate * correction, 0.0, None).astype(dtype, copy=False)
        if history is not None:
            history.append(float(np.linalg.norm(updated[inner] - estimate[inner])
                                 / max(np.linalg.norm(updated[inner]), 1e-300)))
        estimate = updated
    report(progress, n_iter, n_iter, "deconvolve: Richardson-Lucy iterations")
    result = np.ascontiguousarray(estimate[inner], dtype=np.float32)
    if volume is not None:
        return Volume(result, volume.grid, kind="z-stack")
    return result


def richardson_lucy_dask(
    stack,
    psf: np.ndarray,
    n_iter: int = 30,
    *,
    chunks: tuple[int, int] = (128, 128),
    precision: str = "float32",
    progress: ProgressCallback = None,
    client=None,
    boundary: str = "lateral",
):
    """Richardson-Lucy over lateral tiles with dask (locally or on a ``distributed`` cluster); equal to
    :func:`richardson_lucy` (with the same ``boundary``).

    The stack is split into lateral tiles (all planes in each); every convolution is a dask
    ``map_overlap`` whose halo is the PSF's half width (derived from the PSF, not guessed) with a
    zero boundary, which is exactly the linear convolution of the in-memory version. Each iteration
    is persisted, so the graph does not grow with the iterations; but a persisted iteration holds the
    whole estimate (all tiles) in memory, and the result is returned as numpy: the working set is the
    whole stack, not a tile. A stack larger than memory does not run out of core here yet.

    Parameters
    ----------
    stack : Volume, ndarray or dask array (Z, Y, X)
    chunks : (ny, nx)
        Lateral tile size; tiles smaller than the PSF half width are widened by dask.
    precision : {"float32", "float64"}
        As in :func:`richardson_lucy`.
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
    psf = np.asarray(psf)
    _validate(data if hasattr(data, "ndim") else np.asarray(data), psf, n_iter)
    if precision not in ("float32", "float64"):
        raise ValueError(f"precision must be 'float32' or 'float64', got {precision!r}")
    dtype = np.dtype(precision)
    half = tuple(n // 2 for n in psf.shape)
    ny, nx = (int(c) for c in chunks)
    if ny < 1 or nx < 1:
        raise ValueError(f"chunks must be two positive tile sizes (ny, nx), got {chunks!r}")
    # dask widens tiles smaller than the halo (the PSF half width) itself
    observed = da.asarray(data).astype(dtype).rechunk((data.shape[0], ny, nx))
    observed = da.clip(observed, 0.0, None)
    observed = persist_and_wait(observed, client)
    convolve = FFTConvolver(psf, workers=1, dtype=dtype)
    scale = float(observed.max().compute()) if observed.size else 0.0
    eps = max(scale, 1e-30) * (1e-7 if dtype == np.float32 else 1e-12)
    mean = float(observed.mean(dtype=np.float64).compute()) if observed.size else 0.0
    if boundary not in ("lateral", "extended", "zero"):
        raise ValueError(f"boundary must be 'lateral', 'extended' or 'zero', got {boundary!r}")
    shape = observed.shape
    pad, inner, _ = _extension(shape, psf, boundary)
    if boundary != "zero":
        # the estimate extends half a PSF beyond the stack; only measured voxels are compared
        # an axis held in one tile stays in one tile (no halo exchange), others keep the tile size
        tiles = tuple(n + 2 * q if len(c) == 1 else t
                      for n, q, c, t in zip(shape, pad, observed.chunks, (shape[0], ny, nx)))
        observed = da.pad(observed, [(q, q) for q in pad], mode="constant").rechunk(tiles)
        measured = da.pad(da.ones(shape, chunks=(shape[0], ny, nx), dtype=dtype),
                          [(q, q) for q in pad], mode="constant").rechunk(observed.chunks)
        observed = persist_and_wait(observed, client)
    estimate = da.full(observed.shape, mean, chunks=observed.chunks, dtype=dtype)
    # A halo wider than the array holds only zeros beyond it: n - 1 is then already exact. Along an
    # axis held in one chunk no halo is needed at all: the FFT's own zero padding is the boundary.
    depth = {0: 0}
    for axis in (1, 2):
        single = len(observed.chunks[axis]) == 1
        depth[axis] = 0 if single else min(half[axis], max(observed.shape[axis] - 1, 0))

    def blur(block):
        # the axis-0 PSF extent is handled inside the block (all planes present, zero boundary)
        return convolve(block)

    def blur_mirrored(block):
        return convolve(block, mirrored=True)

    if boundary != "zero":
        sensitivity = measured.map_overlap(blur_mirrored, depth=depth, boundary=0, dtype=dtype)
        sensitivity = da.where(sensitivity > 1e-3, sensitivity, np.inf).astype(dtype)
        sensitivity = persist_and_wait(sensitivity, client)
    n_iter = int(n_iter)
    for k in range(n_iter):
        report(progress, k, n_iter, "deconvolve: Richardson-Lucy iterations (dask)")
        blurred = estimate.map_overlap(blur, depth=depth, boundary=0, dtype=dtype)
        ratio = da.where(blurred > eps, observed / da.maximum(blurred, eps), 0.0).astype(dtype)
        if boundary != "zero":
            ratio = ratio * measured  # outside the stack nothing was measured
        correction = ratio.map_overlap(blur_mirrored, depth=depth, boundary=0, dtype=dtype)
        if boundary != "zero":
            correction = correction / sensitivity
        estimate = da.clip(estimate * correction, 0.0, None).astype(dtype)
        estimate = persist_and_wait(estimate, client)
    report(progress, n_iter, n_iter, "deconvolve: Richardson-Lucy iterations (dask)")
    estimate = estimate[inner]
    if client is not None:
        result = client.compute(estimate.astype(np.float32)).result()
    else:
        result = estimate.astype(np.float32).compute()
    if volume is not None:
        return Volume(np.asarray(result), volume.grid, kind="z-stack")
    return np.asarray(result)


def _plane_spectra(volume: np.ndarray, shape) -> np.ndarray:
    """Lateral 2D spectra of every plane (complex64 for float32 input)."""
    return sp_fft.rfft2(np.asarray(volume, dtype=np.float32), s=shape, axes=(1, 2), workers=1)


def _convolve_planes(volume, kernel_spectra, z0, z1, shape, half, out_shape):
    """Planes ``z0:z1`` of the linear 3D 'same' convolution of ``volume`` with a kernel given as its
    planes' lateral spectra: every output plane sums, over the input planes, one product of spectra."""
    n_z, k_z = volume.shape[0], kernel_spectra.shape[0]
    spectra = _plane_spectra(volume, shape)
    out = np.empty((z1 - z0, *spectra.shape[1:]), dtype=np.complex64)
    for z in range(z0, z1):
        k = z - np.arange(n_z) + half[0]  # kernel plane meeting each input plane
        valid = (k >= 0) & (k < k_z)
        out[z - z0] = np.einsum("kyx,kyx->yx", kernel_spectra[k[valid]], spectra[valid])
    planes = sp_fft.irfft2(out, s=shape, axes=(1, 2), workers=1)
    return np.ascontiguousarray(planes[:, half[1]:half[1] + out_shape[1], half[2]:half[2] + out_shape[2]],
                                dtype=np.float32)


def richardson_lucy_planes_dask(stack, psf: np.ndarray, n_iter: int = 30, *, planes_per_chunk: int = 8,
                                client=None, boundary: str = "lateral", progress: ProgressCallback = None):
    """:func:`richardson_lucy` with the planes as chunks: for a PSF as wide as the stack's planes.

    Lateral tiles need halos of the PSF's half width; when that is as large as the plane (the fast
    mode's PSF spans every defocus of the depth range) they cannot split the work, so this splits
    it by planes instead. Each task makes one chunk of output planes from the whole (small, one
    voxel per lenslet) stack: the lateral 2D spectra of its planes and, per output plane, the sum
    over input planes of their product with the PSF's plane spectra (the z direction summed
    directly, the lateral plane by FFT). A worker holds the stack, its planes' spectra and the
    PSF's, never the padded 3D transforms of the in-memory version; the cost is Z^2 plane products
    per convolution instead of one 3D FFT, so it is slower on one machine.

    Parameters
    ----------
    stack : Volume, ndarray or dask array (Z, Y, X)
    psf : ndarray
        As in :func:`richardson_lucy` (float32 arithmetic).
    planes_per_chunk : int
        Output planes per task.
    client : distributed.Client, optional
        Default: the client this process made current, if any; else the threaded scheduler.
    boundary : {"lateral", "extended", "zero"}
        As in :func:`richardson_lucy`.

    Returns
    -------
    Volume or ndarray
        float32, equal to :func:`richardson_lucy` within float32 rounding (tested).

    Notes
    -----
    ``(h * x)[z] = sum_{z'} F^-1( F(h[z - z']) F(x[z']) )`` with F the lateral 2D transform, then the
    Richardson-Lucy update of :func:`richardson_lucy`.
    """
    import dask
    import dask.array as da

    from napari_vlfe.core.cluster import current_client

    client = current_client(client)
    volume = stack if isinstance(stack, Volume) else None
    data = volume.data if volume is not None else stack
    psf = np.asarray(psf)
    _validate(data if hasattr(data, "ndim") else np.asarray(data), psf, n_iter)
    if isinstance(planes_per_chunk, bool) or int(planes_per_chunk) != planes_per_chunk or planes_per_chunk < 1:
        raise ValueError(f"planes_per_chunk must be a positive integer, got {planes_per_chunk!r}")
    if boundary not in ("lateral", "extended", "zero"):
        raise ValueError(f"boundary must be 'lateral', 'extended' or 'zero', got {boundary!r}")
    convolver = FFTConvolver(psf, workers=1, dtype=np.float32)  # normalised and checked for symmetry
    half = convolver.half
    observed = np.clip(np.asarray(client.compute(da.asarray(data)).result() if client is not None and
                                  isinstance(data, da.Array) else np.asarray(data), dtype=np.float32), 0.0, None)
    if not np.isfinite(observed).all():
        raise ValueError("stack contains NaN or inf; expected finite values")
    scale = float(observed.max()) if observed.size else 0.0
    eps = max(scale, 1e-30) * 1e-7
    mean = float(observed.mean(dtype=np.float64)) if observed.size else 0.0
    pad, inner, extended = _extension(observed.shape, psf, boundary)
    shape = tuple(sp_fft.next_fast_len(s + p // 2, real=True) for s, p in zip(extended[1:], psf.shape[1:]))
    spectra = sp_fft.rfft2(convolver.psf, s=shape, axes=(1, 2), workers=-1).astype(np.complex64)
    mirror = spectra if convolver.symmetric else sp_fft.rfft2(convolver.mirror, s=shape, axes=(1, 2),
                                                               workers=-1).astype(np.complex64)

    def share(value):
        # the PSF's spectra go to every worker once, as one future each task names
        return client.scatter(value, broadcast=True, hash=False) if client is not None else dask.delayed(value)

    kernel = share(spectra)
    kernel_mirror = kernel if mirror is spectra else share(mirror)
    bounds = [(z0, min(extended[0], z0 + int(planes_per_chunk))) for z0 in range(0, extended[0], int(planes_per_chunk))]
    task = dask.delayed(_convolve_planes, pure=True)

    def convolve(whole, mirrored=False):
        parts = [da.from_delayed(task(whole, kernel_mirror if mirrored else kernel, z0, z1, shape, half, extended),
                                 shape=(z1 - z0, *extended[1:]), dtype=np.float32) for z0, z1 in bounds]
        return da.concatenate(parts)

    def persist(array):
        return persist_and_wait(array, client)

    def one_chunk(array):
        # the whole (small) stack as one block: every output task reads all planes
        return persist(array.rechunk(extended))

    observed_ext = np.zeros(extended, dtype=np.float32)
    observed_ext[inner] = observed
    measured_np = np.zeros(extended, dtype=np.float32)
    measured_np[inner] = 1.0
    # the focal stack is the size of one plane's spectra: persisted once as blocks of planes
    obs = persist(da.from_array(observed_ext, chunks=(int(planes_per_chunk), *extended[1:])))
    measured = persist(da.from_array(measured_np, chunks=(int(planes_per_chunk), *extended[1:])))
    if boundary != "zero":
        sensitivity = convolve(measured, mirrored=True)
        sensitivity = persist(da.where(sensitivity > 1e-3, sensitivity, np.inf).astype(np.float32))
    estimate = one_chunk(da.full(extended, mean, dtype=np.float32, chunks=extended))
    n_iter = int(n_iter)
    for k in range(n_iter):
        report(progress, k, n_iter, "deconvolve: Richardson-Lucy iterations (planes as chunks)")
        blurred = convolve(estimate)
        # persisted and held by name until the estimate that reads it is computed: a graph names
        # persisted futures by key only, and a dropped future is released (lost dependencies)
        ratio = one_chunk(da.where((blurred > eps) & (measured > 0), obs / da.maximum(blurred, eps),
                                   np.float32(0)).astype(np.float32))
        correction = convolve(ratio, mirrored=True)
        if boundary != "zero":
            correction = correction / sensitivity
        estimate = one_chunk(da.clip(estimate * correction, 0.0, None).astype(np.float32))
    report(progress, n_iter, n_iter, "deconvolve: Richardson-Lucy iterations (planes as chunks)")
    result = estimate[inner]
    result = np.asarray(client.compute(result).result() if client is not None else result.compute(), dtype=np.float32)
    if volume is not None:
        return Volume(result, volume.grid, kind="z-stack")
    return result
