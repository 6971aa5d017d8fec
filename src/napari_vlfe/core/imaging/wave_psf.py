"""The wave-optics light-field PSF (Broxton et al. 2013): objective, microlens array and sensor by scalar diffraction.

A point source at ``(p_x, p_y, z)`` in the sample gives, at the native image plane (the MLA), the
Debye field of an aplanatic objective (Broxton et al., Eq. 3-4; Gu, *Advanced Optical Imaging
Theory*, Ch. 6)

``U(r, z) = integral_0^alpha sqrt(cos theta) exp(-i k z cos theta) J0(k r sin theta) sin theta d theta``

with ``k = 2 pi n / lambda``, ``sin alpha = NA / n`` and r the distance from the point, measured in
the sample (image coordinates divided by M; constant factors and the phase ``exp(i k z)`` common
to the whole field are dropped: each point is incoherent with every other, only ``|.|^2`` on the
sensor counts). Every lenslet multiplies the field by ``exp(-i pi |x - c|^2 / (lambda f))`` over its
square aperture (centre c, fill factor 1); the field then travels the distance f to the sensor,
by the angular spectrum method with the exact transfer function
``exp(i 2 pi f sqrt(1/lambda^2 - |f_xy|^2))`` (Goodman, *Fourier Optics*, Ch. 3.10). The sensor records
the intensity integrated over each pixel.

The sensor is the rectified one of :func:`~napari_vlfe.core.imaging.lightfield.decode_lightfield`:
N x N samples per lenslet at ``((j + 0.5) / N - 1/2)`` of the pitch from its centre, so the PSF of a
point is directly a stack of light fields ``H[v, u, t, s]``. Voxels are ``supersample`` per lenslet and
axis, at offsets ``(a - (s - 1)/2) / s`` of a lenslet from its centre; a voxel's PSF depends only on
its depth and offset (the array is periodic), one set per offset (Broxton et al., Sec. 3.2).

Sampling: the field's bandwidth at the MLA is ``NA / (M lambda)`` (the objective) plus
``m / (2 lambda f)`` (the steepest lenslet phase); the fine grid has ``oversample`` points per
sensor pixel, the least >= 2 that samples both at Nyquist, and its intensity is summed over each
pixel. The window covers the geometric blur ``|z| tan(alpha)`` plus ``MARGIN_LENSLETS`` on each side.
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import fft, special

from napari_vlfe.core.optics.sampling import OpticalSide
from napari_vlfe.core.progress import ProgressCallback, report
from napari_vlfe.core.threads import current_threads

__all__ = ["debye_field", "debye_power", "LightFieldPSF", "wave_lightfield_psf", "psf_extent_lenslets", "MARGIN_LENSLETS",
           "save_lightfield_psf", "load_lightfield_psf", "clear_psf_cache", "PSF_FORMAT"]

#: lenslets beyond the geometric blur that a window keeps on each side: the diffraction tails
# of the lenslet aperture and of the objective's focus (a few lambda / NA) fit well inside one
MARGIN_LENSLETS = 1.5


def debye_field(r_um, z_um, numerical_aperture: float, immersion_index: float, wavelength_um: float,
                n_theta: int | None = None) -> np.ndarray:
    """Scalar Debye field of an aplanatic objective around its focus, complex128 ``(len(z), len(r))``.

    Parameters
    ----------
    r_um : array_like (R,)
        Lateral distances from the point, in the sample (um, >= 0).
    z_um : array_like (Z,)
        Depths of the point relative to the focal plane (um).
    numerical_aperture, immersion_index : float
        NA and n; ``sin(alpha) = NA / n``.
    wavelength_um : float
        Vacuum wavelength.
    n_theta : int, optional
        Gauss-Legendre nodes over [0, alpha]; by default enough for the integrand's oscillations.

    Notes
    -----
    ``U(r, z) = int_0^alpha sqrt(cos t) exp(-i k z cos t) J0(k r sin t) sin t dt``, k = 2 pi n / lambda
    (Broxton et al. 2013, Eq. 3-4, with ``u = 4 k z sin^2(alpha/2)`` written out; the constant phase
    ``exp(i k z)`` dropped). The apodisation ``sqrt(cos t)`` is the sine condition's (Abbe). At low NA
    the focal-plane intensity is Airy's ``(2 J1(v) / v)^2`` and the axial one ``sinc^2(k z (1 - cos alpha) / 2)``.

    References
    ----------
    .. [1] M. Broxton et al., "Wave optics theory and 3-D deconvolution for the light field
       microscope", Opt. Express 21, 25418 (2013).
    """
    r = np.atleast_1d(np.asarray(r_um, dtype=np.float64))
    z = np.atleast_1d(np.asarray(z_um, dtype=np.float64))
    if r.ndim != 1 or z.ndim != 1:
        raise ValueError("r_um and z_um must be scalars or 1D arrays")
    if np.any(r < 0) or not np.all(np.isfinite(r)) or not np.all(np.isfinite(z)):
        raise ValueError("r_um must be finite and >= 0, z_um finite")
    if not 0 < numerical_aperture < immersion_index:
        raise ValueError(f"numerical_aperture must be in (0, immersion_index={immersion_index}), got {numerical_aperture}")
    if wavelength_um <= 0:
        raise ValueError(f"wavelength_um must be > 0, got {wavelength_um}")
    alpha = math.asin(numerical_aperture / immersion_index)
    k = 2.0 * math.pi * immersion_index / wavelength_um
    if n_theta is None:
        # half-periods of J0 across [0, alpha] at the largest r, and of the defocus phase at the largest |z|
        oscillations = k * float(r.max(initial=0.0)) * math.sin(alpha) / math.pi
        oscillations += k * float(np.abs(z).max(initial=0.0)) * (1.0 - math.cos(alpha)) / math.pi
        n_theta = int(64 + 4 * math.ceil(oscillations))
    nodes, weights = np.polynomial.legendre.leggauss(int(n_theta))
    theta = 0.5 * alpha * (nodes + 1.0)
    w = 0.5 * alpha * weights * np.sqrt(np.cos(theta)) * np.sin(theta)
    phase = np.exp(-1j * k * z[:, None] * np.cos(theta)[None, :]) * w[None, :]  # (Z, n_theta)
    bessel = special.j0(k * np.sin(theta)[:, None] * r[None, :])  # (n_theta, R)
    return phase @ bessel


def debye_power(numerical_aperture: float, immersion_index: float, wavelength_um: float) -> float:
    """Power of :func:`debye_field` through any plane, ``(2 pi / k^2) (1 - cos alpha)``.

    With ``rho = sin t`` the field is a Hankel transform of ``sqrt(cos t) / cos t``; Parseval gives
    ``2 pi int |U|^2 r dr = (2 pi / k^2) int_0^alpha sin t dt``, whatever the depth."""
    alpha = math.asin(numerical_aperture / immersion_index)
    k = 2.0 * math.pi * immersion_index / wavelength_um
    return 2.0 * math.pi / k**2 * (1.0 - math.cos(alpha))


def psf_extent_lenslets(side: OpticalSide, depths_um) -> np.ndarray:
    """Half width, in lenslets, of each depth's PSF window: geometric blur ``|z| tan(alpha) / d``
    plus :data:`MARGIN_LENSLETS`, rounded up (int array)."""
    o = side.objective
    tan_alpha = math.tan(math.asin(o.numerical_aperture / o.immersion_index))
    z = np.abs(np.asarray(depths_um, dtype=np.float64))
    return np.ceil(z * tan_alpha / side.lateral_sample_spacing_um + MARGIN_LENSLETS).astype(np.int64)


@dataclass
class LightFieldPSF:
    """Sensor intensity of a unit point per depth and sub-lenslet offset.

    Attributes
    ----------
    data : ndarray float32 (Z, s, s, K N, K N)
        ``data[z, a, b]``: the rectified sensor image (K x K lenslets of N x N pixels, the source's
        lenslet in the middle) of a point at depth ``depths_um[z]``, offset ``(a, b)`` in its lenslet.
        Each sums to the fraction of the point's light the window catches (about 1).
    depths_um : ndarray (Z,)
    supersample : int
        s: voxels per lenslet and axis.
    n_pixels : int
        N: sensor samples per lenslet and axis.
    side : OpticalSide
    oversample : int
        Field samples per sensor pixel and axis.
    seconds : float
        Time it took.
    """

    data: np.ndarray
    depths_um: np.ndarray
    supersample: int
    n_pixels: int
    side: OpticalSide
    oversample: int
    seconds: float = 0.0

    @property
    def n_lenslets(self) -> int:
        """K: lenslets across the window."""
        return self.data.shape[-1] // self.n_pixels

    def offsets_lenslets(self) -> np.ndarray:
        """Offsets of the s voxels in a lenslet from its centre, in lenslets."""
        s = self.supersample
        return (np.arange(s) - (s - 1) / 2.0) / s


def _default_oversample(side: OpticalSide, n_pixels: int) -> int:
    o, mla = side.objective, side.microlens_array
    bandwidth = o.numerical_aperture / (o.magnification * side.wavelength_um)
    bandwidth += mla.pitch_um / (2.0 * side.wavelength_um * mla.focal_length_um)
    pixel_um = mla.pitch_um / n_pixels
    return max(2, int(math.ceil(pixel_um * 2.0 * bandwidth)))


def _sensor_image(field_z: np.ndarray, r_table_um: np.ndarray, offset_um: tuple[float, float], half_lenslets: int,
                  side: OpticalSide, n_pixels: int, oversample: int, transfer: np.ndarray) -> np.ndarray:
    """One point's sensor intensity (K N, K N) float64 from its radial Debye field ``field_z``."""
    mla = side.microlens_array
    n_fine = n_pixels * oversample
    k_lenslets = 2 * half_lenslets + 1
    width = k_lenslets * n_fine
    step_um = mla.pitch_um / n_fine  # at the MLA (image side)
    coords = (np.arange(width) - (width - 1) / 2.0) * step_um
    m = side.objective.magnification
    # distance from the point in the sample: image coordinates over M
    dy = coords[:, None] / m - offset_um[0]
    dx = coords[None, :] / m - offset_um[1]
    r = np.sqrt(dy * dy + dx * dx).ravel()
    dr = r_table_um[1] - r_table_um[0]
    # linear interpolation of the radial table (complex): the table is sampled 4x finer than the grid
    index = np.minimum(r / dr, r_table_um.size - 1.000001)
    i0 = index.astype(np.int64)
    frac = index - i0
    field = (field_z[i0] * (1.0 - frac) + field_z[i0 + 1] * frac).reshape(width, width)
    # lenslet phase: distance to the centre of the lenslet each sample lies in (cells of n_fine samples)
    local = (np.arange(width) % n_fine - (n_fine - 1) / 2.0) * step_um
    lens = np.exp(-1j * math.pi / (side.wavelength_um * mla.focal_length_um) * local**2)
    field = (field * lens[:, None] * lens[None, :]).astype(np.complex64)
    size = transfer.shape[0]
    spectrum = fft.fft2(field, s=(size, size), workers=current_threads())
    spectrum *= transfer
    sensor = fft.ifft2(spectrum, workers=current_threads())[:width, :width]
    intensity = (sensor.real.astype(np.float64) ** 2 + sensor.imag.astype(np.float64) ** 2)
    # integrate over each sensor pixel
    n_sensor = k_lenslets * n_pixels
    return intensity.reshape(n_sensor, oversample, n_sensor, oversample).sum(axis=(1, 3))


def _transfer_function(size: int, step_um: float, wavelength_um: float, distance_um: float) -> np.ndarray:
    f = fft.fftfreq(size, d=step_um)
    fsq = f[:, None] ** 2 + f[None, :] ** 2
    arg = 1.0 / wavelength_um**2 - fsq
    # evanescent components (none at these angles, but exactly zeroed)
    kz = np.sqrt(np.clip(arg, 0.0, None))
    h = np.exp(2j * math.pi * distance_um * kz)
    h[arg <= 0] = 0.0
    return h.astype(np.complex64)


def wave_lightfield_psf(side: OpticalSide, n_pixels: int, depths_um, supersample: int = 3, *,
                        oversample: int | None = None, cache: bool = True,
                        progress: ProgressCallback = None) -> LightFieldPSF:
    """The light-field PSF of every depth and sub-lenslet offset by scalar diffraction.

    Parameters
    ----------
    side : OpticalSide
        The imaging side (objective, MLA, camera, emission wavelength).
    n_pixels : int
        N: rectified sensor samples per lenslet and axis (the light field's U = V).
    depths_um : array_like (Z,)
        Depths of the volume's planes (um, 0 = native focal plane).
    supersample : int
        s: voxels per lenslet and axis (1 to 8; Broxton et al. use 1 to 5).
    oversample : int, optional
        Field samples per sensor pixel and axis; default the least >= 2 at Nyquist.
    cache : bool
        Keep the PSF in this process, by its optics, pixels, depths, supersampling and oversampling
        (the :data:`PSF_CACHE_ITEMS` newest, at most :data:`PSF_CACHE_BYTES` together): the same
        call again returns it (read-only) instead of recomputing it. Between sessions:
        :func:`save_lightfield_psf` and :func:`load_lightfield_psf`.

    Returns
    -------
    LightFieldPSF

    Notes
    -----
    See the module docstring. Only the offsets ``a <= b <= (s - 1) / 2`` (in index, mirrored) are
    computed; the others follow by the lenslet's mirror and diagonal symmetries, which the
    rectified sensor grid shares.

    References
    ----------
    .. [1] M. Broxton et al., "Wave optics theory and 3-D deconvolution for the light field
       microscope", Opt. Express 21, 25418 (2013), Eqs. 3-8.

    Examples
    --------
    >>> from napari_vlfe.core.optics.presets import paper_60x_setup
    >>> psf = wave_lightfield_psf(paper_60x_setup().imaging, 7, [0.0], supersample=1)
    >>> psf.data.shape[:3]
    (1, 1, 1)
    """
    if isinstance(n_pixels, bool) or int(n_pixels) != n_pixels or n_pixels < 1:
        raise ValueError(f"n_pixels must be a positive integer, got {n_pixels!r}")
    if isinstance(supersample, bool) or int(supersample) != supersample or not 1 <= supersample <= 8:
        raise ValueError(f"supersample must be an integer from 1 to 8, got {supersample!r}")
    depths = np.atleast_1d(np.asarray(depths_um, dtype=np.float64))
    if depths.ndim != 1 or depths.size == 0 or not np.all(np.isfinite(depths)):
        raise ValueError("depths_um must be a non-empty 1D array of finite depths (um)")
    n_pixels, s = int(n_pixels), int(supersample)
    q = _default_oversample(side, n_pixels) if oversample is None else int(oversample)
    if q < 1:
        raise ValueError(f"oversample must be a positive integer, got {oversample!r}")
    key = (side, n_pixels, tuple(depths.tolist()), s, q)
    if cache:
        with _cache_lock:
            kept = _psf_cache.get(key)
            if kept is not None:
                _psf_cache.move_to_end(key)
        if kept is not None:
            report(progress, depths.size, depths.size, "wave PSF: computed before (cached)")
            return kept
    psf = _computed_psf(side, n_pixels, depths, s, q, progress)
    if cache:
        _keep(key, psf)
    return psf


#: the wave PSFs one process keeps (:func:`wave_lightfield_psf`): the newest few, within a memory bound
PSF_CACHE_ITEMS = 4
PSF_CACHE_BYTES = 1 << 30
_psf_cache: OrderedDict = OrderedDict()
_cache_lock = threading.Lock()


def _keep(key, psf: LightFieldPSF) -> None:
    if psf.data.nbytes > PSF_CACHE_BYTES:
        return
    psf.data.flags.writeable = False  # shared by every later caller
    with _cache_lock:
        _psf_cache[key] = psf
        _psf_cache.move_to_end(key)
        while len(_psf_cache) > PSF_CACHE_ITEMS or sum(p.data.nbytes for p in _psf_cache.values()) > PSF_CACHE_BYTES:
            _psf_cache.popitem(last=False)


def clear_psf_cache() -> None:
    """Forget the PSFs this process kept."""
    with _cache_lock:
        _psf_cache.clear()


def _computed_psf(side: OpticalSide, n_pixels: int, depths: np.ndarray, s: int, q: int,
                  progress: ProgressCallback) -> LightFieldPSF:
    start = time.perf_counter()
    o, mla = side.objective, side.microlens_array
    half = psf_extent_lenslets(side, depths)
    k_all = 2 * int(half.max()) + 1
    d_um = side.lateral_sample_spacing_um
    offsets = (np.arange(s) - (s - 1) / 2.0) / s * d_um
    n_fine = n_pixels * q
    step_image_um = mla.pitch_um / n_fine
    out = np.zeros((depths.size, s, s, k_all * n_pixels, k_all * n_pixels), dtype=np.float32)
    # canonical offsets: both in the lower half, a <= b; the rest by symmetry
    canon = [(a, b) for a in range((s + 1) // 2) for b in range((s + 1) // 2) if a <= b]
    transfers = {}
    # one radial table for all depths, long enough for the widest window (corner plus offset)
    width_max = k_all * n_fine
    r_step = step_image_um / o.magnification / 4.0
    r_table = np.arange(0.0, math.sqrt(2.0) * (width_max / 2.0 * step_image_um / o.magnification + d_um) + 2 * r_step,
                        r_step)
    fields = debye_field(r_table, depths, o.numerical_aperture, o.immersion_index, side.wavelength_um)
    for iz, z in enumerate(depths):
        report(progress, iz, depths.size, f"wave PSF: depth {z:g} um")
        h = int(half[iz])
        width = (2 * h + 1) * n_fine
        field_z = fields[iz]
        size = fft.next_fast_len(width)
        if size not in transfers:
            transfers[size] = _transfer_function(size, step_image_um, side.wavelength_um, mla.sensor_distance)
        pad = (k_all - (2 * h + 1)) // 2 * n_pixels
        for a, b in canon:
            image = _sensor_image(field_z, r_table, (offsets[a], offsets[b]), h, side, n_pixels, q, transfers[size])
            image = image.astype(np.float32)
            block = out[iz, a, b, pad:pad + image.shape[0], pad:pad + image.shape[1]]
            block[:] = image
            full = out[iz, a, b].copy()
            # the mirror images of y and x offsets, then the diagonal
            for aa, flip_y in ((a, False), (s - 1 - a, True)):
                for bb, flip_x in ((b, False), (s - 1 - b, True)):
                    view = full[::-1] if flip_y else full
                    view = view[:, ::-1] if flip_x else view
                    out[iz, aa, bb] = view
                    out[iz, bb, aa] = view.T
    # normalise by the light the objective collects from a unit point: its Debye field carries
    # (2 pi / k^2)(1 - cos alpha) through every plane (Parseval for the Hankel transform, see
    # debye_power), and the intensity sums are per fine sample of area (step / M)^2 in the sample
    scale = (step_image_um / o.magnification) ** 2 / debye_power(o.numerical_aperture, o.immersion_index,
                                                                side.wavelength_um)
    out *= np.float32(scale)
    report(progress, depths.size, depths.size, "wave PSF: done")
    return LightFieldPSF(out, depths, s, n_pixels, side, q, time.perf_counter() - start)


#: the format name in a saved PSF (``.npz``)
PSF_FORMAT = "napari-vlfe/wave-psf"


def _side_json(side: OpticalSide) -> str:
    import json

    from napari_vlfe.core.optics.sampling import OpticalSetup
    from napari_vlfe.core.optics.setup_io import setup_to_dict

    return json.dumps(setup_to_dict(OpticalSetup(imaging=side))["imaging"], sort_keys=True)


def save_lightfield_psf(psf: LightFieldPSF, path) -> Path:
    """Write a wave PSF (``.npz``, atomically) with the optics, pixels, depths and sampling it is for,
    so that :func:`load_lightfield_psf` can tell whether it fits a later reconstruction."""
    from napari_vlfe.core.io.atomic import write_atomic

    path = Path(path)
    if path.suffix.lower() != ".npz":
        raise ValueError(f"a wave PSF is saved as .npz, got {path.name!r}")

    def write(target: Path) -> None:
        with open(target, "wb") as f:
            np.savez(f, format=np.array(PSF_FORMAT), data=psf.data, depths_um=np.asarray(psf.depths_um, np.float64),
                     supersample=np.int64(psf.supersample), n_pixels=np.int64(psf.n_pixels),
                     oversample=np.int64(psf.oversample), side=np.array(_side_json(psf.side)),
                     seconds=np.float64(psf.seconds))

    return write_atomic(path, write)


def load_lightfield_psf(path, *, side: OpticalSide | None = None, n_pixels: int | None = None, depths_um=None,
                        supersample: int | None = None) -> LightFieldPSF:
    """Read a PSF written by :func:`save_lightfield_psf`; with the reconstruction's optics, pixels,
    depths or supersampling given, refuse one made for others (ValueError naming what differs)."""
    import json

    from napari_vlfe.core.optics.setup_io import setup_from_dict

    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as stored:
            fields = {k: stored[k] for k in stored.files}
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: not a readable wave PSF (.npz): {exc}") from None
    if str(fields.get("format", "")) != PSF_FORMAT:
        raise ValueError(f"{path}: expected format {PSF_FORMAT!r}, got {str(fields.get('format'))!r}")
    missing = [k for k in ("data", "depths_um", "supersample", "n_pixels", "oversample", "side") if k not in fields]
    if missing:
        raise ValueError(f"{path}: missing {', '.join(missing)}")
    stored_side = setup_from_dict({"imaging": json.loads(str(fields["side"]))}, source=str(path)).imaging
    psf = LightFieldPSF(np.asarray(fields["data"], np.float32), np.asarray(fields["depths_um"], np.float64),
                        int(fields["supersample"]), int(fields["n_pixels"]), stored_side, int(fields["oversample"]),
                        float(fields.get("seconds", 0.0)))
    if psf.data.ndim != 5 or psf.data.shape[1:3] != (psf.supersample, psf.supersample) or \
            psf.data.shape[0] != psf.depths_um.size or psf.data.shape[-1] % psf.n_pixels:
        raise ValueError(f"{path}: PSF data of shape {psf.data.shape} does not fit its {psf.depths_um.size} depths, "
                         f"supersampling {psf.supersample} and {psf.n_pixels} pixels per lenslet")
    differs = []
    if side is not None and _side_json(side) != _side_json(stored_side):
        differs.append("the optics")
    if n_pixels is not None and int(n_pixels) != psf.n_pixels:
        differs.append(f"pixels per lenslet ({psf.n_pixels}, not {int(n_pixels)})")
    if depths_um is not None:
        depths = np.atleast_1d(np.asarray(depths_um, np.float64))
        if depths.shape != psf.depths_um.shape or not np.allclose(depths, psf.depths_um, rtol=0, atol=1e-9):
            differs.append(f"the depths ({psf.depths_um.size} from {psf.depths_um[0]:g} to {psf.depths_um[-1]:g} um)")
    if supersample is not None and int(supersample) != psf.supersample:
        differs.append(f"supersampling ({psf.supersample}, not {int(supersample)})")
    if differs:
        raise ValueError(f"{path} was computed for other " + ", ".join(differs) + ": delete it or give another file")
    return psf
