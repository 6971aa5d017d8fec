"""Light-field deconvolution with the wave-optics PSF (Broxton et al. 2013): the ``wave`` imaging mode.

The light field is ``y = H x``: x the volume (Z planes, s x s voxels per lenslet), y the rectified
sensor (N x N pixels per lenslet). The array is periodic, so voxel (z, lenslet t', offset a) lights
pixel i of lenslet t with ``PSF[z, a][(t - t') N + i]`` (:mod:`.wave_psf`). Split both sides into
their phases -- the volume into the s^2 sub-lattices of one offset each, the sensor into its N^2
pixel positions, i.e. the light field's views ``L[v, u]`` -- and H becomes, for every pair, a 2D
convolution on the lenslet lattice. In Fourier space over the lattice, H is one small matrix per
spatial frequency f:

``Y_ij(f) = sum_{z, a, b} H_{ij, zab}(f) X_zab(f)``

so a forward projection is s^2 Z FFTs of the lattice, a batched matrix-vector product and N^2
inverse FFTs; the transpose uses the conjugate matrices. Every product is exact (no wrap-around:
the FFT length covers the volume, which extends ``K // 2`` lenslets beyond the field of view so
light from outside it is explained there, not folded onto the edges).

Richardson-Lucy (Broxton et al., Eq. 25) is ``x <- x H^T(y / H x) / H^T 1`` over the observed pixels
(inside the pupil and lit by the white frame); float32 throughout, complex64 spectra.
"""

from __future__ import annotations

import math
import time
import uuid

import numpy as np
from scipy import fft, ndimage

from napari_vlfe.core.grid import Volume, VolumeGrid
from napari_vlfe.core.imaging.lightfield import LightField
from napari_vlfe.core.imaging.rl import inverse_sensitivity, ratio_floor, richardson_lucy_loop, rl_update
from napari_vlfe.core.imaging.wave_psf import LightFieldPSF
from napari_vlfe.core.progress import ProgressCallback, report
from napari_vlfe.core.threads import current_threads, one_thread_per_task, split_rows

__all__ = ["WAVE_MODEL_BUDGET_BYTES", "wave_deconvolve", "wave_model_bytes", "wave_tile_lenslets", "WaveLightFieldModel", "wave_richardson_lucy", "wave_richardson_lucy_dask", "wave_model", "lit_pixels",
           "observed_pixels", "lateral_sampling_um"]


def lit_pixels(white_lightfield: LightField, fraction: float = 0.1) -> np.ndarray:
    """Pixel positions under a lenslet (N, N) inside the pupil whose median white light over the
    lenslets is at least ``fraction`` of the brightest's: the ones that carry data."""
    if not 0 < fraction < 1:
        raise ValueError(f"fraction must be in (0, 1), got {fraction!r}")
    median = np.median(np.asarray(white_lightfield.data, dtype=np.float32), axis=(2, 3))
    lit = white_lightfield.aperture & (median >= fraction * median.max()) & (median > 0)
    if not lit.any():
        raise ValueError("the white light field lights no pixel: is it a white (radiometry) frame?")
    return lit


def lateral_sampling_um(side, n_pixels: int, depths_um) -> np.ndarray:
    """Finest lateral detail the light field samples at each depth (um), the anti-aliasing scale.

    At depth z the N views along an axis see the plane through the lenslet lattice (pitch d)
    shifted by ``z slope`` each, so within one lenslet they sample about ``|z| (slope span) / d``
    distinct positions (at most N): the plane is sampled every ``d / max(1, that)``, and never finer
    than the diffraction limit ``lambda / (2 NA)``. Near the native plane all views sample the same
    positions -- one per lenslet -- which is where the lattice shows in reconstructions (Broxton et
    al. 2013, Sec. 5; Stefanoiu et al., Opt. Express 27, 31644, 2019, derive filters from the same
    depth-dependent sampling).
    """
    # the slopes across the pupil's middle row (directions outside it have slope 0, inside both signs)
    row = side.ray_slopes(n_pixels, n_pixels)[1][n_pixels // 2]
    span = float(row.max() - row.min())
    d = side.lateral_sample_spacing_um
    z = np.abs(np.asarray(depths_um, dtype=np.float64))
    positions = np.clip(z * span / d, 1.0, float(n_pixels))
    diffraction = side.wavelength_um / (2.0 * side.objective.numerical_aperture)
    return np.maximum(d / positions, diffraction)


def wave_volume_grid(side, n_lenslets, depths_um, supersample: int) -> VolumeGrid:
    """The wave mode's voxel grid over T x S lenslets: T s x S s voxels of d / s, centred on the axis
    (each lenslet's s voxels at offsets ``(a - (s - 1) / 2) / s`` of it, as in :mod:`.wave_psf`)."""
    n_t, n_s = (int(v) for v in n_lenslets)
    dx = side.lateral_sample_spacing_um / supersample
    return VolumeGrid.centred(depths_um, n_t * supersample, n_s * supersample, dx, dx)


def white_response(psf: LightFieldPSF, observed: np.ndarray) -> np.ndarray:
    """Relative response (N, N) of each pixel position to a uniform in-focus plane, mean 1 over ``observed``.

    A white (radiometry) frame records how much light each pixel under a lenslet collects from
    uniform light; dividing a frame by it (:func:`~.raw_io.correct_raw`) removes that pattern from
    the data, so the model divides its PSF by the same pattern, computed from the PSF itself.
    """
    z0 = int(np.argmin(np.abs(psf.depths_um)))
    n, k = psf.n_pixels, psf.n_lenslets
    plane = psf.data[z0].astype(np.float64).sum(axis=(0, 1)) / psf.supersample**2  # (K N, K N)
    per_pixel = plane.reshape(k, n, k, n).sum(axis=(0, 2))
    mean = per_pixel[observed].mean()
    out = np.where(observed, per_pixel / mean, 1.0)
    return np.maximum(out, 1e-6)


class WaveLightFieldModel:
    """The operator ``H`` of one PSF on a light field of T x S lenslets, and its transpose.

    Parameters
    ----------
    psf : LightFieldPSF
    n_lenslets : (int, int)
        (T, S) of the light field.
    observed : ndarray of bool (N, N)
        Pixel positions under a lenslet that carry data (the pupil, lit in the white frame).
    extend : bool
        Extend the volume ``K // 2`` lenslets beyond the field of view on every side (default).
    white_corrected : bool
        The data are white-normalised: divide the PSF by :func:`white_response`.

    Attributes
    ----------
    volume_shape : (Z, T' s, S' s)
        The (extended) volume the operator acts on; ``fov`` the slices of its field of view.
    """

    def __init__(self, psf: LightFieldPSF, n_lenslets, observed: np.ndarray, *, extend: bool = True,
                 white_corrected: bool = True):
        t, s_ = (int(v) for v in n_lenslets)
        if t < 1 or s_ < 1:
            raise ValueError(f"n_lenslets must be two positive integers, got {n_lenslets!r}")
        n, k, ss = psf.n_pixels, psf.n_lenslets, psf.supersample
        observed = np.asarray(observed, dtype=bool)
        if observed.shape != (n, n):
            raise ValueError(f"observed must have shape (N, N) = {(n, n)}, got {observed.shape}")
        if not observed.any():
            raise ValueError("observed has no pixel: nothing to deconvolve")
        n_z = psf.data.shape[0]
        self.psf = psf
        # what the products need after the build; the PSF itself does not travel with a pickled model
        self.supersample, self.side, self.depths_um = ss, psf.side, np.asarray(psf.depths_um)
        self.observed = observed
        self.margin = k // 2 if extend else 0
        self.n_lenslets = (t, s_)
        self.t_ext, self.s_ext = t + 2 * self.margin, s_ + 2 * self.margin
        # no wrap-around into the field of view: a circular length of the extended lattice suffices
        # when extended (every contribution to a seen lenslet comes from inside it); otherwise the
        # kernel's reach is added
        reach = 0 if extend else k - 1
        self.fft_shape = (fft.next_fast_len(self.t_ext + reach), fft.next_fast_len(self.s_ext + reach))
        p_t, p_s = self.fft_shape
        weight = white_response(psf, observed) if white_corrected else np.ones((n, n))
        # polyphase kernels: (Z, a, b, K, N, K, N) -> lattice shift (K, K) x observed (i, j) x (z, a, b)
        kernels = psf.data.reshape(n_z, ss, ss, k, n, k, n).transpose(3, 5, 4, 6, 0, 1, 2)[:, :, observed]
        n_obs = kernels.shape[2]
        kernels = kernels.reshape(k, k, n_obs, n_z * ss * ss)
        kernels *= (1.0 / weight[observed]).astype(np.float32)[None, None, :, None]  # a copy already: in place
        # the lattice shift m = (t - t') sits at index m mod P (the kernel's centre K // 2 at 0);
        # the transform runs over the two leading axes, so the spectra come out as one
        # (n_obs, Z s^2) matrix per spatial frequency, contiguous for the batched products
        n_cols = n_z * ss * ss
        spectra = np.empty((p_t, p_s // 2 + 1, n_obs, n_cols), dtype=np.complex64)
        c = k // 2
        # a few columns at a time: the placed kernels (float32, P^2 per column) never exist whole
        # beside the spectra, which would double the model's peak memory
        step = max(1, int(2**25 // max(1, p_t * p_s * n_obs * 4)))
        for c0 in range(0, n_cols, step):
            c1 = min(n_cols, c0 + step)
            placed = np.zeros((p_t, p_s, n_obs, c1 - c0), dtype=np.float32)
            for rows_from, rows_to in ((slice(c, k), slice(0, k - c)), (slice(0, c), slice(p_t - c, p_t))):
                for cols_from, cols_to in ((slice(c, k), slice(0, k - c)), (slice(0, c), slice(p_s - c, p_s))):
                    placed[rows_to, cols_to] = kernels[rows_from, cols_from, :, c0:c1]
            spectra[..., c0:c1] = fft.rfft2(placed, axes=(0, 1), workers=current_threads())  # complex64
        del kernels, placed
        self.matrices = spectra.reshape(-1, n_obs, n_cols)
        self.volume_shape = (n_z, self.t_ext * ss, self.s_ext * ss)
        m = self.margin
        self.fov = (slice(None), slice(m * ss, (m + t) * ss), slice(m * ss, (m + s_) * ss))
        self.n_obs = n_obs
        self._token = uuid.uuid4().hex  # one model, one name in dask graphs

    def __dask_tokenize__(self):
        # dask would otherwise hash the model by pickling it: a transient copy of its spectra (a
        # quarter of a GB for a 24-lenslet tile), the wave mode's resident peak
        return ("WaveLightFieldModel", self._token)

    def __getstate__(self):
        # a model sent to a worker carries its spectra, not the PSF they came from (as large again)
        state = dict(self.__dict__)
        state["psf"] = None
        return state

    def _phases(self, volume: np.ndarray) -> np.ndarray:
        n_z, ss = self.volume_shape[0], self.supersample
        x = volume.reshape(n_z, self.t_ext, ss, self.s_ext, ss).transpose(0, 2, 4, 1, 3)
        return x.reshape(n_z * ss * ss, self.t_ext, self.s_ext)

    def _adjoint_products(self, rows: np.ndarray) -> np.ndarray:
        """``H_f^H r_f`` per frequency f: (F, n_obs) -> (F, Z s^2), frequencies split over the threads."""
        conj_rows = np.conj(rows)
        columns = np.empty((rows.shape[0], self.matrices.shape[2]), dtype=np.complex64)

        def products(a, b):  # H^H y = conj(H^T conj(y)): no conjugated copy of the matrices
            np.matmul(conj_rows[a:b, None, :], self.matrices[a:b], out=columns[a:b, None, :])

        split_rows(products, rows.shape[0])
        return np.conj(columns, out=columns)

    def forward(self, volume: np.ndarray) -> np.ndarray:
        """``H x``: the observed light field (n_obs, T, S) float32 of a volume ``volume_shape``."""
        volume = np.asarray(volume, dtype=np.float32)
        if volume.shape != self.volume_shape:
            raise ValueError(f"volume must have shape {self.volume_shape}, got {volume.shape}")
        spectra = fft.rfft2(self._phases(volume), s=self.fft_shape, workers=current_threads())
        n_f = spectra.shape[1] * spectra.shape[2]
        columns = spectra.reshape(spectra.shape[0], n_f).T.astype(np.complex64)  # (F, Z s^2)
        rows = np.empty((n_f, self.n_obs), dtype=np.complex64)  # (F, n_obs)

        def products(a, b):  # one small product per frequency, frequencies split over the threads
            np.matmul(self.matrices[a:b], columns[a:b, :, None], out=rows[a:b, :, None])

        split_rows(products, n_f)
        out = fft.irfft2(rows.T.reshape(self.n_obs, *spectra.shape[1:]), s=self.fft_shape, workers=current_threads())
        m, (t, s_) = self.margin, self.n_lenslets
        return np.ascontiguousarray(out[:, m:m + t, m:m + s_], dtype=np.float32)

    def adjoint(self, lightfield: np.ndarray) -> np.ndarray:
        """``H^T y``: a volume ``volume_shape`` float32 from an observed light field (n_obs, T, S)."""
        t, s_ = self.n_lenslets
        lightfield = np.asarray(lightfield, dtype=np.float32)
        if lightfield.shape != (self.n_obs, t, s_):
            raise ValueError(f"lightfield must have shape {(self.n_obs, t, s_)}, got {lightfield.shape}")
        m = self.margin
        padded = np.zeros((self.n_obs, *self.fft_shape), dtype=np.float32)
        padded[:, m:m + t, m:m + s_] = lightfield
        spectra = fft.rfft2(padded, workers=current_threads())
        n_f = spectra.shape[1] * spectra.shape[2]
        rows = spectra.reshape(self.n_obs, n_f).T.astype(np.complex64)  # (F, n_obs)
        columns = self._adjoint_products(rows)  # (F, Z s^2)
        out = fft.irfft2(columns.T.reshape(columns.shape[1], *spectra.shape[1:]), s=self.fft_shape, workers=current_threads())
        out = out[:, :self.t_ext, :self.s_ext]
        n_z, ss = self.volume_shape[0], self.supersample
        out = out.reshape(n_z, ss, ss, self.t_ext, self.s_ext).transpose(0, 3, 1, 4, 2)
        return np.ascontiguousarray(out.reshape(self.volume_shape), dtype=np.float32)

    def adjoint_core(self, lightfield: np.ndarray) -> np.ndarray:
        """``H^T y`` for the field of view's voxels from a light field over the extended lattice.

        ``lightfield`` is (n_obs, T + 2m, S + 2m): the observed pixels of every lenslet within the
        PSF's reach of the field of view (m = K // 2, the margin). Returns the volume (Z, T s, S s)
        of the field of view. With :meth:`forward` (extended volume -> the field of view's light
        field) it makes the two halves of a Richardson-Lucy step on a tile whose neighbours supply
        the margin, so tiles with halos reproduce the whole frame exactly. Needs ``extend=True``.
        """
        m, (t, s_) = self.margin, self.n_lenslets
        shape = (self.n_obs, self.t_ext, self.s_ext)
        lightfield = np.asarray(lightfield, dtype=np.float32)
        if lightfield.shape != shape:
            raise ValueError(f"lightfield must have shape {shape} (the extended lattice), got {lightfield.shape}")
        # every voxel of the field of view gathers from lenslets within m of it, all inside the
        # extended lattice, and the FFT length covers that lattice: no wrap-around
        spectra = fft.rfft2(lightfield, s=self.fft_shape, workers=current_threads())
        n_f = spectra.shape[1] * spectra.shape[2]
        rows = spectra.reshape(self.n_obs, n_f).T.astype(np.complex64)
        columns = self._adjoint_products(rows)
        out = fft.irfft2(columns.T.reshape(columns.shape[1], *spectra.shape[1:]), s=self.fft_shape, workers=current_threads())
        out = out[:, m:m + t, m:m + s_]
        n_z, ss = self.volume_shape[0], self.supersample
        out = out.reshape(n_z, ss, ss, t, s_).transpose(0, 3, 1, 4, 2)
        return np.ascontiguousarray(out.reshape(n_z, t * ss, s_ * ss), dtype=np.float32)

    def observe(self, lightfield: LightField) -> np.ndarray:
        """The observed pixels of a light field, (n_obs, T, S) float32."""
        data = np.asarray(lightfield.data, dtype=np.float32)
        return np.ascontiguousarray(data[self.observed])

    def grid(self) -> VolumeGrid:
        """The field of view's voxel grid (:func:`wave_volume_grid`)."""
        return wave_volume_grid(self.side, self.n_lenslets, self.depths_um, self.supersample)


def antialias_sigmas(psf: LightFieldPSF) -> list[float]:
    """Per plane, the Gaussian sigma (voxels) of the wave mode's anti-aliasing: its FWHM makes up the
    difference between the voxel and :func:`lateral_sampling_um` at that depth, ``sqrt(w^2 - dx^2)``
    (0 where the light field samples finer than the voxels)."""
    dx = psf.side.lateral_sample_spacing_um / psf.supersample
    detail = lateral_sampling_um(psf.side, psf.n_pixels, psf.depths_um)
    return [math.sqrt(max(w * w - dx * dx, 0.0)) / (2.3548 * dx) for w in detail]


def _smooth_planes(volume: np.ndarray, sigmas) -> np.ndarray:
    """Each plane smoothed by its sigma (:func:`antialias_sigmas`; none below 0.1 voxel), in place."""
    for iz, sigma in enumerate(sigmas):
        if sigma > 0.1:
            volume[iz] = ndimage.gaussian_filter(volume[iz], sigma, mode="nearest")
    return volume


def wave_richardson_lucy(lightfield: LightField, psf: LightFieldPSF, n_iter: int = 15, *,
                         observed: np.ndarray | None = None, extend: bool = True, white_corrected: bool = True,
                         antialias: bool = False, model: WaveLightFieldModel | None = None,
                         progress: ProgressCallback = None) -> Volume:
    """Deconvolve a light field into a volume with the wave-optics PSF (Richardson-Lucy).

    Parameters
    ----------
    lightfield : LightField
        Decoded (and white-normalised) light field, U = V = ``psf.n_pixels``.
    psf : LightFieldPSF
        From :func:`~.wave_psf.wave_lightfield_psf` for the planes wanted.
    n_iter : int
        Richardson-Lucy iterations (napari-LF's default: 15).
    observed : ndarray of bool (N, N), optional
        Pixel positions with data; default the light field's pupil.
    extend, white_corrected : bool
        As in :class:`WaveLightFieldModel`.
    antialias : bool
        After each update, smooth every plane with a Gaussian whose FWHM makes up the difference
        between the voxel and :func:`lateral_sampling_um` at its depth (no smoothing where the light
        field samples finer than the voxels): detail the data cannot hold is not invented, which is
        what shows as the lenslet lattice near the native plane. Off by default: smoothing every
        iteration compounds (k iterations blur by about sqrt(k) sigma), so the planes next to the
        native plane lose most of their peak (GUV, 30 iterations: 0.05 of the stack's peak where
        napari-LF's reconstruction has 0.27-0.32; docs/imaging_modes.md).
    model : WaveLightFieldModel, optional
        A model built before (its spectra are the set-up cost).
    progress : callable, optional
        ``progress(done, total, message)`` before each iteration; raise ``Cancelled`` to stop.

    Returns
    -------
    Volume
        (Z, T s, S s) float32 over the field of view, in the light field's units per voxel.

    Notes
    -----
    ``x_{k+1} = x_k H^T(y / H x_k) / H^T 1`` (Broxton et al. 2013, Eq. 25; Richardson 1972, Lucy 1974),
    with y and ``H x`` over the observed pixels only, by :mod:`~napari_vlfe.core.imaging.rl`'s loop:
    voxels whose sensitivity ``H^T 1`` is below its ``SENSITIVITY_FLOOR`` of the largest are unseen
    and stay 0.

    References
    ----------
    .. [1] M. Broxton et al., "Wave optics theory and 3-D deconvolution for the light field
       microscope", Opt. Express 21, 25418 (2013).
    """
    if isinstance(n_iter, bool) or int(n_iter) != n_iter or n_iter < 0:
        raise ValueError(f"n_iter must be a non-negative integer, got {n_iter!r}")
    n_v, n_u, n_t, n_s = lightfield.data.shape
    if n_v != psf.n_pixels or n_u != psf.n_pixels:
        raise ValueError(f"the light field has {n_v} x {n_u} pixels per lenslet; the PSF was computed for "
                         f"{psf.n_pixels} (pass n_pixels={n_v} to wave_lightfield_psf)")
    if observed is None:
        observed = lightfield.aperture
    if model is None:
        model = WaveLightFieldModel(psf, (n_t, n_s), observed, extend=extend, white_corrected=white_corrected)
    elif model.n_lenslets != (n_t, n_s) or not np.array_equal(model.observed, np.asarray(observed, dtype=bool)):
        raise ValueError("model was built for another light-field size or observed set")
    y = np.clip(model.observe(lightfield), 0.0, None)
    if not np.all(np.isfinite(y)):
        raise ValueError("the light field holds NaN or inf samples")
    sensitivity = model.adjoint(np.ones_like(y))
    inv_sensitivity = inverse_sensitivity(sensitivity, full=float(sensitivity.max()))
    # start from a uniform volume of the data's mean level: H x0 matches y's total
    x = (inv_sensitivity > 0).astype(np.float32)
    total = float(model.forward(x).sum(dtype=np.float64))
    x *= np.float32(float(y.sum(dtype=np.float64)) / total) if total > 0 else np.float32(0)
    sigmas = antialias_sigmas(psf) if antialias else []
    start = time.perf_counter()
    x = richardson_lucy_loop(x, y, int(n_iter), blur=model.forward,
                             update=lambda x, ratio: rl_update(x, model.adjoint(ratio), inv_sensitivity),
                             floor=ratio_floor(y.max() if y.size else 0.0, np.float32),
                             after_update=(lambda x: _smooth_planes(x, sigmas)) if sigmas else None,
                             progress=progress, message="wave deconvolution")
    report(progress, int(n_iter), int(n_iter), f"wave deconvolution: done in {time.perf_counter() - start:.2f} s")
    return Volume(np.ascontiguousarray(x[model.fov]), model.grid())


def wave_model(side, lenslet_grid, depths_um, supersample: int, n_pixels: int, *, white=None, dark=None,
               psf: LightFieldPSF | None = None, build: bool = True, progress: ProgressCallback = None):
    """The wave mode's set-up for a calibrated array: (PSF, model, observed pixels).

    The PSF of the planes (:func:`~.wave_psf.wave_lightfield_psf`), the pixel positions the white
    frame lights (:func:`lit_pixels` of its decoded light field; the pupil without one) and the
    operator on the array's T x S lenslets. Computed once per set-up and shared by every frame;
    ``psf``, one computed or loaded before (:func:`~.wave_psf.load_lightfield_psf`), must be for
    these optics, pixels, depths and supersampling. ``build=False``: the model is left to the caller (None).
    """
    from napari_vlfe.core.imaging.wave_psf import wave_lightfield_psf

    if psf is None:
        psf = wave_lightfield_psf(side, n_pixels, depths_um, supersample, progress=progress)
    else:
        depths = np.atleast_1d(np.asarray(depths_um, np.float64))
        if (psf.side != side or psf.n_pixels != int(n_pixels) or psf.supersample != int(supersample)
                or psf.depths_um.shape != depths.shape or not np.allclose(psf.depths_um, depths, rtol=0, atol=1e-9)):
            raise ValueError(f"psf was computed for other optics, pixels ({psf.n_pixels}), supersampling "
                             f"({psf.supersample}) or depths ({psf.depths_um.size}) than this reconstruction's "
                             f"({int(n_pixels)} pixels, supersampling {int(supersample)}, {depths.size} depths)")
    observed = observed_pixels(side, lenslet_grid, n_pixels, white=white, dark=dark)
    if not build:  # the caller decides how to hold the model (whole, or in tiles)
        return psf, None, observed
    return psf, WaveLightFieldModel(psf, (lenslet_grid.n_t, lenslet_grid.n_s), observed), observed


def observed_pixels(side, lenslet_grid, n_pixels: int, *, white=None, dark=None) -> np.ndarray:
    """The pixel positions under a lenslet that carry data: :func:`lit_pixels` of the white frame's
    decoded light field, or the pupil without a white frame."""
    from napari_vlfe.core.imaging.lightfield import decode_lightfield, pupil_mask
    from napari_vlfe.core.imaging.raw_io import correct_raw

    if white is None:
        return pupil_mask(n_pixels, n_pixels)
    return lit_pixels(decode_lightfield(correct_raw(white, dark), lenslet_grid, side, n_pixels))


@one_thread_per_task
def _forward_block(block, model):
    """``H x`` of one tile: its volume with a halo of m lenslets -> the light field of its lenslets."""
    ss, m = model.supersample, model.margin
    core = (block.shape[1] // ss - 2 * m, block.shape[2] // ss - 2 * m)
    padded = np.zeros(model.volume_shape, dtype=np.float32)  # a smaller last tile: zeros beyond it
    padded[:, :block.shape[1], :block.shape[2]] = block
    return model.forward(padded)[:, :core[0], :core[1]]


@one_thread_per_task
def _adjoint_block(block, model):
    """``H^T r`` of one tile: the ratio over its lenslets with a halo of m -> its volume."""
    ss, m = model.supersample, model.margin
    core = (block.shape[1] - 2 * m, block.shape[2] - 2 * m)
    padded = np.zeros((model.n_obs, model.t_ext, model.s_ext), dtype=np.float32)
    padded[:, :block.shape[1], :block.shape[2]] = block
    return model.adjoint_core(padded)[:, :core[0] * ss, :core[1] * ss]


@one_thread_per_task
def _smooth_block(block, sigmas):
    return _smooth_planes(np.array(block, dtype=np.float32), sigmas)


def _even_chunks(n: int, most: int) -> tuple[int, ...]:
    """``n`` split into the fewest near-equal parts of at most ``most``."""
    parts = -(-n // most)
    base, extra = divmod(n, parts)
    return tuple(base + 1 if k < extra else base for k in range(parts))


def wave_richardson_lucy_dask(lightfield: LightField, psf: LightFieldPSF, n_iter: int = 15, *,
                              observed: np.ndarray | None = None, extend: bool = True, white_corrected: bool = True,
                              antialias: bool = False, progress: ProgressCallback = None, tile_lenslets=(32, 32),
                              client=None) -> Volume:
    """:func:`wave_richardson_lucy` over lateral tiles of the lenslet lattice with dask: the same
    keywords (but ``model``, a whole frame's operator, which tiles do not use) and the same result.

    Every iteration is one forward and one transposed projection per tile, each reading a halo of
    m = K // 2 lenslets (the reach of the PSF) from its neighbours, so the tiles together compute
    exactly the whole frame's operator: the result equals :func:`wave_richardson_lucy` up to float32
    rounding (tested within 1e-5 of the maximum). A worker holds its tiles, the PSF and one model
    of one tile's size (built in this process, sent once to each worker), never the whole frame's
    model: memory per worker grows with the tile, not with the frame (``docs/scaling.md``). Each iteration is
    persisted, on ``client``'s workers when given (each keeps its own tiles), else in this process.

    Parameters
    ----------
    lightfield : LightField
        Its ``data`` numpy or a dask array (V, U, T, S); with ``client``, numpy data are scattered
        to the cluster once, not embedded in the graph.
    observed, extend, white_corrected, antialias, progress
        As in :func:`wave_richardson_lucy`. ``extend=False`` keeps the volume beyond the field of view
        at 0 (the whole-frame model's unextended volume).
    tile_lenslets : (int, int)
        Largest tile in lenslets (the lattice, extended by m on each side, is split into near-equal
        tiles of at most this size; at least 2 m, so a halo never spans more than one neighbour).
    client : distributed.Client or False, optional
        Default: the client this process made current, if any; else the threaded scheduler.
        False: the threaded scheduler, whatever client is current.

    Returns
    -------
    Volume
        Its ``data`` a persisted dask array (Z, T s, S s) float32, chunked by tile: write it with
        :func:`~napari_vlfe.core.io.ome_zarr.write_ome_zarr` (block by block, on the workers) or
        ``.compute()`` it.

    Notes
    -----
    Per iteration, with ``B_t`` a tile and ``B_t^+`` it with its halo:
    ``(H x)_{B_t} = H_tile x_{B_t^+}`` and ``(H^T r)_{B_t} = H_tile^T r_{B_t^+}`` (the light field is
    zero outside the field of view), then :mod:`~napari_vlfe.core.imaging.rl`'s update and the
    per-plane anti-aliasing (a Gaussian, halo 4 sigma, the frame's edge replicated as in the
    whole-frame version).
    """
    import dask
    import dask.array as da

    from napari_vlfe.core.cluster import current_client, persist_and_wait

    client = None if client is False else current_client(client)  # False: this process's threads
    if isinstance(n_iter, bool) or int(n_iter) != n_iter or n_iter < 0:
        raise ValueError(f"n_iter must be a non-negative integer, got {n_iter!r}")
    tile = tuple(int(v) for v in np.broadcast_to(np.asarray(tile_lenslets), (2,)))
    if min(tile) < 1:
        raise ValueError(f"tile_lenslets must be positive, got {tile_lenslets!r}")
    n_v, n_u, n_t, n_s = lightfield.data.shape
    if n_v != psf.n_pixels or n_u != psf.n_pixels:
        raise ValueError(f"the light field has {n_v} x {n_u} pixels per lenslet; the PSF was computed for {psf.n_pixels}")
    observed = lightfield.aperture if observed is None else np.asarray(observed, dtype=bool)
    if observed.shape != (n_v, n_u) or not observed.any():
        raise ValueError(f"observed must be a (N, N) = {(n_v, n_u)} mask with at least one pixel")
    m, ss, n_z = psf.n_lenslets // 2, psf.supersample, psf.data.shape[0]
    tile = tuple(max(v, 2 * m, 1) for v in tile)
    ext = (n_t + 2 * m, n_s + 2 * m)
    lattice_chunks = (_even_chunks(ext[0], tile[0]), _even_chunks(ext[1], tile[1]))
    tile = (max(lattice_chunks[0]), max(lattice_chunks[1]))  # the one model size every tile fits
    n_obs = int(observed.sum())

    def persist(array):
        return persist_and_wait(array, client)

    def compute(value):
        return float(client.compute(value).result() if client is not None else value.compute())

    data = lightfield.data
    if not isinstance(data, da.Array):
        data = np.asarray(data, dtype=np.float32)
        if client is not None:
            scattered = client.scatter(data, direct=True, hash=False)  # held (this name) until the result is done
            data = da.from_delayed(scattered, shape=data.shape, dtype=np.float32)
        else:
            data = da.from_array(data, chunks=(n_v, n_u, -1, -1))
    pixels = np.flatnonzero(observed.ravel())
    y = da.clip(data.reshape(n_v * n_u, n_t, n_s)[pixels].astype(np.float32), 0.0, None)
    margin = ((0, 0), (m, m), (m, m))
    lf_chunks = ((n_obs,),) + lattice_chunks
    y = persist(da.pad(y, margin, mode="constant").rechunk(lf_chunks))
    measured = da.pad(da.ones((n_obs, n_t, n_s), dtype=np.float32, chunks=(n_obs, -1, -1)), margin,
                      mode="constant").rechunk(lf_chunks)
    volume_chunks = ((n_z,), tuple(c * ss for c in lattice_chunks[0]), tuple(c * ss for c in lattice_chunks[1]))
    # one model of one tile's size, built here and sent once to each worker: a worker holds its
    # spectra and its tiles, not the PSF (as large again) nor the model's build buffers
    model = WaveLightFieldModel(psf, tile, observed, white_corrected=white_corrected)
    model_arg = client.scatter(model, broadcast=True, hash=False) if client is not None else dask.delayed(model)

    def forward(volume):
        halo = da.overlap.overlap(volume, depth={0: 0, 1: m * ss, 2: m * ss}, boundary={0: 0, 1: 0, 2: 0})
        return da.map_blocks(_forward_block, halo, model_arg, chunks=lf_chunks, dtype=np.float32)

    def adjoint(ratio):
        halo = da.overlap.overlap(ratio, depth={0: 0, 1: m, 2: m}, boundary={0: 0, 1: 0, 2: 0})
        return da.map_blocks(_adjoint_block, halo, model_arg, chunks=volume_chunks, dtype=np.float32)

    sensitivity = persist(adjoint(measured))
    inv_sensitivity = persist(inverse_sensitivity(sensitivity, full=compute(sensitivity.max())).astype(np.float32))
    x = (inv_sensitivity > 0).astype(np.float32)
    if not extend:
        # no volume beyond the field of view: the margin starts (and, multiplied, stays) at 0
        inside = np.zeros((1, ext[0] * ss, ext[1] * ss), np.float32)
        inside[:, m * ss:(m + n_t) * ss, m * ss:(m + n_s) * ss] = 1
        x = x * da.from_array(inside, chunks=((1,),) + volume_chunks[1:])
    total = compute((forward(x) * measured).sum(dtype=np.float64))
    level = compute(y.sum(dtype=np.float64)) / total if total > 0 else 0.0
    x = persist((x * np.float32(level)).astype(np.float32))
    sigmas = antialias_sigmas(psf) if antialias else []
    # scipy's Gaussian reaches int(4 sigma + 0.5) voxels: that halo makes each tile's smoothing exact
    reach = max([int(4.0 * sg + 0.5) for sg in sigmas if sg > 0.1], default=0)

    def smooth(volume):
        return volume.map_overlap(_smooth_block, depth={0: 0, 1: reach, 2: reach}, boundary="nearest",
                                  sigmas=sigmas, dtype=np.float32)

    def update(volume, ratio):
        ratio = np.where(measured > 0, ratio, np.float32(0))  # the margin's pixels were never measured
        return rl_update(volume, adjoint(ratio.astype(np.float32)), inv_sensitivity).astype(np.float32)

    start = time.perf_counter()
    x = richardson_lucy_loop(x, y, int(n_iter), blur=forward, update=update,
                             floor=ratio_floor(compute(y.max()), np.float32),
                             after_update=smooth if reach else None, persist=persist, progress=progress,
                             message="wave deconvolution (tiles)")
    report(progress, int(n_iter), int(n_iter), f"wave deconvolution (tiles): done in {time.perf_counter() - start:.2f} s")
    # computed before returning: the scattered light field and model are held until then
    fov = persist(x[:, m * ss:(m + n_t) * ss, m * ss:(m + n_s) * ss])
    return Volume(fov, wave_volume_grid(psf.side, (n_t, n_s), psf.depths_um, ss))


#: the in-memory wave mode runs in lateral tiles when the whole frame's model would exceed this
#: (its spectra are most of the mode's memory; docs/imaging_modes.md)
WAVE_MODEL_BUDGET_BYTES = 256 * 2**20
#: the tile sizes (lenslets) tried, largest first, for a model within the budget
WAVE_TILE_CHOICES = (64, 48, 32, 24, 16)


def wave_model_bytes(psf: LightFieldPSF, n_lenslets, n_observed: int) -> int:
    """Bytes of the spectra of :class:`WaveLightFieldModel` for ``n_lenslets`` (T, S), extended."""
    m = psf.n_lenslets // 2
    p_t, p_s = (fft.next_fast_len(int(v) + 2 * m) for v in n_lenslets)
    return int(p_t * (p_s // 2 + 1) * int(n_observed) * psf.data.shape[0] * psf.supersample**2 * 8)


def wave_tile_lenslets(psf: LightFieldPSF, n_lenslets, n_observed: int,
                       budget_bytes: int = WAVE_MODEL_BUDGET_BYTES) -> int | None:
    """The tile (lenslets) the wave mode runs in, or None when the whole frame's model fits the budget:
    the largest of :data:`WAVE_TILE_CHOICES` whose model does (the smallest if none does)."""
    if wave_model_bytes(psf, n_lenslets, n_observed) <= budget_bytes:
        return None
    m = psf.n_lenslets // 2
    for tile in WAVE_TILE_CHOICES:
        if tile >= 2 * m and wave_model_bytes(psf, (tile, tile), n_observed) <= budget_bytes:
            return tile
    return max(WAVE_TILE_CHOICES[-1], 2 * m)


def wave_deconvolve(lightfield: LightField, psf: LightFieldPSF, n_iter: int, *, observed: np.ndarray | None = None,
                    antialias: bool = False, model: WaveLightFieldModel | None = None, tile: int | None = None,
                    budget_bytes: int = WAVE_MODEL_BUDGET_BYTES, progress: ProgressCallback = None) -> Volume:
    """The wave mode's deconvolution within a memory budget: the whole frame's model when its spectra
    fit ``budget_bytes`` (:func:`wave_richardson_lucy`), else lateral tiles with halos on this
    process's threads (:func:`wave_richardson_lucy_dask`), which compute the same operator.

    ``tile``: the tile (lenslets) chosen before (:func:`wave_tile_lenslets`); ``model``: the
    whole-frame model built before. Returns a numpy :class:`Volume` either way.
    """
    observed = lightfield.aperture if observed is None else np.asarray(observed, dtype=bool)
    if tile is None and model is None:
        tile = wave_tile_lenslets(psf, lightfield.data.shape[2:], int(observed.sum()), budget_bytes)
    if tile is None:
        return wave_richardson_lucy(lightfield, psf, n_iter, observed=observed, model=model, antialias=antialias,
                                    progress=progress)
    tiled = wave_richardson_lucy_dask(lightfield, psf, n_iter, observed=observed, antialias=antialias,
                                      tile_lenslets=(tile, tile), client=False, progress=progress)
    return Volume(np.asarray(tiled.data), tiled.grid, kind="z-stack")  # the persisted dask array, computed
