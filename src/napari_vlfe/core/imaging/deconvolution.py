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
from napari_vlfe.core.imaging.rl import inverse_sensitivity, ratio_floor, richardson_lucy_loop, rl_update
from napari_vlfe.core.progress import ProgressCallback
from napari_vlfe.core.threads import current_threads

__all__ = ["focal_stack_psf", "richardson_lucy", "richardson_lucy_dask", "richardson_lucy_planes_dask",
           "boundary_padding", "BOUNDARIES"]


def focal_stack_psf(lightfield: LightField, grid: VolumeGrid, supersample: int = 1, progress=None) -> np.ndarray:
    """Focal stack of a point source, normalised to unit sum, shape (2Z - 1, 2R + 1, 2R + 1).

    The point sits on the optical axis at the middle plane of a grid with the spacing of ``grid``;
    R covers the widest defocus blur, ``(Z - 1) dz max|slope| / dx`` pixels, plus one lenslet.
    ``progress(done, total, message)`` is called after each plane (a callback that raises stops it:
    a cancel in the dock lands within one plane).

    Notes
    -----
    A point on the axis lights exactly the central lenslet's rays (one per direction), so the focal
    stack of its light field is a sum over directions: plane dz is
    ``sum_{v,u} a_vu P_y[v, u, y] P_x[v, u, x] / sum(a)`` with
    ``P_x[v, u, x] = hat((dz slope_x[v, u] - x) / d)`` the refocusing weights of the central
    lenslet (the 2D sine condition: the x shift depends on v too) and a the pupil mask. This equals projecting the point with
    :func:`~.forward.project_volume` and refocusing it with :func:`~.refocus.focal_stack` (a test
    checks it) at a cost of O(Z U X) instead of O(Z U^2 S^2 X).

    References
    ----------
    .. [1] M. Broxton et al., "Wave optics theory and 3-D deconvolution for the light field microscope",
       Opt. Express 21, 25418 (2013) (the ray model's PSF as its geometric limit).

    Examples
    --------
    >>> import numpy as np
    >>> from napari_vlfe.core import focal_stack, paper_60x_setup, synthetic_microsphere_sample
    >>> sample = synthetic_microsphere_sample(paper_60x_setup().imaging, (16, 16), seed=None)
    >>> grid = focal_stack(sample.lightfield, np.linspace(-10, 10, 5)).grid
    >>> psf = focal_stack_psf(sample.lightfield, grid)
    >>> psf.shape[0], round(float(psf.sum()), 6)  # 2Z - 1 planes, unit sum
    (9, 1.0)
    >>> bool(np.allclose(psf, psf[::-1, ::-1, ::-1], atol=1e-7))  # point-symmetric
    True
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
        if progress is not None:
            progress(k + 1, psf.shape[0], f"PSF plane {k + 1} of {psf.shape[0]}")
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
        self.workers = workers if workers is not None else current_threads()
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


def _validate(stack, psf: np.ndarray, n_iter: int, precision: str, boundary: str) -> np.dtype:
    """Every deconvolution's arguments, checked at the top; returns the arithmetic's dtype."""
    if stack.ndim != 3:
        raise ValueError(f"stack must be 3D (Z, Y, X), got shape {stack.shape}")
    if psf.ndim != 3:
        raise ValueError(f"psf must be 3D, got shape {psf.shape}")
    if isinstance(n_iter, bool) or int(n_iter) != n_iter or n_iter < 0:
        raise ValueError(f"n_iter must be a non-negative integer, got {n_iter!r}")
    if not np.issubdtype(psf.dtype, np.number) or not np.isfinite(psf).all() or psf.min() < 0 or psf.sum() <= 0:
        raise ValueError("psf must be finite, non-negative and not all zero")
    if precision not in ("float32", "float64"):
        raise ValueError(f"precision must be 'float32' or 'float64', got {precision!r}")
    if boundary not in BOUNDARIES:
        raise ValueError(f"boundary must be 'lateral', 'extended' or 'zero', got {boundary!r}")
    return np.dtype(precision)


#: how the estimate meets the stack's faces (:func:`richardson_lucy`'s ``boundary``)
BOUNDARIES = ("lateral", "extended", "zero")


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


def _in_stack_form(stack, result):
    """The result in the form the stack came in: a Volume (the stack's grid) or a bare array."""
    if isinstance(stack, Volume):
        return Volume(result, stack.grid, kind="z-stack")
    return result


def richardson_lucy(
    stack,
    psf: np.ndarray,
    n_iter: int = 30,
    *,
    workers: int | None = None,
    precision: str = "float32",
    boundary: str = "lateral",
    progress: ProgressCallback = None,
):
    """Richardson-Lucy deconvolution of a focal stack with its focal-stack PSF.

    Parameters
    ----------
    stack : Volume or ndarray (Z, Y, X)
        Focal stack, non-negative (negative values are clipped to 0).
    psf : ndarray
        From :func:`focal_stack_psf` (odd sizes, centred), normalised to unit sum.
    n_iter : int
        Iterations (0 returns the flat start estimate: the input mean).
    workers : int, optional
        Threads for scipy.fft (default: all cores).
    precision : {"float32", "float64"}
        Arithmetic of the FFTs and updates; float32 is about twice as fast and agrees with float64
        to ~1e-4 relative (tested). Flux sums are always float64.
    boundary : {"lateral", "extended", "zero"}
        "lateral" (default): the estimate extends beyond the stack's lateral faces by the half width
        that holds 99.5 % of the PSF's light (:func:`boundary_padding`), only the measured voxels are
        compared, and the update is normalised by ``H^T M`` over them (Bertero & Boccacci 2005), so
        light from a sample that continues past the field of view is not piled onto the volume's
        sides (the bright frame). "extended": the same on the axial faces too, for a sample that
        continues above and below the stack (on GUV it widens the ring by 1 um against napari-LF's
        reconstruction: a stack of few planes does not hold the extension). "zero": the object is
        taken as zero outside the stack.
    progress : callable, optional
        ``progress(done, total, message)`` before each iteration; raise ``Cancelled`` to stop.

    Returns
    -------
    Volume or ndarray
        Same type as ``stack``: the non-negative z-stack, float32.

    Notes
    -----
    ``x_{k+1} = x_k . H^T (M y / (H x_k)) / H^T M`` (Richardson 1972; Lucy 1974) with H the 3D
    convolution by the PSF, H^T the convolution by its mirror image and M the measured region (all
    of it with ``boundary="zero"``, where ``H^T M`` is taken as 1). Multiplicative updates keep
    x >= 0; the loop, its guards and the rule for voxels no measurement sees are
    :mod:`~napari_vlfe.core.imaging.rl`'s, shared with every other deconvolution here.

    References
    ----------
    .. [1] W. H. Richardson, J. Opt. Soc. Am. 62, 55-59 (1972); L. B. Lucy, Astron. J. 79, 745 (1974).
    .. [2] M. Bertero and P. Boccacci, Astron. Astrophys. 437, 369-374 (2005).

    Examples
    --------
    A point blurred by a Gaussian PSF comes back sharper:

    >>> import numpy as np
    >>> from scipy.ndimage import gaussian_filter
    >>> psf = np.zeros((5, 9, 9)); psf[2, 4, 4] = 1
    >>> psf = gaussian_filter(psf, 1.2)
    >>> truth = np.zeros((9, 21, 21)); truth[4, 10, 10] = 1
    >>> blurred = gaussian_filter(truth, 1.2)
    >>> sharp = richardson_lucy(blurred, psf, 30, boundary="zero")
    >>> bool(sharp[4, 10, 10] > 2 * blurred[4, 10, 10])
    True
    """
    observed = np.asarray(stack.data if isinstance(stack, Volume) else stack)
    psf = np.asarray(psf)
    dtype = _validate(observed, psf, n_iter, precision, boundary)
    if not np.isfinite(observed).all():
        raise ValueError("stack contains NaN or inf; expected finite values")
    observed = np.clip(observed.astype(dtype), 0.0, None)
    convolve = FFTConvolver(psf, workers=workers, dtype=dtype)
    floor = ratio_floor(observed.max() if observed.size else 0.0, dtype)
    mean = float(observed.mean(dtype=np.float64)) if observed.size else 0.0
    _, inner, extended = _extension(observed.shape, psf, boundary)
    inv_sensitivity = dtype.type(1)
    if boundary != "zero":
        measured = np.zeros(extended, dtype=dtype)
        measured[inner] = 1.0
        # H^T M: the share of each voxel's light that lands on measured voxels (1 for a fully seen one)
        inv_sensitivity = inverse_sensitivity(convolve(measured, mirrored=True).astype(dtype))
        del measured
    ratio = np.zeros(extended, dtype=dtype)

    def blur(estimate):
        return convolve(estimate)[inner]

    def update(estimate, ratio_inner):
        ratio[inner] = ratio_inner  # 0 beyond the stack: nothing was measured there
        return rl_update(estimate, convolve(ratio, mirrored=True), inv_sensitivity).astype(dtype, copy=False)

    estimate = richardson_lucy_loop(np.full(extended, mean, dtype=dtype), observed, int(n_iter), blur=blur,
                                    update=update, floor=floor, progress=progress,
                                    message="deconvolve: Richardson-Lucy")
    return _in_stack_form(stack, np.ascontiguousarray(estimate[inner], dtype=np.float32))


def richardson_lucy_dask(
    stack,
    psf: np.ndarray,
    n_iter: int = 30,
    *,
    workers: int | None = None,
    precision: str = "float32",
    boundary: str = "lateral",
    progress: ProgressCallback = None,
    chunks: tuple[int, int] = (128, 128),
    client=None,
):
    """:func:`richardson_lucy` over lateral tiles with dask (locally or on a ``distributed`` cluster):
    the same keywords and the same result, as a dask array.

    The stack is split into lateral tiles (all planes in each); every convolution is a dask
    ``map_overlap`` whose halo is the PSF's half width (derived from the PSF, not guessed) with a
    zero boundary, which is exactly the linear convolution of the in-memory version. Each iteration
    is persisted, so the graph does not grow with the iterations; a persisted iteration holds the
    whole estimate (all tiles, spread over the workers). For a PSF as wide as the planes (the fast
    mode's), the halos are the planes: :func:`richardson_lucy_planes_dask` splits by planes instead.

    Parameters
    ----------
    stack : Volume, ndarray or dask array (Z, Y, X)
    psf, n_iter, precision, boundary, progress
        As in :func:`richardson_lucy`.
    workers : int, optional
        scipy.fft threads per tile task (default 1: the tasks are the parallelism).
    chunks : (ny, nx)
        Lateral tile size; tiles smaller than the PSF half width are widened by dask.
    client : dask.distributed.Client, optional
        Persist and compute on this cluster.

    Returns
    -------
    Volume or dask array
        Same type as ``stack`` (a Volume's data is the dask array): float32, persisted, equal to
        :func:`richardson_lucy`'s within float rounding (tested). ``np.asarray`` or ``.compute()``
        it, or write it block by block (``write_ome_zarr``).
    """
    import dask.array as da

    data = stack.data if isinstance(stack, Volume) else stack
    psf = np.asarray(psf)
    dtype = _validate(data if hasattr(data, "ndim") else np.asarray(data), psf, n_iter, precision, boundary)
    ny, nx = (int(c) for c in chunks)
    if ny < 1 or nx < 1:
        raise ValueError(f"chunks must be two positive tile sizes (ny, nx), got {chunks!r}")
    half = tuple(n // 2 for n in psf.shape)
    # dask widens tiles smaller than the halo (the PSF half width) itself
    observed = persist_and_wait(da.clip(da.asarray(data).astype(dtype).rechunk((data.shape[0], ny, nx)), 0.0, None),
                                client)
    convolve = FFTConvolver(psf, workers=1 if workers is None else workers, dtype=dtype)
    floor = ratio_floor(float(observed.max().compute()) if observed.size else 0.0, dtype)
    mean = float(observed.mean(dtype=np.float64).compute()) if observed.size else 0.0
    shape = observed.shape
    pad, inner, _ = _extension(shape, psf, boundary)
    measured = None
    if boundary != "zero":
        # the estimate extends half a PSF beyond the stack; only measured voxels are compared
        # an axis held in one tile stays in one tile (no halo exchange), others keep the tile size
        tiles = tuple(n + 2 * q if len(c) == 1 else t
                      for n, q, c, t in zip(shape, pad, observed.chunks, (shape[0], ny, nx)))
        observed = persist_and_wait(da.pad(observed, [(q, q) for q in pad], mode="constant").rechunk(tiles), client)
        measured = da.pad(da.ones(shape, chunks=(shape[0], ny, nx), dtype=dtype),
                          [(q, q) for q in pad], mode="constant").rechunk(observed.chunks)
    # A halo wider than the array holds only zeros beyond it: n - 1 is then already exact. Along an
    # axis held in one chunk no halo is needed at all: the FFT's own zero padding is the boundary.
    depth = {0: 0}
    for axis in (1, 2):
        single = len(observed.chunks[axis]) == 1
        depth[axis] = 0 if single else min(half[axis], max(observed.shape[axis] - 1, 0))

    def blur(estimate):
        # the axis-0 PSF extent is handled inside the block (all planes present, zero boundary)
        return estimate.map_overlap(convolve, depth=depth, boundary=0, dtype=dtype)

    def back_project(ratio):
        return ratio.map_overlap(lambda block: convolve(block, mirrored=True), depth=depth, boundary=0, dtype=dtype)

    inv_sensitivity = dtype.type(1)
    if measured is not None:
        inv_sensitivity = persist_and_wait(inverse_sensitivity(back_project(measured)).astype(dtype), client)

    def update(estimate, ratio):
        if measured is not None:
            ratio = ratio * measured  # outside the stack nothing was measured
        return rl_update(estimate, back_project(ratio), inv_sensitivity).astype(dtype)

    estimate = richardson_lucy_loop(da.full(observed.shape, mean, chunks=observed.chunks, dtype=dtype), observed,
                                    int(n_iter), blur=blur, update=update, floor=floor,
                                    persist=lambda array: persist_and_wait(array, client), progress=progress,
                                    message="deconvolve: Richardson-Lucy (dask tiles)")
    return _in_stack_form(stack, persist_and_wait(estimate[inner].astype(np.float32), client))


def _cropped_planes(psf: np.ndarray) -> list:
    """Each plane of a PSF cut to the box around its non-zero values: ``(row, column, values)`` with
    the box's first row and column in the plane, or None for an empty plane. The focal-stack PSF's
    planes widen with defocus, so the boxes hold about a third of its samples (what every worker
    is sent). The values keep the PSF's dtype (the arithmetic's)."""
    planes = []
    for plane in psf:
        rows, columns = np.nonzero(plane)
        if rows.size == 0:
            planes.append(None)
            continue
        y0, y1, x0, x1 = rows.min(), rows.max() + 1, columns.min(), columns.max() + 1
        planes.append((int(y0), int(x0), np.ascontiguousarray(plane[y0:y1, x0:x1])))
    return planes


def _kernel_spectrum(plane, shape) -> np.ndarray | None:
    """The lateral spectrum of one cut PSF plane at FFT size ``shape``: what ``rfft2(plane, s=shape)``
    of the whole plane gives (the box placed where it was, samples beyond ``shape`` dropped as
    rfft2 drops them)."""
    if plane is None:
        return None
    y0, x0, values = plane
    if y0 >= shape[0] or x0 >= shape[1]:
        return None
    padded = np.zeros(shape, dtype=values.dtype)
    h, w = min(values.shape[0], shape[0] - y0), min(values.shape[1], shape[1] - x0)
    padded[y0:y0 + h, x0:x0 + w] = values[:h, :w]
    return sp_fft.rfft2(padded, workers=1)


def _plane_sums(kernel_planes, z0, z1, shape, half, placed_at, blocks, with_support=False):
    """The lateral spectra of planes ``z0:z1`` of the linear 3D convolution of a volume with a
    kernel, and (``with_support``) of the kernel summed over the volume's planes.

    The volume is given as blocks of planes that sit in a larger zero volume at ``placed_at``
    (z, y, x: where the first block's first plane and first sample sit), the kernel as its cut
    planes (:func:`_cropped_planes`, whose dtype is the arithmetic's). Output plane z sums, over the
    input planes z', the product of the lateral spectra of input plane z' and kernel plane
    ``z - z' + half``. The input planes are visited in order, each transformed once; the kernel
    planes they meet slide by one per input plane, so each kernel spectrum is made once and dropped
    when no later input plane needs it. A task holds its output planes' spectra and ``z1 - z0``
    kernel spectra, never all planes' spectra at once. The support, ``sum_{z'} F(h[z - z' + half])``,
    times the spectrum of a plane of ones over the volume's lateral extent, is the convolution of the
    volume's region (every plane the same): what Richardson-Lucy's sensitivity ``H^T M`` needs,
    without a pass of its own.
    """
    k_z = len(kernel_planes)
    real = next(plane[2].dtype for plane in kernel_planes if plane is not None)
    accumulated = np.zeros((z1 - z0, shape[0], shape[1] // 2 + 1), dtype=np.result_type(real, np.complex64))
    support = np.zeros_like(accumulated) if with_support else None
    kernels: dict[int, np.ndarray | None] = {}
    placed = np.zeros(shape, dtype=real)
    z_in, y_in, x_in = placed_at
    for block in blocks:
        for plane in block:
            meets = [(z - z0, z - z_in + half[0]) for z in range(z0, z1) if 0 <= z - z_in + half[0] < k_z]
            # a plane of zeros (a ratio's planes where the blur vanished) adds nothing but support
            nonzero = bool(plane.any())
            if meets and (nonzero or with_support):
                if nonzero:
                    placed[y_in:y_in + plane.shape[0], x_in:x_in + plane.shape[1]] = plane
                    spectrum = sp_fft.rfft2(placed, workers=1)
                for i, k in meets:
                    if k not in kernels:
                        kernels[k] = _kernel_spectrum(kernel_planes[k], shape)
                    if kernels[k] is None:
                        continue
                    if nonzero:
                        accumulated[i] += kernels[k] * spectrum
                    if with_support:
                        support[i] += kernels[k]
            z_in += 1
            # the next input plane meets kernel planes up to z1 - 1 - z_in + half: drop the others
            for k in [k for k in kernels if k > z1 - 1 - z_in + half[0]]:
                del kernels[k]
    return accumulated, support


def _cut(spectrum, shape, half, window, dtype) -> np.ndarray:
    """One plane from its lateral spectrum, the 'same' window's samples ``window`` (y, x, ny, nx)."""
    plane = sp_fft.irfft2(spectrum, s=shape, workers=1)
    y, x, n_y, n_x = window
    return plane[half[1] + y:half[1] + y + n_y, half[2] + x:half[2] + x + n_x].astype(dtype)


def _blurred_planes(kernel, z0, z1, shape, half, placed_at, window, *blocks):
    """Planes ``z0:z1`` of the linear 3D 'same' convolution of a volume (blocks of planes placed at
    ``placed_at``) with a kernel (its cut planes in a 1-tuple: the object every worker is sent
    once), the samples ``window`` (y, x, ny, nx) of each plane kept (:func:`_plane_sums`)."""
    (kernel_planes,) = kernel
    spectra, _ = _plane_sums(kernel_planes, z0, z1, shape, half, placed_at, blocks)
    dtype = blocks[0].dtype
    # plane by plane: no second stack of full-size planes beside the spectra
    return np.stack([_cut(spectrum, shape, half, window, dtype) for spectrum in spectra])


def _updated_planes(kernel, z0, z1, shape, half, placed_at, measured_window, estimate, *blocks):
    """The Richardson-Lucy update (:func:`~napari_vlfe.core.imaging.rl.rl_update`) of the estimate's
    planes ``z0:z1``: ``estimate`` times the ratio's blocks convolved with the mirrored kernel, times
    the inverse sensitivity ``H^T M`` (the mirrored kernel's support times the measured region
    ``measured_window`` (y, x, ny, nx) of every plane; None: 1, ``boundary="zero"``), plane by plane
    so the temporaries stay one plane's."""
    (kernel_planes,) = kernel
    dtype = estimate.dtype
    everywhere = (0, 0, estimate.shape[1], estimate.shape[2])
    spectra, support = _plane_sums(kernel_planes, z0, z1, shape, half, placed_at, blocks,
                                   with_support=measured_window is not None)
    if measured_window is not None:
        y, x, n_y, n_x = measured_window
        measured = np.zeros(shape, dtype=dtype)
        measured[y:y + n_y, x:x + n_x] = 1.0
        measured_spectrum = sp_fft.rfft2(measured, workers=1)
    updated = np.empty(estimate.shape, dtype=dtype)
    for i in range(z1 - z0):
        correction = _cut(spectra[i], shape, half, everywhere, dtype)
        inv_sensitivity = dtype.type(1)
        if measured_window is not None:
            inv_sensitivity = inverse_sensitivity(_cut(support[i] * measured_spectrum, shape, half, everywhere, dtype))
        updated[i] = rl_update(np.asarray(estimate[i], dtype=dtype), correction, inv_sensitivity)
    return updated


def richardson_lucy_planes_dask(stack, psf: np.ndarray, n_iter: int = 30, *, workers: int | None = None,
                                precision: str = "float32", boundary: str = "lateral",
                                progress: ProgressCallback = None, planes_per_chunk: int = 8, client=None):
    """:func:`richardson_lucy` with the planes as chunks, for a PSF as wide as the stack's planes: the
    same keywords and the same result, as a dask array.

    Lateral tiles need halos of the PSF's half width; when that is as large as the plane (the fast
    mode's PSF spans every defocus of the depth range) they cannot split the work, so this splits
    it by planes instead. The estimate (on the extended volume), the stack and the ratio (on the
    stack's voxels only: the ratio is 0 where nothing was measured, 1/5 of the extended volume for
    the fast mode's 2048 x 2048 frames) are held as blocks of ``planes_per_chunk`` planes spread
    over the workers. An iteration is two kinds of task per block of output planes: the blur,
    which reads the estimate's blocks plane by plane and sums, per output plane, the products of
    lateral spectra with the PSF's planes (the z direction summed directly, the lateral plane by
    FFT); and the update, which convolves the ratio's blocks with the mirrored PSF the same way,
    makes the sensitivity ``H^T M`` from the PSF planes it meets (no stored volume) and returns the
    updated estimate's block. Each worker is sent the PSF once, its planes cut to their support. A
    worker holds its share of the blocks, the blocks a task reads and one block's spectra, never a
    whole padded 3D transform; the cost is Z^2 plane products per convolution instead of one 3D
    FFT, so it is slower on one machine (``docs/scaling.md``).

    Parameters
    ----------
    stack : Volume, ndarray or dask array (Z, Y, X)
    psf, n_iter, precision, boundary, progress
        As in :func:`richardson_lucy`.
    workers : int, optional
        Accepted for the same keywords as :func:`richardson_lucy`; each task transforms one plane at
        a time on one thread (the tasks are the parallelism).
    planes_per_chunk : int
        Planes per block (and output planes per convolution task).
    client : distributed.Client, optional
        Default: the client this process made current, if any; else the threaded scheduler.

    Returns
    -------
    Volume or dask array
        Same type as ``stack`` (a Volume's data is the dask array): float32, persisted, equal to
        :func:`richardson_lucy` within float rounding (tested).

    Notes
    -----
    ``(h * x)[z] = sum_{z'} F^-1( F(h[z - z']) F(x[z']) )`` with F the lateral 2D transform, then the
    Richardson-Lucy update of :func:`richardson_lucy`. Every measured plane is the same region M, so
    ``(H^T M)[z] = F^-1( F(M) sum_{z' measured} F(h^T[z - z']) )``.
    """
    import dask
    import dask.array as da

    from napari_vlfe.core.cluster import current_client, scattered_array

    client = current_client(client)
    data = stack.data if isinstance(stack, Volume) else stack
    psf = np.asarray(psf)
    dtype = _validate(data if hasattr(data, "ndim") else np.asarray(data), psf, n_iter, precision, boundary)
    if isinstance(planes_per_chunk, bool) or int(planes_per_chunk) != planes_per_chunk or planes_per_chunk < 1:
        raise ValueError(f"planes_per_chunk must be a positive integer, got {planes_per_chunk!r}")
    per_chunk = int(planes_per_chunk)
    convolver = FFTConvolver(psf, workers=1, dtype=dtype)  # normalised and checked for symmetry
    half = convolver.half
    keep: list = []  # scattered inputs, held until the result is computed
    data = scattered_array(data, client, keep)
    finite, scale, mean = dask.compute(da.isfinite(data).all(), da.clip(data, 0, None).max(),
                                       da.clip(data, 0, None).astype(np.float64).mean(),
                                       **({"scheduler": client} if client is not None else {}))
    if not bool(finite):
        raise ValueError("stack contains NaN or inf; expected finite values")
    scale, mean = (float(scale), float(mean)) if data.size else (0.0, 0.0)
    _, inner, extended = _extension(data.shape, psf, boundary)
    shape = tuple(sp_fft.next_fast_len(s + p // 2, real=True) for s, p in zip(extended[1:], psf.shape[1:]))
    blocks = (per_chunk, extended[1], extended[2])

    def share(value):
        # the PSF's cut planes go to every worker once, as one future each task names
        return client.scatter(value, broadcast=True, hash=False) if client is not None else dask.delayed(value)

    # one object (a scattered list would be one future per plane)
    kernel = share((_cropped_planes(convolver.psf),))
    kernel_mirror = kernel if convolver.symmetric else share((_cropped_planes(convolver.mirror),))
    keep += [kernel, kernel_mirror]
    stack_at = tuple(sl.start for sl in inner)
    inside = (inner[1].start, inner[2].start, data.shape[1], data.shape[2])  # the stack's lateral window
    blurred_task = dask.delayed(_blurred_planes, pure=True)
    updated_task = dask.delayed(_updated_planes, pure=True)

    def persist(array):
        return persist_and_wait(array, client)

    # The stack, the blur over its voxels and the ratio live only on the stack's voxels (the ratio
    # is 0 beyond them, where nothing was measured); the estimate on the extended volume. A task
    # makes one block of output planes from all of its input's blocks.
    observed = persist(da.clip(data.astype(dtype), 0.0, None).rechunk((per_chunk, -1, -1), method="tasks"))
    estimate = persist(da.full(extended, mean, dtype=dtype, chunks=blocks))
    z_blocks = np.cumsum((0,) + estimate.chunks[0])

    def blur(estimate):
        parts = list(estimate.to_delayed().ravel())
        return da.concatenate([
            da.from_delayed(blurred_task(kernel, z0, min(z0 + per_chunk, inner[0].stop), shape, half, (0, 0, 0),
                                         inside, *parts),
                            shape=(min(z0 + per_chunk, inner[0].stop) - z0, *data.shape[1:]), dtype=dtype)
            for z0 in range(inner[0].start, inner[0].stop, per_chunk)])

    def update(estimate, ratio):
        parts = list(estimate.to_delayed().ravel())
        ratio_parts = list(ratio.astype(dtype).to_delayed().ravel())
        return da.concatenate([
            da.from_delayed(updated_task(kernel_mirror, int(z0), int(z1), shape, half, stack_at,
                                         None if boundary == "zero" else inside, own, *ratio_parts),
                            shape=(int(z1 - z0), *extended[1:]), dtype=dtype)
            for z0, z1, own in zip(z_blocks[:-1], z_blocks[1:], parts)])

    # each estimate is persisted and held by name until the next is computed: a graph names
    # persisted futures by key only, and a dropped future is released (lost dependencies)
    estimate = richardson_lucy_loop(estimate, observed, int(n_iter), blur=blur, update=update,
                                    floor=ratio_floor(scale, dtype), persist=persist, progress=progress,
                                    message="deconvolve: Richardson-Lucy (planes as chunks)")
    # computed before returning: the scattered stack and PSF are held (``keep``) until then
    result = persist(estimate[inner].astype(np.float32))
    del keep
    return _in_stack_form(stack, result)
