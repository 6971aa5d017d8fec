"""The 4D light field ``L[v, u, t, s]`` and its decoding from a raw sensor frame.

Angular axes first (v, u: position under a lenslet), spatial last (t, s: lenslet row, column), so
``L[v, u]`` is a perspective (sub-aperture) view. Samples whose direction lies outside the
objective's NA are *marked* in ``aperture`` (False) and hold 0; nothing is invented there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from napari_vlfe.core.grid import VolumeGrid
from napari_vlfe.core.imaging.calibration import LensletGrid
from napari_vlfe.core.optics.rays import pupil_coordinates, pupil_mask
from napari_vlfe.core.optics.sampling import OpticalSide

__all__ = ["LightField", "decode_lightfield", "directions_per_lenslet", "perspective_views", "encode_raw",
           "raw_to_sample_affine"]


@dataclass
class LightField:
    """A 4D light field with the optics that recorded (or will project) it.

    Attributes
    ----------
    data : ndarray, float32, shape (V, U, T, S)
    side : OpticalSide
    aperture : ndarray of bool, shape (V, U)
        True for directions inside the NA.
    lenslet_grid : LensletGrid or None
        Where the lenslets sit on the device, when decoded from a frame.
    """

    data: np.ndarray
    side: OpticalSide
    aperture: np.ndarray
    lenslet_grid: LensletGrid | None = None

    def __post_init__(self):
        if self.data.ndim != 4:
            raise ValueError(f"light field data must be 4D (V, U, T, S), got shape {self.data.shape}")
        if self.aperture.shape != self.data.shape[:2]:
            raise ValueError(f"aperture shape {self.aperture.shape} must equal (V, U) = {self.data.shape[:2]}")

    @property
    def shape(self) -> tuple[int, int, int, int]:
        return tuple(self.data.shape)

    @property
    def lenslet_spacing_um(self) -> float:
        """d = m / M: lenslet size in the sample."""
        return self.side.lateral_sample_spacing_um

    def slopes(self) -> tuple[np.ndarray, np.ndarray]:
        """(slope_y, slope_x), each (V, U): lateral shift per um of depth of each direction
        (DESIGN.md, the 2D sine condition)."""
        n_v, n_u = self.data.shape[:2]
        return self.side.ray_slopes(n_v, n_u)

    def lateral_grid(self, depths_um, supersample: int = 1) -> VolumeGrid:
        """Volume grid at the given depths with lateral spacing d / supersample, centred on the axis."""
        if int(supersample) != supersample or supersample < 1:
            raise ValueError(f"supersample must be a positive integer, got {supersample!r}")
        n_t, n_s = self.data.shape[2:]
        d = self.lenslet_spacing_um / supersample
        return VolumeGrid.centred(depths_um, (n_t - 1) * supersample + 1, (n_s - 1) * supersample + 1, d, d)


def _sample_positions(grid: LensletGrid, n_v: int, n_u: int, rows: slice = slice(None)) -> tuple[np.ndarray, np.ndarray]:
    """Sensor (x, y) of every sample (v, u, t, s) of the lenslet rows ``rows``: lenslet centre plus
    the offset of (u, v) inside the lenslet."""
    centres = grid.centres_xy()[rows]  # (T, S, 2)
    # offset of sample (u, v) from the lenslet centre, in lattice vectors: half the pupil coordinate
    fu, fv = pupil_coordinates(n_u) / 2, pupil_coordinates(n_v) / 2
    step_s, step_t = np.asarray(grid.step_s_xy), np.asarray(grid.step_t_xy)
    offset = fv[:, None, None] * step_t + fu[None, :, None] * step_s  # (V, U, 2)
    pos = centres[None, None] + offset[:, :, None, None, :]  # (V, U, T, S, 2)
    return pos[..., 0], pos[..., 1]


def decode_rows(image_rows: np.ndarray, first_row: int, lenslet_grid: LensletGrid, n_directions: int,
                t_start: int, t_stop: int) -> np.ndarray:
    """Decode lenslet rows ``t_start:t_stop`` from a horizontal band of the frame.

    ``image_rows`` holds sensor rows ``first_row`` onwards and must cover :func:`rows_needed`;
    bilinear interpolation is local, so a band gives exactly what the whole frame gives.
    """
    n = int(n_directions)
    x, y = _sample_positions(lenslet_grid, n, n, slice(t_start, t_stop))
    data = ndimage.map_coordinates(np.asarray(image_rows, dtype=np.float32), [(y - first_row).ravel(), x.ravel()],
                                   order=1, mode="nearest").reshape(x.shape)
    data[~pupil_mask(n, n)] = 0.0
    return data.astype(np.float32, copy=False)


def rows_needed(lenslet_grid: LensletGrid, n_directions: int, t_start: int, t_stop: int, height: int) -> tuple[int, int]:
    """Sensor rows [first, last) that decoding lenslet rows ``t_start:t_stop`` reads."""
    _, y = _sample_positions(lenslet_grid, n_directions, n_directions, slice(t_start, t_stop))
    return max(0, int(np.floor(y.min())) - 1), min(height, int(np.ceil(y.max())) + 2)


def directions_per_lenslet(lenslet_grid: LensletGrid, n_directions: int | None = None) -> int:
    """Angular samples per lenslet and axis: ``n_directions`` checked, or by default the fitted
    pitch rounded (one sample per sensor pixel)."""
    if n_directions is None:
        return max(1, int(round(lenslet_grid.pitch_px)))
    if isinstance(n_directions, bool) or int(n_directions) != n_directions or n_directions < 1:
        raise ValueError(f"n_directions must be a positive integer, got {n_directions!r}")
    return int(n_directions)


def decode_lightfield(
    image: np.ndarray,
    lenslet_grid: LensletGrid,
    side: OpticalSide,
    n_directions: int | None = None,
) -> LightField:
    """Resample a (corrected) raw frame into the 4D light field along the fitted lenslet grid.

    Parameters
    ----------
    image : ndarray (H, W)
        Raw frame, best dark-subtracted and white-normalised (:func:`~.raw_io.correct_raw`).
    lenslet_grid : LensletGrid
        From :func:`~.calibration.calibrate_lenslet_grid`.
    side : OpticalSide
        The imaging optics (for ray directions).
    n_directions : int, optional
        Angular samples per lenslet and axis (U = V); default: the fitted pitch rounded.

    Returns
    -------
    LightField
        ``data[v, u, t, s]`` by bilinear interpolation at ``centre(t, s) + ((u + 0.5)/U - 1/2) a_s +
        ((v + 0.5)/V - 1/2) a_t`` (a_s, a_t the lattice vectors); samples outside the NA are 0
        and False in ``aperture``.

    References
    ----------
    .. [1] M. Levoy et al., "Light field microscopy", ACM Trans. Graph. 25, 924-934 (2006).

    Examples
    --------
    >>> from napari_vlfe.core import paper_60x_setup, synthetic_microsphere_sample
    >>> side = paper_60x_setup().imaging
    >>> sample = synthetic_microsphere_sample(side, (16, 16), seed=None)  # a sphere on the axis, z = 0
    >>> from napari_vlfe.core import calibrate_lenslet_grid, correct_raw
    >>> grid = calibrate_lenslet_grid(sample.white, side.lenslet_pitch_px, dark=sample.dark)
    >>> lightfield = decode_lightfield(correct_raw(sample.raw, sample.dark, sample.white), grid, side)
    >>> lightfield.shape  # (V, U, T, S): 34 x 34 directions under each of 16 x 16 lenslets
    (34, 34, 16, 16)
    """
    image = np.asarray(image)
    if image.ndim != 2:
        raise ValueError(f"image must be a 2D frame (H, W), got shape {image.shape}")
    if lenslet_grid.image_shape not in ((0, 0), tuple(image.shape)):
        raise ValueError(
            f"the lenslet grid was calibrated on a {lenslet_grid.image_shape} image; the frame is {image.shape}"
        )
    image = image.astype(np.float32, copy=False)
    if not np.all(np.isfinite(image)):
        raise ValueError("image contains NaN or inf pixels; expected finite values")
    n = directions_per_lenslet(lenslet_grid, n_directions)
    # lenslet rows in bands: the sample-position arrays of a band, not of the whole frame, are live
    data = np.empty((n, n, lenslet_grid.n_t, lenslet_grid.n_s), dtype=np.float32)
    band = max(1, 2**20 // max(1, n * n * lenslet_grid.n_s))
    for t0 in range(0, lenslet_grid.n_t, band):
        t1 = min(lenslet_grid.n_t, t0 + band)
        data[:, :, t0:t1] = decode_rows(image, 0, lenslet_grid, n, t0, t1)
    return LightField(data=data, side=side, aperture=pupil_mask(n, n), lenslet_grid=lenslet_grid)


def encode_raw(lightfield: LightField, lenslet_grid: LensletGrid, image_shape: tuple[int, int]) -> np.ndarray:
    """Splat a light field back onto the sensor (the inverse geometry of decoding), float32 (H, W).

    Each sample is spread bilinearly onto the four pixels around its sensor position; used by the
    forward model to render raw frames of known scenes.
    """
    n_v, n_u = lightfield.data.shape[:2]
    x, y = _sample_positions(lenslet_grid, n_v, n_u)
    h, w = image_shape
    values = np.where(lightfield.aperture[:, :, None, None], lightfield.data, 0.0).ravel().astype(np.float64)
    x, y = x.ravel(), y.ravel()
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    # on a sensor padded by one pixel all round, the four pixels around every sample that touches the
    # sensor are inside: one bincount of the four corners (half the time of four), the pad dropped after
    ok = (x0 >= -1) & (x0 < w) & (y0 >= -1) & (y0 < h)
    x0, y0, values = x0[ok], y0[ok], values[ok]
    fx, fy = x[ok] - x0, y[ok] - y0
    padded_w = w + 2
    corner = (y0 + 1) * padded_w + (x0 + 1)
    index = np.concatenate([corner, corner + 1, corner + padded_w, corner + padded_w + 1])
    weights = np.concatenate([values * (1 - fx) * (1 - fy), values * fx * (1 - fy),
                              values * (1 - fx) * fy, values * fx * fy])
    out = np.bincount(index, weights=weights, minlength=(h + 2) * padded_w).reshape(h + 2, padded_w)
    return out[1:-1, 1:-1].astype(np.float32)


def perspective_views(lightfield: LightField) -> np.ndarray:
    """Sub-aperture views ``(V, U, T, S)``; directions outside the NA are NaN (marked, not shown as black)."""
    views = lightfield.data.astype(np.float32, copy=True)
    views[~lightfield.aperture] = np.nan
    return views


def raw_to_sample_affine(lenslet_grid: LensletGrid, lenslet_spacing_um: float) -> np.ndarray:
    """The affine map from raw-frame pixels (row, column) to the sample plane (y, x) in um.

    Lenslet (t, s) images the native-plane point its decoded samples stand for: the volume grid of
    the light field (:meth:`LightField.lateral_grid`) puts it at ``((t - (T - 1) / 2) d,
    (s - (S - 1) / 2) d)``. This is the least-squares affine map of every lenslet centre the
    calibration found (lattice and distortion) onto those positions, so a raw frame drawn through
    it sits under its z-stack; the residual of a distorted array is the distortion the straight
    map cannot follow.

    Parameters
    ----------
    lenslet_grid : LensletGrid
        The calibrated lenslets of the frame.
    lenslet_spacing_um : float
        d = m / M, the lenslet size in the sample.

    Returns
    -------
    (3, 3) ndarray
        Homogeneous matrix ``A`` with ``(y_um, x_um, 1) = A @ (row, column, 1)``.

    Notes
    -----
    For a straight lattice of pitch p pixels along both axes the linear part is d / p times a
    rotation that undoes the lattice angle: a pixel is d / p = pixel pitch / M um in the sample when p = m /
    pixel pitch (the paper's sampling, Eq. 1).
    """
    if not (np.isfinite(lenslet_spacing_um) and lenslet_spacing_um > 0):
        raise ValueError(f"lenslet_spacing_um must be a positive length in um, got {lenslet_spacing_um!r}")
    n_t, n_s = lenslet_grid.n_t, lenslet_grid.n_s
    if n_t < 2 or n_s < 2:
        raise ValueError(f"lenslet_grid must have at least 2 x 2 lenslets to fix a map, got {n_t} x {n_s}")
    centres = lenslet_grid.centres_xy().reshape(-1, 2)  # (x, y) pixels
    t, s = np.meshgrid(np.arange(n_t, dtype=np.float64), np.arange(n_s, dtype=np.float64), indexing="ij")
    target = np.stack([(t.ravel() - (n_t - 1) / 2), (s.ravel() - (n_s - 1) / 2)], axis=1) * lenslet_spacing_um
    design = np.column_stack([centres[:, 1], centres[:, 0], np.ones(len(centres))])  # (row, column, 1)
    solution, *_ = np.linalg.lstsq(design, target, rcond=None)
    affine = np.eye(3)
    affine[:2, :] = solution.T
    return affine
