"""Lenslet grid calibration from a white (radiometry) image.

The white image of a light-field microscope is a lattice of bright lenslet images separated by dark
gaps. Its lattice is found in three steps:

1. **coarse**: the strongest peaks of the windowed power spectrum near the nominal pitch give the
   two reciprocal lattice vectors to within one frequency bin;
2. **fine**: each reciprocal vector k is refined to the maximum of the discrete-time Fourier
   transform magnitude ``|sum_x w(x) I(x) exp(-i k.x)|`` (a periodogram maximum, accurate far below
   one bin because hundreds of lenslets contribute coherently); the transform at any k is separable
   in x and y and costs one matrix-vector product;
3. **offset**: lenslet centres sit where both fundamentals peak in phase, so the phases of the two
   Fourier coefficients give the lattice offset.

The image is first flattened by dividing it by a wide Gaussian blur, so vignetting and dim edges do
not bias the spectrum; a few dead lenslets only lower the peak a little.

Real arrays are not straight lattices: relay optics and the array itself bend the rows, so one lattice
misses the corner lenslets of a large array by several pixels. Step 4, **distortion**, measures the
intensity centroid of every lenslet image in a window that follows the current model (mean shift: a
window off the true centre cuts the image unevenly and the next estimate moves towards it) and fits a
smooth warp, a bivariate polynomial up to cubic in the lenslet indices, to the centroids' deviations
from the lattice by iteratively reweighted least squares (outliers such as dead or dust-covered
lenslets lose their weight). The fit is reported by the largest and the 99th-percentile deviation of
the centroids of all whole, lit lenslets from the model, not by a trimmed mean.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
from scipy import ndimage, optimize

from napari_vlfe.core.io.atomic import write_text_atomic

__all__ = ["LensletGrid", "calibrate_lenslet_grid", "lenslet_centroids", "load_lenslet_grid", "save_lenslet_grid"]


@dataclass(frozen=True)
class LensletGrid:
    """Lenslet lattice on the sensor, in pixel coordinates (x = column, y = row, pixel centres at integers).

    The centre of lenslet (t, s) (row t, column s) is
    ``origin_xy + s * step_s_xy + t * step_t_xy``.

    Attributes
    ----------
    origin_xy : (float, float)
        Centre of lenslet (0, 0), the first whole lenslet at the top left.
    step_s_xy, step_t_xy : (float, float)
        Lattice vectors along a lenslet row (s) and a lenslet column (t), in pixels.
    n_s, n_t : int
        Number of whole lenslets along s and t.
    residual_px : float
        RMS distance of measured lenslet centroids from the model (nan if not measured).
    n_lenslets_fitted : int
        Lenslets whose centroid entered the fit and the statistics.
    warp_degree, warp_x, warp_y
        The distortion: the centre of lenslet (t, s) moves by ``sum_k c_k a^i b^j`` pixels in x (and
        likewise y), over the monomials ``a^i b^j`` with ``i + j <= warp_degree`` in the order of
        :func:`warp_terms`, where a and b are s and t scaled to [-1, 1] across the array. Degree 0
        with no coefficients: a straight lattice.
    centroid_p99_px, centroid_max_px : float
        99th percentile and maximum of the distances between the measured centroids of all whole,
        lit lenslets and the model's centres.
    """

    origin_xy: tuple[float, float]
    step_s_xy: tuple[float, float]
    step_t_xy: tuple[float, float]
    n_s: int
    n_t: int
    residual_px: float = float("nan")
    n_lenslets_fitted: int = 0
    image_shape: tuple[int, int] = (0, 0)
    warp_degree: int = 0
    warp_x: tuple[float, ...] = ()
    warp_y: tuple[float, ...] = ()
    warp_map_xy: tuple[float, ...] = ()
    centroid_p99_px: float = float("nan")
    centroid_max_px: float = float("nan")

    @property
    def pitch_x_px(self) -> float:
        return float(np.hypot(*self.step_s_xy))

    @property
    def pitch_y_px(self) -> float:
        return float(np.hypot(*self.step_t_xy))

    @property
    def pitch_px(self) -> float:
        return 0.5 * (self.pitch_x_px + self.pitch_y_px)

    @property
    def rotation_deg(self) -> float:
        """Rotation of the lattice against the sensor axes (mean of both lattice vectors).

        Positive when a lenslet row descends (y grows) to the right, in image coordinates.
        """
        sx, sy = self.step_s_xy
        tx, ty = self.step_t_xy
        return float(np.degrees(0.5 * (math.atan2(sy, sx) + math.atan2(-tx, ty))))

    def lattice_xy(self, s, t) -> np.ndarray:
        """The straight lattice's position of (fractional) lenslet indices, shape ``s.shape + (2,)``."""
        s, t = np.asarray(s, dtype=np.float64), np.asarray(t, dtype=np.float64)
        return (np.asarray(self.origin_xy) + s[..., None] * np.asarray(self.step_s_xy)
                + t[..., None] * np.asarray(self.step_t_xy))

    @property
    def has_warp(self) -> bool:
        return bool(self.warp_x) or bool(self.warp_map_xy)

    def polynomial_warp_xy(self, s, t) -> np.ndarray:
        """The polynomial part of the distortion at (fractional) lenslet indices, ``s.shape + (2,)``."""
        s, t = np.asarray(s, dtype=np.float64), np.asarray(t, dtype=np.float64)
        out = np.zeros(np.broadcast(s, t).shape + (2,))
        if self.warp_degree and self.warp_x:
            terms = warp_terms(*self._scaled(s, t), self.warp_degree)
            out[..., 0] = terms @ np.asarray(self.warp_x)
            out[..., 1] = terms @ np.asarray(self.warp_y)
        return out

    def warp_table(self) -> np.ndarray:
        """The whole distortion at every lenslet, (n_t, n_s, 2) pixels."""
        t, s = np.meshgrid(np.arange(self.n_t, dtype=np.float64), np.arange(self.n_s, dtype=np.float64), indexing="ij")
        table = self.polynomial_warp_xy(s, t)
        if self.warp_map_xy:
            table = table + np.asarray(self.warp_map_xy, dtype=np.float64).reshape(self.n_t, self.n_s, 2)
        return table

    def warp_xy(self, s, t) -> np.ndarray:
        """The distortion's displacement (x, y) in pixels at (fractional) lenslet indices: the
        polynomial, plus the local correction interpolated bilinearly (held constant past the edges)."""
        s, t = np.asarray(s, dtype=np.float64), np.asarray(t, dtype=np.float64)
        out = self.polynomial_warp_xy(s, t)
        if self.warp_map_xy:
            table = np.asarray(self.warp_map_xy, dtype=np.float64).reshape(self.n_t, self.n_s, 2)
            coords = np.broadcast_arrays(t, s)
            for axis in range(2):
                out[..., axis] += ndimage.map_coordinates(table[..., axis], [c.ravel() for c in coords], order=1,
                                                          mode="nearest").reshape(out.shape[:-1])
        return out

    def _scaled(self, s, t):
        return ((s - (self.n_s - 1) / 2) / max((self.n_s - 1) / 2, 1.0),
                (t - (self.n_t - 1) / 2) / max((self.n_t - 1) / 2, 1.0))

    def centres_xy(self) -> np.ndarray:
        """Centres of all whole lenslets, shape (n_t, n_s, 2) as (x, y): the lattice plus the warp."""
        t, s = np.meshgrid(np.arange(self.n_t, dtype=np.float64), np.arange(self.n_s, dtype=np.float64), indexing="ij")
        return self.lattice_xy(s, t) + self.warp_xy(s, t)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["pitch_x_px"], d["pitch_y_px"], d["rotation_deg"] = self.pitch_x_px, self.pitch_y_px, self.rotation_deg
        for key in ("residual_px", "centroid_p99_px", "centroid_max_px"):
            if not math.isfinite(d[key]):
                d[key] = None  # not measured: JSON has no NaN
        d["warp_x"], d["warp_y"] = list(self.warp_x), list(self.warp_y)
        d["warp_map_xy"] = list(self.warp_map_xy)
        return d

    @classmethod
    def from_dict(cls, data: dict) -> LensletGrid:
        fields = ("origin_xy", "step_s_xy", "step_t_xy", "n_s", "n_t")
        missing = [f for f in fields if f not in data]
        if missing:
            raise ValueError(f"lenslet grid is missing {', '.join(missing)}")
        try:
            vectors = {k: tuple(float(v) for v in data[k]) for k in ("origin_xy", "step_s_xy", "step_t_xy")}
            counts = {k: int(data[k]) for k in ("n_s", "n_t")}
            residual = data.get("residual_px")
            residual = float("nan") if residual is None else float(residual)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"lenslet grid fields must be numbers: {exc}") from None
        if any(len(v) != 2 or not all(math.isfinite(x) for x in v) for v in vectors.values()):
            raise ValueError("lenslet grid origin_xy, step_s_xy and step_t_xy must be two finite numbers each")
        if any(n < 1 for n in counts.values()):
            raise ValueError(f"lenslet grid n_s and n_t must be positive, got {counts}")
        try:
            degree = int(data.get("warp_degree", 0))
            warp_x = tuple(float(v) for v in data.get("warp_x", ()))
            warp_y = tuple(float(v) for v in data.get("warp_y", ()))
            warp_map = tuple(float(v) for v in data.get("warp_map_xy", ()))
            stats = {k: float("nan") if data.get(k) is None else float(data[k])
                     for k in ("centroid_p99_px", "centroid_max_px")}
        except (TypeError, ValueError) as exc:
            raise ValueError(f"lenslet grid warp fields must be numbers: {exc}") from None
        n_terms = len(warp_terms(np.zeros(1), np.zeros(1), degree)[0]) if degree else 0
        if degree < 0 or degree > MAX_WARP_DEGREE or len(warp_x) != len(warp_y) or (warp_x and len(warp_x) != n_terms) or not all(
                math.isfinite(v) for v in warp_x + warp_y):
            raise ValueError(f"lenslet grid warp: degree {degree} needs {n_terms} finite coefficients for x and for y, "
                             f"got {len(warp_x)} and {len(warp_y)}")
        if warp_map and (len(warp_map) != 2 * counts["n_s"] * counts["n_t"] or not all(map(math.isfinite, warp_map))):
            raise ValueError(f"lenslet grid warp_map_xy must hold 2 x n_t x n_s = {2 * counts['n_s'] * counts['n_t']} finite "
                             f"numbers, got {len(warp_map)}")
        return cls(
            **vectors,
            **counts,
            residual_px=residual,
            n_lenslets_fitted=int(data.get("n_lenslets_fitted", 0)),
            image_shape=tuple(int(v) for v in data.get("image_shape", (0, 0))),
            warp_degree=degree, warp_x=warp_x, warp_y=warp_y, warp_map_xy=warp_map, **stats,
        )

    @classmethod
    def regular(cls, pitch_px: float, image_shape: tuple[int, int], rotation_deg: float = 0.0,
                centre_xy: tuple[float, float] | None = None,
                n_lenslets: tuple[int, int] | None = None) -> LensletGrid:
        """A lattice of given pitch and rotation centred on the sensor (nominal or synthetic).

        With ``n_lenslets = (T, S)`` the block of T x S lenslets is centred (an even count puts a
        gap, not a lenslet centre, on the sensor centre).
        """
        theta = math.radians(rotation_deg)
        step_s = np.array([math.cos(theta), math.sin(theta)]) * pitch_px
        step_t = np.array([-math.sin(theta), math.cos(theta)]) * pitch_px
        h, w = image_shape
        centre = np.array([(w - 1) / 2, (h - 1) / 2]) if centre_xy is None else np.asarray(centre_xy, float)
        if n_lenslets is not None:
            n_t, n_s = n_lenslets
            centre = centre - ((n_s - 1) / 2 % 1) * step_s - ((n_t - 1) / 2 % 1) * step_t
        return _whole_lattice(centre, step_s, step_t, image_shape)


MAX_WARP_DEGREE = 8


def warp_terms(a, b, degree: int) -> np.ndarray:
    """Monomials ``a^i b^j`` with ``i + j <= degree`` (i outer, j inner), shape ``a.shape + (n_terms,)``."""
    a, b = np.broadcast_arrays(np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64))
    return np.stack([a**i * b**j for i in range(degree + 1) for j in range(degree + 1 - i)], axis=-1)


def _whole_lattice(anchor_xy, step_s, step_t, image_shape, residual=float("nan"), n_fit=0) -> LensletGrid:
    """The lenslets of the lattice through ``anchor_xy`` whose whole square lies on the sensor."""
    h, w = image_shape
    basis = np.column_stack([step_s, step_t])  # pixel = anchor + basis @ (s, t)
    inverse = np.linalg.inv(basis)
    corners = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], dtype=np.float64)
    st = (corners - anchor_xy) @ inverse.T
    s_range = np.arange(math.floor(st[:, 0].min()) - 1, math.ceil(st[:, 0].max()) + 2)
    t_range = np.arange(math.floor(st[:, 1].min()) - 1, math.ceil(st[:, 1].max()) + 2)
    ss, tt = np.meshgrid(s_range, t_range)
    centres = anchor_xy + ss[..., None] * step_s + tt[..., None] * step_t
    half = 0.5 * (np.abs(step_s) + np.abs(step_t))  # half extent of a lenslet square along x and y
    inside = (
        (centres[..., 0] - half[0] >= -0.5) & (centres[..., 0] + half[0] <= w - 0.5)
        & (centres[..., 1] - half[1] >= -0.5) & (centres[..., 1] + half[1] <= h - 0.5)
    )
    if not inside.any():
        raise ValueError(
            f"no whole lenslet of pitch {np.hypot(*step_s):.2f} px fits on a {w} x {h} px image"
        )
    rows = np.flatnonzero(inside.any(axis=1))
    cols = np.flatnonzero(inside.any(axis=0))
    # Keep the largest rectangle of lenslets all of which are inside.
    block = inside[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1]
    while not block.all():
        # trim the border row/column with the most outside lenslets
        counts = [(~block[0]).sum(), (~block[-1]).sum(), (~block[:, 0]).sum(), (~block[:, -1]).sum()]
        k = int(np.argmax(counts))
        rows = rows[1:] if k == 0 else rows[:-1] if k == 1 else rows
        cols = cols[1:] if k == 2 else cols[:-1] if k == 3 else cols
        block = inside[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1]
    origin = centres[rows[0], cols[0]]
    return LensletGrid(
        origin_xy=(float(origin[0]), float(origin[1])),
        step_s_xy=(float(step_s[0]), float(step_s[1])),
        step_t_xy=(float(step_t[0]), float(step_t[1])),
        n_s=int(rows.size and cols[-1] - cols[0] + 1),
        n_t=int(rows[-1] - rows[0] + 1),
        residual_px=float(residual),
        n_lenslets_fitted=int(n_fit),
        image_shape=(int(h), int(w)),
    )


def _flatten(white: np.ndarray, pitch_px: float) -> np.ndarray:
    """Divide out the slow envelope (vignetting, uneven illumination) and remove the mean.

    The envelope is a box average two lenslets wide, computed twice (a box of a whole number of
    lattice periods averages the lattice out; O(N) whatever the pitch).
    """
    size = max(3, int(round(2 * pitch_px)))
    envelope = ndimage.uniform_filter(ndimage.uniform_filter(white, size=size, mode="nearest"), size=size, mode="nearest")
    floor = max(float(np.percentile(envelope, 99)) * 1e-3, np.finfo(np.float64).tiny)
    flat = white / np.maximum(envelope, floor)
    return flat - flat.mean()


def _dtft(image: np.ndarray, ex: np.ndarray, ey: np.ndarray, k: np.ndarray) -> complex:
    """``sum_{y,x} I(y, x) exp(-i (kx x + ky y))``, separable: two real matrix-vector products."""
    cx, sx = np.cos(k[0] * ex), np.sin(k[0] * ex)
    cy, sy = np.cos(k[1] * ey), np.sin(k[1] * ey)
    real_x, imag_x = image @ cx, image @ sx  # sum_x I exp(-i kx x) = real_x - i imag_x
    real = cy @ real_x - sy @ imag_x
    imag = -(cy @ imag_x + sy @ real_x)
    return complex(real, imag)


def calibrate_lenslet_grid(
    white: np.ndarray,
    nominal_pitch_px: float | None = None,
    *,
    min_pitch_px: float = 4.0,
    max_pitch_px: float | None = None,
    dark: np.ndarray | None = None,
    distortion_degree: int = 3,
    local_sigma: float | None = 1.0,
) -> LensletGrid:
    """Fit the lenslet lattice (pitch in x and y, rotation, offset) to a white image.

    Parameters
    ----------
    white : ndarray, shape (H, W)
        White / radiometry image (any real dtype), finite.
    nominal_pitch_px : float, optional
        Expected pitch m/p; narrows the spectral search to 0.7-1.4 times it. Without it, pitches
        between ``min_pitch_px`` and ``max_pitch_px`` (default a quarter of the image) are searched.
    dark : ndarray, optional
        Dark frame subtracted first (same shape).
    distortion_degree : int
        Degree of the polynomial warp fitted on top of the lattice (default 3, cubic, as napari-LF's).
    local_sigma : float or None
        Width in lenslets of the local correction on top of the polynomial (see
        :func:`fit_lenslet_warp`); ``distortion_degree=0, local_sigma=None`` is a straight lattice.

    Returns
    -------
    LensletGrid
        With the warp and the deviations of the lenslet centroids from the model: largest, 99th
        percentile and RMS (``centroid_max_px``, ``centroid_p99_px``, ``residual_px``).

    Raises
    ------
    ValueError
        For a non-2D, too small, constant or non-finite image, or one without a lenslet lattice.

    Notes
    -----
    For a lattice with direct vectors a (along s) and b (along t), the reciprocal vectors k1, k2
    satisfy k_i . a_j = 2 pi delta_ij, so ``[a b] = 2 pi inv([k1 k2]^T)``. Lenslet centres x_c are
    where the fundamentals are in phase: ``k_i . x_c + arg F(k_i) = 0 (mod 2 pi)``.

    References
    ----------
    .. [1] M. Levoy et al., "Light field microscopy", ACM Trans. Graph. 25, 924-934 (2006).
    .. [2] D. C. Schedl and O. Bimber, "Volumetric Light-Field Excitation", Sci. Rep. 6, 29193 (2016).

    Examples
    --------
    The lattice a synthetic white frame was rendered with (pitch m/p = 33.78 px) comes back:

    >>> from napari_vlfe.core import paper_60x_setup, synthetic_microsphere_sample
    >>> side = paper_60x_setup().imaging
    >>> sample = synthetic_microsphere_sample(side, (16, 16), seed=None)  # a sphere on the axis, z = 0
    >>> grid = calibrate_lenslet_grid(sample.white, side.lenslet_pitch_px, dark=sample.dark)
    >>> round(grid.pitch_x_px, 2), round(sample.lenslet_grid.pitch_x_px, 2), (grid.n_t, grid.n_s)
    (33.78, 33.78, (16, 16))
    """
    image, (min_pitch_px, max_pitch_px) = _checked_white(white, dark, nominal_pitch_px, min_pitch_px, max_pitch_px)
    h, w = image.shape
    flat = _flatten(image, nominal_pitch_px or math.sqrt(min_pitch_px * max_pitch_px))
    weighted = flat * np.outer(np.hanning(h), np.hanning(w))
    # 1. coarse: the two fundamentals among the spectral peaks; 2. fine: the DTFT's maxima near them
    k1, k2 = (_refined_peak(weighted, k) for k in _coarse_fundamentals(weighted, min_pitch_px, max_pitch_px))
    basis = 2 * np.pi * np.linalg.inv(np.vstack([k1, k2]))  # columns: direct vectors a (for k1), b (for k2)
    a, b = basis[:, 0], basis[:, 1]
    # name them: s runs along x (the vector with the larger |x| component), pointing to +x; t to +y
    if abs(a[0]) < abs(b[0]):
        a, b, k1, k2 = b, a, k2, k1
    if a[0] < 0:
        a, k1 = -a, -k1
    if b[1] < 0:
        b, k2 = -b, -k2
    # 3. offset from the phases: k_i . x_c = -arg F(k_i)
    ex, ey = np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64)
    phases = np.array([np.angle(_dtft(flat, ex, ey, k)) for k in (k1, k2)])
    anchor = np.linalg.solve(np.vstack([k1, k2]), -phases)
    # move the anchor near the image centre so rounding in _whole_lattice is symmetric
    centre = np.array([(w - 1) / 2, (h - 1) / 2])
    st = np.linalg.solve(np.column_stack([a, b]), centre - anchor)
    anchor = anchor + np.round(st[0]) * a + np.round(st[1]) * b
    grid = _whole_lattice(anchor, a, b, (h, w))
    # 4. distortion: the lattice plus a smooth warp fitted to the lenslet centroids
    return fit_lenslet_warp(image, grid, distortion_degree, local_sigma=local_sigma)


def _checked_white(white, dark, nominal_pitch_px, min_pitch_px, max_pitch_px):
    """The white image, dark-subtracted, as float64, and the pitch band to search (px); refuses an
    image that cannot hold a lenslet lattice, naming what is wrong."""
    white = np.asarray(white)
    if white.ndim != 2:
        raise ValueError(f"white must be a 2D image (H, W), got shape {white.shape}")
    if not np.issubdtype(white.dtype, np.number) or np.iscomplexobj(white):
        raise ValueError(f"white must be a real-valued image, got dtype {white.dtype}")
    image = white.astype(np.float64)
    if dark is not None:
        dark = np.asarray(dark, dtype=np.float64)
        if dark.shape != image.shape:
            raise ValueError(f"dark must have the white image's shape {image.shape}, got {dark.shape}")
        image = np.clip(image - dark, 0, None)
    if not np.all(np.isfinite(image)):
        bad = int((~np.isfinite(image)).sum())
        raise ValueError(f"white contains {bad} NaN or inf pixels; expected finite values")
    h, w = image.shape
    if min(h, w) < 3 * min_pitch_px:
        raise ValueError(f"white is {w} x {h} px, too small to hold a lenslet lattice (>= 3 lenslets per side)")
    if np.ptp(image) <= 0:
        raise ValueError("white is constant: no lenslet grid can be found")
    if max_pitch_px is None:
        max_pitch_px = min(h, w) / 4
    if nominal_pitch_px is not None:
        if not (np.isfinite(nominal_pitch_px) and nominal_pitch_px > 0):
            raise ValueError(f"nominal_pitch_px must be a positive number, got {nominal_pitch_px!r}")
        min_pitch_px, max_pitch_px = 0.7 * nominal_pitch_px, 1.4 * nominal_pitch_px
    return image, (min_pitch_px, max_pitch_px)


def _coarse_fundamentals(weighted: np.ndarray, min_pitch_px: float, max_pitch_px: float):
    """The lattice's two fundamentals (rad/px) as the strongest spectral peak in the pitch band and
    the strongest roughly perpendicular one of similar length (half spectrum: +k and -k are one peak)."""
    h, w = weighted.shape
    spectrum = np.abs(np.fft.rfft2(weighted)).astype(np.float32) ** 2
    fy = np.fft.fftfreq(h).astype(np.float32)[:, None]
    fx = np.fft.rfftfreq(w).astype(np.float32)[None, :]
    radius = np.hypot(fx, fy)
    band = (radius >= 1.0 / max_pitch_px) & (radius <= 1.0 / min_pitch_px)
    if not band.any():
        raise ValueError("white image is too small for the pitch range searched")
    masked = np.where(band, spectrum, 0.0)
    contrast = masked.max() / (np.median(spectrum[band]) + 1e-30)
    if contrast < 50:
        raise ValueError(
            f"no lenslet grid found in the white image (strongest periodic component only {contrast:.1f}x "
            "the median spectrum); expected a lattice of lenslet images"
        )
    i1 = np.unravel_index(np.argmax(masked), masked.shape)
    k1 = 2 * np.pi * np.array([fx[0, i1[1]], fy[i1[0], 0]], dtype=np.float64)
    angle = np.arctan2(fy, fx) - math.atan2(k1[1], k1[0])
    perpendicular = np.abs(np.cos(angle)) < 0.35
    length_ok = np.abs(radius / np.hypot(*k1) * 2 * np.pi - 1) < 0.25
    masked2 = np.where(band & perpendicular & length_ok, spectrum, 0.0)
    if masked2.max() <= 0:
        raise ValueError("no second lattice direction found in the white image; expected a square lenslet lattice")
    i2 = np.unravel_index(np.argmax(masked2), masked2.shape)
    return k1, 2 * np.pi * np.array([fx[0, i2[1]], fy[i2[0], 0]], dtype=np.float64)


def _refined_peak(weighted: np.ndarray, k0: np.ndarray) -> np.ndarray:
    """The wave vector near ``k0`` that maximises the image's DTFT magnitude (Nelder-Mead). The
    magnitude is relative, so that the tolerance means the same on any image; 1e-7 rad/px in k is
    far below 1e-3 px of pitch for any pitch up to hundreds of pixels."""
    h, w = weighted.shape
    ex, ey = np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64)
    bin_width = 2 * np.pi / min(h, w)
    scale = abs(_dtft(weighted, ex, ey, k0)) or 1.0
    cost = lambda k: -abs(_dtft(weighted, ex, ey, k)) / scale  # noqa: E731
    result = optimize.minimize(cost, k0, method="Nelder-Mead",
                               options={"xatol": 1e-7, "fatol": 1e-12, "initial_simplex": [
                                   k0, k0 + [bin_width / 2, 0], k0 + [0, bin_width / 2]]})
    return result.x


def lenslet_centroids(image: np.ndarray, grid: LensletGrid, band_rows: int = 256):
    """Intensity centroid of every lenslet image within the cell the model gives it.

    Each pixel belongs to the lenslet whose model cell (the lattice cell moved by the warp) holds it;
    its weight is its intensity above the level of the dark gaps (5th percentile). A cell off the true
    centre cuts the lenslet's image unevenly, so the next model moves towards it. Rows are processed
    in bands, so the working set is a few bands, not several copies of the frame.

    Returns
    -------
    centroids : float64 (n_t, n_s, 2) as (x, y); NaN where a lenslet has no light
    mass : float64 (n_t, n_s), the summed weights
    whole : bool (n_t, n_s), lenslets whose model cell lies entirely on the sensor
    """
    image = np.asarray(image)
    h, w = image.shape
    n = grid.n_s * grid.n_t
    background = float(np.percentile(image, 5))
    inverse = np.linalg.inv(np.column_stack([grid.step_s_xy, grid.step_t_xy]))
    sums = np.zeros((3, n))
    x = np.arange(w, dtype=np.float64)
    table = grid.warp_table() if grid.has_warp else None
    for y0 in range(0, h, int(band_rows)):
        y = np.arange(y0, min(h, y0 + int(band_rows)), dtype=np.float64)
        rel_x = np.broadcast_to(x[None, :] - grid.origin_xy[0], (y.size, w))
        rel_y = np.broadcast_to(y[:, None] - grid.origin_xy[1], (y.size, w))
        s_f = inverse[0, 0] * rel_x + inverse[0, 1] * rel_y
        t_f = inverse[1, 0] * rel_x + inverse[1, 1] * rel_y
        if grid.has_warp:
            # undo the warp at the pixel's approximate lattice position (the warp is smooth, so the
            # table of its values at the lenslets, interpolated, is exact enough and cheap)
            shift = np.stack([ndimage.map_coordinates(table[..., axis], [t_f.ravel(), s_f.ravel()], order=1,
                                                      mode="nearest").reshape(t_f.shape) for axis in range(2)], axis=-1)
            s_f = s_f - (inverse[0, 0] * shift[..., 0] + inverse[0, 1] * shift[..., 1])
            t_f = t_f - (inverse[1, 0] * shift[..., 0] + inverse[1, 1] * shift[..., 1])
        s_i, t_i = np.rint(s_f).astype(np.int64), np.rint(t_f).astype(np.int64)
        ok = (s_i >= 0) & (s_i < grid.n_s) & (t_i >= 0) & (t_i < grid.n_t)
        labels = (t_i * grid.n_s + s_i)[ok]
        weights = np.clip(np.asarray(image[y0:y0 + y.size], dtype=np.float64) - background, 0, None)[ok]
        sums[0] += np.bincount(labels, weights=weights, minlength=n)
        sums[1] += np.bincount(labels, weights=weights * np.broadcast_to(x[None, :], (y.size, w))[ok], minlength=n)
        sums[2] += np.bincount(labels, weights=weights * np.broadcast_to(y[:, None], (y.size, w))[ok], minlength=n)
    mass = sums[0]
    with np.errstate(invalid="ignore", divide="ignore"):
        centroids = np.stack([sums[1] / mass, sums[2] / mass], axis=1)
    centroids[mass <= 0] = np.nan
    centres = grid.centres_xy().reshape(-1, 2)
    half = 0.5 * (np.abs(np.asarray(grid.step_s_xy)) + np.abs(np.asarray(grid.step_t_xy)))
    whole = ((centres - half >= -0.5) & (centres + half <= np.array([w, h]) - 0.5)).all(axis=1)
    shape = (grid.n_t, grid.n_s)
    return centroids.reshape(*shape, 2), mass.reshape(shape), whole.reshape(shape)


def _robust_fit(design: np.ndarray, target: np.ndarray, floor_px: float = 0.05, rounds: int = 8) -> np.ndarray:
    """Least squares of (N, 2) targets on the design matrix, iteratively reweighted with Tukey's
    biweight on the distance (scale: 1.4826 median absolute distance, at least ``floor_px``)."""
    weights = np.ones(len(design))
    coefficients = np.zeros((design.shape[1], 2))
    for _ in range(rounds):
        root = np.sqrt(weights)[:, None]
        coefficients, *_ = np.linalg.lstsq(design * root, target * root, rcond=None)
        distance = np.hypot(*(target - design @ coefficients).T)
        scale = max(1.4826 * float(np.median(distance)), floor_px)
        u = distance / (4.685 * scale)
        weights = np.where(u < 1, (1 - u * u) ** 2, 0.0)
    return coefficients


def _neighbour_median(values: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Per-lenslet median (T, S, 2) of the known values among its 3 x 3 neighbours, itself left out."""
    padded = np.pad(np.where(known[..., None], values, np.nan), ((1, 1), (1, 1), (0, 0)), constant_values=np.nan)
    n_t, n_s = known.shape
    stack = [padded[1 + dt:1 + dt + n_t, 1 + ds:1 + ds + n_s] for dt in (-1, 0, 1) for ds in (-1, 0, 1)
             if (dt, ds) != (0, 0)]
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN neighbourhoods
            median = np.nanmedian(np.stack(stack), axis=0)
    return np.where(np.isfinite(median), median, values)


def _smooth_field(values: np.ndarray, weights: np.ndarray, sigma: float) -> np.ndarray:
    """Normalised Gaussian smoothing of a (T, S, 2) field with per-lenslet weights (0 = unknown)."""
    norm = ndimage.gaussian_filter(weights, sigma, mode="nearest")
    out = np.empty_like(values)
    for axis in range(values.shape[-1]):
        out[..., axis] = ndimage.gaussian_filter(values[..., axis] * weights, sigma, mode="nearest") / np.maximum(norm, 1e-12)
    return out


def fit_lenslet_warp(image: np.ndarray, grid: LensletGrid, degree: int = 3, iterations: int = 5,
                     local_sigma: float | None = 1.0) -> LensletGrid:
    """The lattice plus a warp fitted to the lenslet centroids, with the deviations that remain.

    Degree 0 and no local correction keep the straight lattice and only measure how far the
    centroids lie from it.

    Parameters
    ----------
    degree : int
        Degree of the polynomial warp (0-8).
    local_sigma : float or None
        Width, in lenslets, of the local correction: the centroids' residual from the polynomial,
        robustly weighted and smoothed by a Gaussian of this sigma. None: the polynomial alone.

    Notes
    -----
    Alternates (1) centroids in the cells of the current model and (2) a robust least-squares fit of
    ``centroid - lattice = sum_k c_k a^i b^j`` (a, b the lenslet indices scaled to [-1, 1]; Tukey
    weights), then the smoothed residual. Lenslets count when their cell lies on the sensor and in
    the exposed area (:func:`exposed_area`: not cut by a black border) and their light is at least
    half the median (dead or clipped ones do not); the reported deviations are over those lenslets,
    measured on the centroids the fit used (an independent measure: :func:`~.lenslet_residuals.lenslet_quality`).
    """
    if int(degree) != degree or not 0 <= degree <= MAX_WARP_DEGREE:
        raise ValueError(f"degree must be an integer in [0, {MAX_WARP_DEGREE}], got {degree!r}")
    if local_sigma is not None and not (np.isfinite(local_sigma) and local_sigma > 0):
        raise ValueError(f"local_sigma must be a positive number of lenslets or None, got {local_sigma!r}")
    degree = int(degree)
    t, s = np.meshgrid(np.arange(grid.n_t, dtype=np.float64), np.arange(grid.n_s, dtype=np.float64), indexing="ij")
    lattice = grid.lattice_xy(s, t)
    model = replace(grid, warp_degree=0, warp_x=(), warp_y=(), warp_map_xy=())
    fits = degree > 0 or local_sigma is not None
    terms = warp_terms(*model._scaled(s, t), max(degree, 0))
    # lenslets an unexposed border cuts: their centroids move inward, away from a right model
    exposed = exposed_area(image, grid.pitch_px)
    for _ in range(iterations if fits else 0):
        centroids, mass, whole = lenslet_centroids(image, model)
        lit = _lit(mass, whole & cells_in_exposed(exposed, model))
        if lit.sum() < 2 * terms.shape[-1]:
            break  # too few lenslets for a warp: keep the lattice
        coefficients = _robust_fit(terms[lit], centroids[lit] - lattice[lit])
        polynomial = terms @ coefficients
        warp_map = ()
        if local_sigma is not None:
            residual = np.where(lit[..., None], centroids - lattice - polynomial, 0.0)
            # an outlier is a lenslet off its neighbours, not off the polynomial: a smooth deviation
            # the polynomial misses (the array's edges bend most) is what the correction is for
            local = _neighbour_median(residual, lit)
            distance = np.hypot(*(residual - local).transpose(2, 0, 1))
            scale = max(1.4826 * float(np.median(distance[lit])), 0.05)
            u = distance / (4.685 * scale)
            weights = np.where(lit & (u < 1), (1 - u * u) ** 2, 0.0)  # outliers do not bend the field
            warp_map = tuple(map(float, _smooth_field(residual, weights, float(local_sigma)).ravel()))
        model = replace(grid, warp_degree=degree, warp_x=tuple(map(float, coefficients[:, 0])),
                        warp_y=tuple(map(float, coefficients[:, 1])), warp_map_xy=warp_map)
    centroids, mass, whole = lenslet_centroids(image, model)
    lit = _lit(mass, whole & cells_in_exposed(exposed, model))
    if not lit.any():
        return replace(model, residual_px=float("nan"), n_lenslets_fitted=0)
    distance = np.hypot(*(centroids[lit] - model.centres_xy()[lit]).T)
    return replace(model, residual_px=float(np.sqrt(np.mean(distance**2))), n_lenslets_fitted=int(lit.sum()),
                   centroid_p99_px=float(np.percentile(distance, 99)), centroid_max_px=float(distance.max()))


#: the exposed area: the frame smoothed over a lenslet above this share of its 95th percentile
EXPOSED_SHARE = 0.2


def exposed_area(white: np.ndarray, pitch_px: float, dark: np.ndarray | None = None) -> np.ndarray:
    """Pixels the light reaches (bool, H x W): the white frame, dark-subtracted, averaged over one
    lenslet pitch, above ``EXPOSED_SHARE`` of that average's 95th percentile. Unexposed borders
    (black columns of a camera larger than the image circle, a field stop) fall outside it;
    vignetted corners, dimmer but lit, stay inside."""
    image = np.asarray(white, dtype=np.float32)
    if dark is not None:
        image = image - np.asarray(dark, dtype=np.float32)
    size = max(3, int(math.ceil(pitch_px)))
    smooth = ndimage.uniform_filter(image, size=size, mode="nearest")
    level = float(np.percentile(smooth, 95))
    return smooth > EXPOSED_SHARE * level if level > 0 else np.zeros(image.shape, bool)


def cells_in_exposed(exposed: np.ndarray, grid: LensletGrid) -> np.ndarray:
    """Per lenslet (T, S), whether its cell (a square of one pitch around its model centre) lies in
    the exposed area (98 % of its pixels: the cell's rounding at its corners aside)."""
    centres = grid.centres_xy()
    half = 0.5 * grid.pitch_px
    h, w = exposed.shape
    summed = np.cumsum(np.cumsum(np.pad(exposed.astype(np.int64), ((1, 0), (1, 0))), axis=0), axis=1)
    x0 = np.clip(np.floor(centres[..., 0] - half + 0.5).astype(np.int64), 0, w)
    x1 = np.clip(np.floor(centres[..., 0] + half + 0.5).astype(np.int64), 0, w)
    y0 = np.clip(np.floor(centres[..., 1] - half + 0.5).astype(np.int64), 0, h)
    y1 = np.clip(np.floor(centres[..., 1] + half + 0.5).astype(np.int64), 0, h)
    area = (x1 - x0) * (y1 - y0)
    inside = summed[y1, x1] - summed[y0, x1] - summed[y1, x0] + summed[y0, x0]
    return (area > 0) & (inside >= 0.98 * area)


def _lit(mass: np.ndarray, whole: np.ndarray) -> np.ndarray:
    """Whole lenslets with at least half the median light (dead, dusty or clipped ones do not count)."""
    good = whole & (mass > 0)
    return good & (mass > 0.5 * np.median(mass[good])) if good.any() else good


def save_lenslet_grid(grid: LensletGrid, path: str | os.PathLike) -> Path:
    """Write the calibration as JSON (atomically) to keep with the data."""
    payload = {"format": "napari-vlfe/lenslet-grid", "version": 1, **grid.to_dict()}
    return write_text_atomic(path, json.dumps(payload, indent=2, allow_nan=False) + "\n")


def load_lenslet_grid(path: str | os.PathLike) -> LensletGrid:
    """Read a calibration written by :func:`save_lenslet_grid`."""
    from napari_vlfe.core.optics.setup_io import read_json

    path = Path(path)
    data = read_json(path, "lenslet-grid")
    if not isinstance(data, dict) or data.get("format") != "napari-vlfe/lenslet-grid":
        raise ValueError(f"{path}: expected format 'napari-vlfe/lenslet-grid', got {data.get('format')!r}")
    return LensletGrid.from_dict(data)


def check_saved_grid(grid: LensletGrid, shape, nominal_pitch_px: float, name: str = "the lenslet grid") -> LensletGrid:
    """A saved grid for a frame of ``shape`` (rows, columns) and optics of ``nominal_pitch_px``:
    refused (ValueError naming ``name``) when it was fitted on a frame of another size or its pitch
    is more than 10 % from the optics' (another set-up's calibration)."""
    shape = tuple(int(v) for v in shape)
    if tuple(grid.image_shape) not in ((0, 0), shape):
        raise ValueError(f"{name} was fitted on a {grid.image_shape[1]} x {grid.image_shape[0]} px frame; "
                         f"the raw frame is {shape[1]} x {shape[0]} px")
    if abs(grid.pitch_px / nominal_pitch_px - 1) > 0.1:
        raise ValueError(f"{name} has a lenslet pitch of {grid.pitch_px:.2f} px; the optics give {nominal_pitch_px:.2f} px "
                         "(another set-up's calibration?)")
    return grid
