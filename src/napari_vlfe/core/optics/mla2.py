"""MLA2 on the DMD: where the illumination lenslets sit on the mirrors, and the illumination light
field (V, U, T, S) <-> binary mirror frames through that geometry.

Every DMD pixel lies behind one lenslet (t, s) at an offset from its centre; the lenslet sends the
pixel's light into the direction opposite to that offset (a lens inverts), so a pixel right of
the centre lights direction index ``U - 1 - u``. This lenslet inversion is optics of MLA2 itself,
not the mirror inversion of the calibration T (which lives in T alone). The map from pixels to
rays is computed once; a frame is a gather through it and the inverse a mean over each ray's
pixels, exact on the lenslet grid. How frames become grey levels and exposures on a DLPC900 is the
device's business (:mod:`napari_vlfe.device.frames`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from napari_vlfe.core.optics.rays import RayBundle

__all__ = ["Mla2Geometry", "mask_to_frame", "frame_to_mask", "pattern_frames", "levels_down", "FLOAT32_LEVEL_SLACK", "shown_mask",
           "slm_image"]


@dataclass(frozen=True)
class Mla2Geometry:
    """Where the illumination lenslets sit on the DMD (pixels; x = column, y = row)."""

    rays: RayBundle
    dmd_shape: tuple[int, int]
    pitch_px: float
    centre_xy: tuple[float, float] | None = None
    rotation_deg: float = 0.0

    def __post_init__(self):
        if not (self.pitch_px > 0 and math.isfinite(self.pitch_px)):
            raise ValueError(f"pitch_px must be a positive number of DMD pixels, got {self.pitch_px!r}")
        h, w = self.dmd_shape
        if h < 1 or w < 1:
            raise ValueError(f"dmd_shape must be positive (height, width), got {self.dmd_shape}")

    @classmethod
    def nominal(cls, rays: RayBundle, dmd_shape: tuple[int, int] | None = None) -> Mla2Geometry:
        """Pitch m/p, no rotation, the lenslet block centred on the DMD."""
        side = rays.side
        shape = dmd_shape or (side.device.height_px, side.device.width_px)
        return cls(rays, tuple(int(v) for v in shape), side.lenslet_pitch_px)

    def pixel_rays(self) -> np.ndarray:
        """Flat ray index (V, U, T, S order) of every DMD pixel, int64 (H, W); -1 behind no lenslet."""
        h, w = self.dmd_shape
        r = self.rays
        centre = np.array([(w - 1) / 2, (h - 1) / 2]) if self.centre_xy is None else np.asarray(self.centre_xy, float)
        theta = math.radians(self.rotation_deg)
        cos, sin = math.cos(theta), math.sin(theta)
        x = np.arange(w, dtype=np.float64)[None, :] - centre[0]
        y = np.arange(h, dtype=np.float64)[:, None] - centre[1]
        # lattice coordinates (in lenslets) of each pixel centre; lenslet s = 0 is the leftmost
        fs = (cos * x + sin * y) / self.pitch_px + (r.n_s - 1) / 2
        ft = (-sin * x + cos * y) / self.pitch_px + (r.n_t - 1) / 2
        s, t = np.rint(fs).astype(np.int64), np.rint(ft).astype(np.int64)
        n = r.n_directions
        u = np.clip(np.floor((fs - s + 0.5) * n).astype(np.int64), 0, n - 1)
        v = np.clip(np.floor((ft - t + 0.5) * n).astype(np.int64), 0, n - 1)
        u, v = n - 1 - u, n - 1 - v  # the lenslet inverts: offset +x lights direction -x
        inside = (s >= 0) & (s < r.n_s) & (t >= 0) & (t < r.n_t)
        index = ((v * n + u) * r.n_t + t) * r.n_s + s
        return np.where(inside, index, -1)


def check_mask(mask, geometry: Mla2Geometry) -> np.ndarray:
    mask = np.asarray(mask)
    if mask.shape != geometry.rays.shape:
        raise ValueError(f"mask has shape {mask.shape}; the illumination light field is {geometry.rays.shape} (V, U, T, S)")
    if not np.all(np.isfinite(mask)):
        raise ValueError("mask contains NaN or inf")
    return mask


def slm_image(pixels, shape: tuple[int, int] | None = None) -> np.ndarray:
    """An 8-bit SLM image (H, W) uint8, checked before any cast: bool (off/on = 0/255) or numbers
    that are whole grey levels 0-255.

    Micro-Manager's ``setSLMImage`` in pymmcore-plus casts the pixels to the device's dtype
    (``np.asarray(pixels, dtype=uint8)``) before the device sees them, so NaN, 300 or 0.5 would
    arrive as some other grey; callers check here first.

    Raises
    ------
    ValueError
        Wrong shape, NaN or inf, values outside 0-255 or between levels; the message says which.
    """
    pixels = np.asarray(pixels)
    if pixels.ndim != 2 or (shape is not None and pixels.shape != tuple(shape)):
        raise ValueError(f"an SLM image must be (H, W){'' if shape is None else f' = {tuple(shape)}'}, got {pixels.shape}")
    if pixels.dtype == bool:
        return pixels.astype(np.uint8) * np.uint8(255)
    if not (np.issubdtype(pixels.dtype, np.integer) or np.issubdtype(pixels.dtype, np.floating)):
        raise ValueError(f"an SLM image must hold numbers (grey levels 0-255) or bool, got {pixels.dtype}")
    if pixels.dtype == np.uint8:
        return np.ascontiguousarray(pixels)
    if np.issubdtype(pixels.dtype, np.floating):
        bad = ~np.isfinite(pixels)
        if bad.any():
            raise ValueError(f"an SLM image must be finite: {int(bad.sum())} pixels are NaN or inf")
        if not np.array_equal(pixels, np.rint(pixels)):
            raise ValueError("an SLM image holds whole grey levels 0-255; quantise a mask first "
                             "(napari_vlfe.device.frames.quantise)")
    low, high = pixels.min(initial=0), pixels.max(initial=0)
    if low < 0 or high > 255:
        raise ValueError(f"an SLM image holds grey levels 0-255 (8 bits), got values in [{low}, {high}]")
    return pixels.astype(np.uint8)


def mask_to_frame(mask, geometry: Mla2Geometry, threshold: float = 0.5, pixel_rays: np.ndarray | None = None) -> np.ndarray:
    """Binary DMD frame (H, W) bool of a mask in [0, 1]: a pixel is on when its ray's value exceeds
    ``threshold``. Values outside [0, 1] are refused (a mask is a transmission, not a count)."""
    mask = check_mask(mask, geometry)
    if mask.dtype != bool and mask.size and (mask.min() < 0 or mask.max() > 1):
        raise ValueError(f"mask values must lie in [0, 1], got [{mask.min()}, {mask.max()}]")
    if isinstance(threshold, bool) or not isinstance(threshold, (int, float, np.floating)) or not np.isfinite(threshold):
        raise ValueError(f"threshold must be a finite number, got {threshold!r}")
    index = geometry.pixel_rays() if pixel_rays is None else pixel_rays
    flat = mask.ravel() > threshold
    return np.where(index >= 0, flat[np.maximum(index, 0)], False)


def frame_to_mask(frame, geometry: Mla2Geometry, pixel_rays: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The mask a frame shows: each ray's mean over its pixels (float32 (V, U, T, S)), and the pixel count per ray."""
    frame = np.asarray(frame)
    if frame.shape != tuple(geometry.dmd_shape):
        raise ValueError(f"frame has shape {frame.shape}; the DMD is {geometry.dmd_shape}")
    index = geometry.pixel_rays() if pixel_rays is None else pixel_rays
    inside = index >= 0
    n = geometry.rays.n_rays
    counts = np.bincount(index[inside], minlength=n)
    sums = np.bincount(index[inside], weights=frame[inside].astype(np.float64), minlength=n)
    mask = np.divide(sums, counts, out=np.zeros(n), where=counts > 0)
    return mask.astype(np.float32).reshape(geometry.rays.shape), counts.reshape(geometry.rays.shape)


def shown_mask(frames, weights, geometry: Mla2Geometry) -> np.ndarray:
    """The mask (V, U, T, S) float64 a sequence of binary frames shows: each ray's time average, the
    frames weighted by their share of the exposure (``weights``, e.g. bit planes' 2^b / (2^K - 1))."""
    frames = np.asarray(frames)
    weights = np.asarray(weights, dtype=np.float64)
    if frames.ndim != 3 or weights.shape != (frames.shape[0],):
        raise ValueError(f"frames must be (K, H, W) with one weight each, got {frames.shape} and {weights.shape}")
    index = geometry.pixel_rays()
    return np.sum([w * frame_to_mask(f, geometry, index)[0].astype(np.float64) for f, w in zip(frames, weights)], axis=0)


def pattern_frames(patterns: np.ndarray, geometry: Mla2Geometry) -> np.ndarray:
    """Structured-light patterns over the rays (P, V, U, T, S) as DMD frames (P, H, W)."""
    index = geometry.pixel_rays()
    return np.stack([mask_to_frame(pattern, geometry, 0.5, index) for pattern in patterns])


#: a value within this relative distance below a level counts as that level when rounding down: float32
#: holds a level k / L only to 6e-8 relative (a mask stored as float32, a TIFF); it adds at most 4.8e-7
#: of a ray's value, inside the budgets' margin (1e-6)
FLOAT32_LEVEL_SLACK = 4 * float(np.finfo(np.float32).eps)

def levels_down(mask, levels: int) -> np.ndarray:
    """Grey levels 0..``levels`` of a mask in [0, 1], rounded down (no ray gets more light than asked,
    so with B >= 0 no budget breaks), a level up to float32 rounding staying that level."""
    scaled = np.asarray(mask, dtype=np.float64) * levels
    return np.floor(scaled * (1 + FLOAT32_LEVEL_SLACK) + 1e-9).astype(np.int64)
