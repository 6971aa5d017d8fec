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
not bias the spectrum; a few dead lenslets only lower the peak a little. The fit residual is the RMS
distance between intensity centroids of the individual lenslet images and the fitted lattice.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage, optimize

from napari_vlfe.core.io.atomic import write_text_atomic

__all__ = ["LensletGrid", "calibrate_lenslet_grid", "load_lenslet_grid", "save_lenslet_grid"]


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
        RMS distance of measured lenslet centroids from the lattice (nan if not measured).
    n_lenslets_fitted : int
        Lenslets whose centroid entered the residual.
    """

    origin_xy: tuple[float, float]
    step_s_xy: tuple[float, float]
    step_t_xy: tuple[float, float]
    n_s: int
    n_t: int
    residual_px: float = float("nan")
    n_lenslets_fitted: int = 0
    image_shape: tuple[int, int] = (0, 0)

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

    def centres_xy(self) -> np.ndarray:
        """Centres of all whole lenslets, shape (n_t, n_s, 2) as (x, y)."""
        s = np.arange(self.n_s, dtype=np.float64)
        t = np.arange(self.n_t, dtype=np.float64)
        origin = np.asarray(self.origin_xy)
        return (origin + s[None, :, None] * np.asarray(self.step_s_xy) + t[:, None, None] * np.asarray(self.step_t_xy))

    def to_dict(self) -> dict:
        d = asdict(self)
        d["pitch_x_px"], d["pitch_y_px"], d["rotation_deg"] = self.pitch_x_px, self.pitch_y_px, self.rotation_deg
        if not math.isfinite(d["residual_px"]):
            d["residual_px"] = None  # not measured: JSON has no NaN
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
        return cls(
            **vectors,
            **counts,
            residual_px=residual,
            n_lenslets_fitted=int(data.get("n_lenslets_fitted", 0)),
            image_shape=tuple(int(v) for v in data.get("image_shape", (0, 0))),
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

    Returns
    -------
    LensletGrid
        With ``residual_px``, the RMS deviation of lenslet centroids from the lattice.

    Raises
    ------
    ValueError
        For a non-2D, too small, constant or non-finite image, or one without a lenslet lattice.

    Notes
    -----
    For a lattice with direct vectors a (along s) and b (along t), the reciprocal vectors k1, k2
    satisfy k_i . a_j = 2 pi delta_ij, so ``[a b] = 2 pi inv([k1 k2]^T)``. Lenslet centres x_c are
    where the fundamentals are in phase: ``k_i . x_c + arg F(k_i) = 0 (mod 2 pi)``.
    """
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
    guess_pitch = nominal_pitch_px or math.sqrt(min_pitch_px * max_pitch_px)
    flat = _flatten(image, guess_pitch)
    window = np.outer(np.hanning(h), np.hanning(w))
    weighted = flat * window

    # 1. coarse: spectral peaks within the allowed pitch band (half spectrum: +k and -k are one peak)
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
    # the second fundamental: strongest peak roughly perpendicular to the first and of similar length
    angle = np.arctan2(fy, fx) - math.atan2(k1[1], k1[0])
    perpendicular = np.abs(np.cos(angle)) < 0.35
    length_ok = np.abs(radius / np.hypot(*k1) * 2 * np.pi - 1) < 0.25
    masked2 = np.where(band & perpendicular & length_ok, spectrum, 0.0)
    del masked, angle, radius
    if masked2.max() <= 0:
        raise ValueError("no second lattice direction found in the white image; expected a square lenslet lattice")
    i2 = np.unravel_index(np.argmax(masked2), masked2.shape)
    k2 = 2 * np.pi * np.array([fx[0, i2[1]], fy[i2[0], 0]], dtype=np.float64)
    del masked2, spectrum

    # 2. fine: maximise the DTFT magnitude around each coarse peak
    ex = np.arange(w, dtype=np.float64)
    ey = np.arange(h, dtype=np.float64)
    bin_width = 2 * np.pi / min(h, w)

    def refine(k0):
        # relative magnitude, so that the tolerance means the same on any image; 1e-7 rad/px in k is
        # far below 1e-3 px of pitch for any pitch up to hundreds of pixels
        scale = abs(_dtft(weighted, ex, ey, k0)) or 1.0
        cost = lambda k: -abs(_dtft(weighted, ex, ey, k)) / scale  # noqa: E731
        result = optimize.minimize(cost, k0, method="Nelder-Mead",
                                   options={"xatol": 1e-7, "fatol": 1e-12, "initial_simplex": [
                                       k0, k0 + [bin_width / 2, 0], k0 + [0, bin_width / 2]]})
        return result.x

    k1, k2 = refine(k1), refine(k2)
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
    phases = np.array([np.angle(_dtft(flat, ex, ey, k)) for k in (k1, k2)])
    anchor = np.linalg.solve(np.vstack([k1, k2]), -phases)
    # move the anchor near the image centre so rounding in _whole_lattice is symmetric
    centre = np.array([(w - 1) / 2, (h - 1) / 2])
    st = np.linalg.solve(np.column_stack([a, b]), centre - anchor)
    anchor = anchor + np.round(st[0]) * a + np.round(st[1]) * b
    grid = _whole_lattice(anchor, a, b, (h, w))
    residual, n_fit = _centroid_residual(image, grid)
    return LensletGrid(**{**asdict(grid), "residual_px": residual, "n_lenslets_fitted": n_fit})


def _centroid_residual(image: np.ndarray, grid: LensletGrid) -> tuple[float, int]:
    """RMS distance of lenslet-image centroids from the lattice; dim (dead) lenslets are skipped."""
    centres = grid.centres_xy().reshape(-1, 2)
    h, w = image.shape
    # lattice coordinates of every pixel: linear in x and y, so two outer sums instead of a solve
    inverse = np.linalg.inv(np.column_stack([grid.step_s_xy, grid.step_t_xy]))
    x = np.arange(w, dtype=np.float64) - grid.origin_xy[0]
    y = np.arange(h, dtype=np.float64) - grid.origin_xy[1]
    s_idx = np.rint(inverse[0, 0] * x[None, :] + inverse[0, 1] * y[:, None]).astype(np.int64)
    t_idx = np.rint(inverse[1, 0] * x[None, :] + inverse[1, 1] * y[:, None]).astype(np.int64)
    ok = (s_idx >= 0) & (s_idx < grid.n_s) & (t_idx >= 0) & (t_idx < grid.n_t)
    labels = (t_idx * grid.n_s + s_idx)[ok]
    n = grid.n_s * grid.n_t
    # weight only what is above the level of the dark gaps
    weights = np.clip(image - np.percentile(image, 5), 0, None)[ok]
    xx = np.broadcast_to(np.arange(w, dtype=np.float64)[None, :], (h, w))[ok]
    yy = np.broadcast_to(np.arange(h, dtype=np.float64)[:, None], (h, w))[ok]
    mass = np.bincount(labels, weights=weights, minlength=n)
    cx = np.bincount(labels, weights=weights * xx, minlength=n) / np.maximum(mass, 1e-300)
    cy = np.bincount(labels, weights=weights * yy, minlength=n) / np.maximum(mass, 1e-300)
    if not np.any(mass > 0):
        return float("nan"), 0
    alive = mass > 0.3 * np.median(mass[mass > 0])
    d = np.hypot(cx - centres[:, 0], cy - centres[:, 1])[alive]
    # a robust RMS: lenslets clipped by a dead neighbour or an edge are outliers, not the fit
    keep = d <= max(3 * np.median(d), 1e-9) if d.size > 4 else np.ones_like(d, bool)
    return float(np.sqrt(np.mean(d[keep] ** 2))), int(keep.sum())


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
