"""Calibration T between illumination and imaging rays by structured light on a mirror (paper: Method).

A front-surface mirror is placed at the focal plane; the DMD projects binary Gray-code patterns
over the illumination rays' four coordinates (s', t', u', v'), each with its inverse; the camera
records the imaging light field of each. For every imaging ray, comparing each pattern with its
inverse gives one bit, and the bits Gray-decode to the illumination ray it sees. The mirror
reverses directions, so the decoded imaging ray's angular coordinates are inverted (u -> -u,
v -> -v) before its coefficient is stored: T then maps an illumination ray to the imaging ray
that continues along the same path into the sample, and ``v = B T r'`` (B built on imaging rays).
Several imaging rays seeing one illumination ray (different lenslet pitches, blur) are the
multi-mappings the paper mentions; T keeps them all, weighted by the light each receives.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import sparse

from napari_vlfe.core.optics.rays import RayBundle, direction_index, lenslet_index

__all__ = ["Misalignment", "gray_code_patterns", "simulate_mirror_transport", "capture_patterns",
           "decode_calibration", "imaging_to_illumination", "illumination_to_imaging", "fit_misalignment",
           "CalibrationResult"]


def _gray(n: np.ndarray) -> np.ndarray:
    return n ^ (n >> 1)


def _gray_to_binary(g: np.ndarray) -> np.ndarray:
    n = g.copy()
    shift = g >> 1
    while np.any(shift):
        n ^= shift
        shift >>= 1
    return n


def _bits(n: int) -> int:
    return max(1, int(math.ceil(math.log2(n)))) if n > 1 else 1


def gray_code_patterns(rays: RayBundle) -> tuple[np.ndarray, list[tuple[str, int]]]:
    """Binary patterns over the illumination light field, shape (P, V, U, T, S) bool.

    Pattern 0 is all on; then, for each axis (s, t, u, v) and bit b of the axis' Gray code, the
    pattern and its inverse. Returns the patterns and a list of (axis, bit) for each pattern pair.

    References
    ----------
    .. [1] J. Salvi, J. Pages and J. Batlle, "Pattern codification strategies in structured light
       systems", Pattern Recognit. 37, 827-849 (2004).
    .. [2] D. C. Schedl and O. Bimber, "Volumetric Light-Field Excitation", Sci. Rep. 6, 29193 (2016), Methods (the imaging-to-illumination calibration T).

    Examples
    --------
    One all-on pattern, then a pattern and its inverse per bit of each axis' Gray code:

    >>> import math
    >>> from napari_vlfe.core import RayBundle, paper_60x_setup
    >>> rays = RayBundle.from_side(paper_60x_setup().illumination)
    >>> patterns, order = gray_code_patterns(rays)
    >>> bits = sum(math.ceil(math.log2(n)) for n in (rays.n_s, rays.n_t, rays.n_directions, rays.n_directions))
    >>> len(patterns) == 1 + 2 * bits == 1 + 2 * len(order)
    True
    """
    n_v = n_u = rays.n_directions
    coords = np.meshgrid(np.arange(n_v), np.arange(n_u), np.arange(rays.n_t), np.arange(rays.n_s), indexing="ij")
    axes = {"v": (coords[0], n_v), "u": (coords[1], n_u), "t": (coords[2], rays.n_t), "s": (coords[3], rays.n_s)}
    patterns = [np.ones(rays.shape, dtype=bool)]
    order = []
    for name in ("s", "t", "u", "v"):
        coord, size = axes[name]
        code = _gray(coord)
        for bit in range(_bits(size)):
            on = ((code >> bit) & 1).astype(bool)
            patterns += [on, ~on]
            order.append((name, bit))
    return np.stack(patterns), order


@dataclass(frozen=True)
class Misalignment:
    """How the illumination path is off the imaging path, in the sample plane.

    rotation_deg, scale, shift_um: an affine map of illumination-ray positions (and a rotation of
    their directions); blur_lenslets: Gaussian spread of each ray on the imaging lenslets (sigma);
    noise: relative Gaussian noise of the captured light fields.
    """

    shift_um: tuple[float, float] = (0.0, 0.0)
    rotation_deg: float = 0.0
    scale: float = 1.0
    blur_lenslets: float = 0.0
    noise: float = 0.0


def _bilinear(coord: np.ndarray, n: int, sigma: float):
    """Neighbour indices and weights of continuous coordinates on 0..n-1 (bilinear, or Gaussian of sigma)."""
    if sigma <= 0:
        base = np.floor(coord).astype(np.int64)
        frac = coord - base
        offsets = [(0, 1 - frac), (1, frac)]
    else:
        reach = int(math.ceil(2.5 * sigma)) + 1
        base = np.rint(coord).astype(np.int64)
        offsets = []
        for o in range(-reach, reach + 1):
            offsets.append((o, np.exp(-0.5 * ((base + o - coord) / sigma) ** 2)))
        norm = sum(w for _, w in offsets)
        offsets = [(o, w / norm) for o, w in offsets]
    return [(base + o, w) for o, w in offsets]


def simulate_mirror_transport(illumination: RayBundle, imaging: RayBundle,
                              misalignment: Misalignment = Misalignment()) -> sparse.csr_matrix:
    """The true transport of the mirror experiment: imaging rays x illumination rays (as recorded,
    directions reflected). Used to simulate a calibration run with a known misalignment."""
    v, u, t, s = np.meshgrid(*(np.arange(n) for n in illumination.shape), indexing="ij")
    x, y = illumination.lenslet_x_um()[s], illumination.lenslet_y_um()[t]
    sines = illumination.sines()
    sx, sy = sines[u], sines[v]
    theta = math.radians(misalignment.rotation_deg)
    c, si = math.cos(theta), math.sin(theta)
    xa = misalignment.scale * (c * x - si * y) + misalignment.shift_um[0]
    ya = misalignment.scale * (si * x + c * y) + misalignment.shift_um[1]
    sxa, sya = c * sx - si * sy, si * sx + c * sy
    # the mirror reverses the direction of travel: the camera sees the reflected ray
    sxa, sya = -sxa, -sya
    objective = imaging.side.objective
    s_c = lenslet_index(xa, imaging.n_s, imaging.lenslet_spacing_um)
    t_c = lenslet_index(ya, imaging.n_t, imaging.lenslet_spacing_um)
    u_c = direction_index(sxa, imaging.n_directions, objective.numerical_aperture, objective.immersion_index)
    v_c = direction_index(sya, imaging.n_directions, objective.numerical_aperture, objective.immersion_index)
    sigma = misalignment.blur_lenslets
    rows, cols, vals = [], [], []
    j = np.arange(illumination.n_rays).reshape(illumination.shape)
    for si_, ws in _bilinear(s_c, imaging.n_s, sigma):
        for ti_, wt in _bilinear(t_c, imaging.n_t, sigma):
            for ui_, wu in _bilinear(u_c, imaging.n_directions, 0.0):
                for vi_, wv in _bilinear(v_c, imaging.n_directions, 0.0):
                    ok = ((si_ >= 0) & (si_ < imaging.n_s) & (ti_ >= 0) & (ti_ < imaging.n_t) & (ui_ >= 0)
                          & (ui_ < imaging.n_directions) & (vi_ >= 0) & (vi_ < imaging.n_directions))
                    w = ws * wt * wu * wv
                    ok &= w > 1e-6
                    i = ((vi_ * imaging.n_directions + ui_) * imaging.n_t + ti_) * imaging.n_s + si_
                    rows.append(i[ok])
                    cols.append(j[ok])
                    vals.append(w[ok])
    return sparse.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                             shape=(imaging.n_rays, illumination.n_rays))


def capture_patterns(true_transport: sparse.spmatrix, patterns: np.ndarray, noise: float = 0.0,
                     seed: int = 0) -> np.ndarray:
    """Imaging light fields (flattened) recorded for each pattern, shape (P, n_imaging_rays)."""
    flat = patterns.reshape(patterns.shape[0], -1).astype(np.float64)
    captured = (true_transport @ flat.T).T
    if noise > 0:
        rng = np.random.default_rng(seed)
        captured = captured + rng.normal(0.0, noise * max(float(captured.max()), 1e-12), captured.shape)
    return np.clip(captured, 0.0, None)


@dataclass
class CalibrationResult:
    """T (imaging rays x illumination rays, directions already un-mirrored) and decoding statistics."""

    matrix: sparse.csr_matrix
    decoded: np.ndarray  # illumination ray index per imaging ray as measured (-1: sees none)
    illumination: RayBundle
    imaging: RayBundle

    @property
    def fraction_mapped(self) -> float:
        return float(np.mean(self.decoded >= 0))


def decode_calibration(captured: np.ndarray, order: list[tuple[str, int]], illumination: RayBundle,
                       imaging: RayBundle, min_signal: float = 0.1) -> CalibrationResult:
    """Decode Gray-code captures into T.

    Parameters
    ----------
    captured : (P, n_imaging) from :func:`capture_patterns` (or real decoded light fields)
    order : the (axis, bit) list of :func:`gray_code_patterns`
    min_signal : float
        Imaging rays whose all-on signal is below this fraction of the brightest see no
        illumination ray (they are left out of T).
    """
    captured = np.asarray(captured, dtype=np.float64)
    if captured.ndim != 2 or captured.shape[0] != 1 + 2 * len(order):
        raise ValueError(f"captured must be (1 + 2 x {len(order)} patterns, rays), got {captured.shape}")
    if captured.shape[1] != imaging.n_rays:
        raise ValueError(f"captured has {captured.shape[1]} rays; the imaging side has {imaging.n_rays}")
    if not np.all(np.isfinite(captured)):
        raise ValueError("captured light fields contain NaN or inf")
    full = captured[0]
    seen = full > min_signal * max(float(full.max()), 1e-300)
    codes = {axis: np.zeros(imaging.n_rays, dtype=np.int64) for axis in "stuv"}
    for p, (axis, bit) in enumerate(order):
        on, off = captured[1 + 2 * p], captured[2 + 2 * p]
        codes[axis] |= (on > off).astype(np.int64) << bit
    coord = {axis: _gray_to_binary(code) for axis, code in codes.items()}
    n_d = illumination.n_directions
    valid = seen & (coord["s"] < illumination.n_s) & (coord["t"] < illumination.n_t) & (coord["u"] < n_d) & (coord["v"] < n_d)
    j = ((coord["v"] * n_d + coord["u"]) * illumination.n_t + coord["t"]) * illumination.n_s + coord["s"]
    decoded = np.where(valid, j, -1)
    # un-mirror: the imaging ray (v, u, t, s) seen in the mirror is (V-1-v, U-1-u, t, s) in the sample
    i = np.arange(imaging.n_rays)
    n_i = imaging.n_directions
    vi, rest = np.divmod(i, n_i * imaging.n_t * imaging.n_s)
    ui, rest = np.divmod(rest, imaging.n_t * imaging.n_s)
    i_unmirrored = (((n_i - 1 - vi) * n_i + (n_i - 1 - ui)) * imaging.n_t * imaging.n_s) + rest
    rows, cols = i_unmirrored[valid], j[valid]
    matrix = sparse.csr_matrix((full[valid], (rows, cols)), shape=(imaging.n_rays, illumination.n_rays))
    return CalibrationResult(matrix, decoded, illumination, imaging)


def imaging_to_illumination(mask_imaging, calibration: CalibrationResult) -> np.ndarray:
    """Map a mask in imaging ray space to the illumination rays: each illumination ray takes the
    T-weighted mean of the imaging rays it reaches (0 where it reaches none). Returns (V', U', T', S')."""
    r = np.asarray(mask_imaging, dtype=np.float64).ravel()
    if r.size != calibration.imaging.n_rays:
        raise ValueError(f"mask has {r.size} rays; the imaging side has {calibration.imaging.n_rays}")
    T = calibration.matrix
    weight = np.asarray(T.sum(axis=0)).ravel()
    mapped = T.T @ r
    out = np.divide(mapped, weight, out=np.zeros_like(mapped), where=weight > 0)
    return np.clip(out, 0.0, 1.0).astype(np.float32).reshape(calibration.illumination.shape)


def illumination_to_imaging(mask_illumination, calibration: CalibrationResult) -> np.ndarray:
    """The imaging-space light field ``T r'`` that an illumination mask produces (V, U, T, S)."""
    r = np.asarray(mask_illumination, dtype=np.float64).ravel()
    if r.size != calibration.illumination.n_rays:
        raise ValueError(f"mask has {r.size} rays; the illumination side has {calibration.illumination.n_rays}")
    return (calibration.matrix @ r).astype(np.float32).reshape(calibration.imaging.shape)


def fit_misalignment(calibration: CalibrationResult) -> Misalignment:
    """Least-squares affine fit of decoded ray positions: the misalignment the calibration found."""
    ill, img = calibration.illumination, calibration.imaging
    i = np.flatnonzero(calibration.decoded >= 0)
    if i.size < 3:
        raise ValueError("too few decoded rays to fit a misalignment")
    j = calibration.decoded[i]
    s_i = i % img.n_s
    t_i = (i // img.n_s) % img.n_t
    s_j = j % ill.n_s
    t_j = (j // ill.n_s) % ill.n_t
    x_img, y_img = img.lenslet_x_um()[s_i], img.lenslet_y_um()[t_i]
    x_il, y_il = ill.lenslet_x_um()[s_j], ill.lenslet_y_um()[t_j]
    design = np.column_stack([x_il, y_il, np.ones_like(x_il)])
    coef_x, *_ = np.linalg.lstsq(design, x_img, rcond=None)
    coef_y, *_ = np.linalg.lstsq(design, y_img, rcond=None)
    a = np.array([[coef_x[0], coef_x[1]], [coef_y[0], coef_y[1]]])
    scale = float(np.sqrt(abs(np.linalg.det(a))))
    rotation = float(np.degrees(math.atan2(a[1, 0] - a[0, 1], a[0, 0] + a[1, 1])))
    return Misalignment(shift_um=(float(coef_x[2]), float(coef_y[2])), rotation_deg=rotation, scale=scale)
