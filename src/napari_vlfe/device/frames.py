"""DMD frames of an illumination mask: grey levels as binary-weighted bit planes or equal exposures, the
exposures a DLPC900 pattern sequence gives them, and frames written as image files.

Where a mask's rays fall on the mirrors (the MLA2 geometry, mask <-> binary frame) is optics and
lives in :mod:`napari_vlfe.core.optics.mla2`; this module adds what the mirrors can show: levels,
bit planes and exposures.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from napari_vlfe.core.io.atomic import atomic_path, write_text_atomic
from napari_vlfe.core.optics.mla2 import Mla2Geometry, check_mask, levels_down, mask_to_frame
from napari_vlfe.core.optics.rays import RayBundle

__all__ = ["ROUNDINGS", "mask_to_bitplanes", "mask_to_equal_frames", "mask_to_dmd_frames", "quantise", "save_frames",
           "image_to_bitplanes", "bitplane_exposures_us", "grey_sequence_timing"]


ROUNDINGS = ("nearest", "down")


def quantise(mask, levels: int, rounding: str = "nearest") -> np.ndarray:
    """Grey levels 0..``levels`` of a mask in [0, 1]: to the nearest level, or down, so that no ray
    gets more light than asked (with B >= 0, no voxel's dose rises: every N budget still holds)."""
    if rounding not in ROUNDINGS:
        raise ValueError(f"rounding must be one of {ROUNDINGS}, got {rounding!r}")
    values = np.asarray(mask)
    if values.dtype != bool and values.size and not (np.isfinite(values).all() and values.min() >= 0
                                                    and values.max() <= 1):
        raise ValueError("mask must hold finite values in [0, 1] (NaN, inf or values outside would become "
                         "arbitrary grey levels)")
    if rounding == "down":
        return levels_down(mask, levels)
    return np.rint(np.asarray(mask, dtype=np.float64) * levels).astype(np.int64)


def bitplane_exposures_us(exposure_us: int, bit_depth: int) -> np.ndarray:
    """Integer exposures of ``bit_depth`` binary-weighted bit planes that add up to ``exposure_us``.

    Plane b lasts ``C(b + 1) - C(b)`` microseconds with ``C(k) = round(E (2^k - 1) / (2^B - 1))``
    (halves up): each plane is E 2^b / (2^B - 1) rounded with the rounding carried from the planes
    below, so the planes sum to E exactly and a fully-on mirror gets the whole exposure.

    Notes
    -----
    For a grey level g (bits g_b) the light is ``sum_b g_b E_b``; against the ideal ``g E / (2^B - 1)``
    each run of consecutive set bits i..j contributes ``delta(j + 1) - delta(i)`` with
    ``|delta| <= 1/2`` us (the rounding of C), so the light is within ``ceil(B / 2)`` us of the ideal
    for every level: at most 4 us at 8 planes, 0.04 of the shortest plane the controller allows
    (105 us). The old rule, ``lsb = E // (2^B - 1)``, left ``E mod (2^B - 1)`` us off the top and
    scaled every level by the same shortfall (a fully-on mirror got 9,954 of 10,000 us at 6 planes,
    26,775 of 27,029 at 8).
    """
    if isinstance(bit_depth, bool) or int(bit_depth) != bit_depth or not 1 <= bit_depth <= 8:
        raise ValueError(f"bit_depth must be an integer in [1, 8], got {bit_depth!r}")
    if isinstance(exposure_us, bool) or not isinstance(exposure_us, (int, np.integer)) or exposure_us < 1:
        raise ValueError(f"exposure_us must be a positive whole number of microseconds, got {exposure_us!r}")
    levels = (1 << int(bit_depth)) - 1
    k = np.arange(int(bit_depth) + 1, dtype=np.int64)
    # C(k) = floor(E (2^k - 1) / levels + 1/2), in integers
    cumulative = (2 * int(exposure_us) * ((np.int64(1) << k) - 1) + levels) // (2 * levels)
    return np.diff(cumulative)


def grey_sequence_timing(exposures_us, dark_time_us: int = 0, wait_for_trigger: bool = False
                         ) -> tuple[list[int], list[int], list[bool]]:
    """Per-pattern exposures, dark times and trigger flags for one mask shown as several frames.

    A grey mask's bit planes are one exposure: only its first plane waits for a trigger (a camera
    frame starts the mask, the planes after it run on the controller's clock) and the dark time
    follows its last plane, so a camera-triggered grey mask takes one trigger and one dark gap, as
    a binary one does.
    """
    exposures = [int(e) for e in np.asarray(exposures_us).ravel()]
    if not exposures:
        raise ValueError("exposures_us must hold at least one exposure")
    n = len(exposures)
    darks = [0] * (n - 1) + [int(dark_time_us)]
    waits = [bool(wait_for_trigger)] + [False] * (n - 1)
    return exposures, darks, waits


def mask_to_bitplanes(mask, geometry: Mla2Geometry, bit_depth: int = 8,
                      rounding: str = "nearest") -> tuple[np.ndarray, np.ndarray]:
    """A continuous mask in [0, 1] as ``bit_depth`` binary frames and their relative exposures 2^b.

    Shown in sequence with exposures proportional to the weights, the time-averaged intensity of
    each ray is its value quantised to 2^bit_depth - 1 levels (how a DMD makes grey), to the
    nearest level or down (:func:`quantise`).
    """
    if isinstance(bit_depth, bool) or int(bit_depth) != bit_depth or not 1 <= bit_depth <= 8:
        raise ValueError(f"bit_depth must be an integer in [1, 8], got {bit_depth!r}")
    mask = check_mask(mask, geometry)
    if mask.min() < 0 or mask.max() > 1:
        raise ValueError("mask values must lie in [0, 1]")
    levels = (1 << bit_depth) - 1
    quantised = quantise(mask, levels, rounding)
    index = geometry.pixel_rays()
    frames = np.stack([mask_to_frame((quantised >> b) & 1, geometry, 0.5, index) for b in range(bit_depth)])
    return frames, (2.0 ** np.arange(bit_depth)) / levels


def mask_to_dmd_frames(mask, rays: RayBundle, dmd_shape: tuple[int, int] | None = None, *, exposure_us: int = 10_000,
                       bit_depth: int = 6, min_exposure_us: int = 105,
                       rounding: str = "nearest") -> tuple[np.ndarray, np.ndarray]:
    """The frames a DMD shows for a mask and the exposure of each, in integer microseconds: the one
    rule used by the writer, the DMD dock and the demo.

    Parameters
    ----------
    mask : (V, U, T, S) array in [0, 1]
        The fraction of ``exposure_us`` each ray is to be on.
    rays : RayBundle
        The illumination rays of the mask.
    dmd_shape : (height, width), optional
        The DMD the frames are for (a connected controller's size); default the set-up's DMD. The
        lenslet block is centred on it at the nominal pitch m/p (:meth:`Mla2Geometry.nominal`).
    exposure_us : int
        The exposure of a mirror that is fully on.
    bit_depth : int
        Bit planes for a continuous mask (its grey levels are ``round(r * (2^bit_depth - 1))``).
    min_exposure_us : int
        The controller's shortest 1-bit exposure (105 us on the DLP6500 and DLP9000, DLPU018).
    rounding : "nearest" or "down"
        How a continuous mask is quantised to grey levels; "down" never gives a ray a level above
        its value, so a dose mask keeps every N budget on the mirrors (:func:`quantise`), to within
        the integer microseconds of the planes (a level's light may pass its share of the exposure
        by up to ceil(bit_depth / 2) us: 3 us, 3e-4 of a 10 ms exposure at 6 planes).

    Returns
    -------
    frames : (K, H, W) bool
        One frame for a binary mask; ``bit_depth`` bit planes, least significant first, for a
        continuous one.
    exposures_us : (K,) int64
        ``[exposure_us]`` for a binary mask; for bit plane b, ``exposure_us 2^b / (2^bit_depth - 1)``
        rounded with the rounding carried (:func:`bitplane_exposures_us`): the planes add up to
        ``exposure_us``, so a fully-on mirror gets all of it, and grey level g gets
        ``g exposure_us / (2^bit_depth - 1)`` within ``ceil(bit_depth / 2)`` us.
    """
    mask = np.asarray(mask, dtype=np.float32)
    geometry = Mla2Geometry.nominal(rays, dmd_shape)
    check_mask(mask, geometry)
    if mask.size and (mask.min() < 0 or mask.max() > 1):
        raise ValueError(f"mask values must lie in [0, 1], got [{mask.min():g}, {mask.max():g}]")
    if isinstance(exposure_us, bool) or not isinstance(exposure_us, (int, np.integer)) or exposure_us < 1:
        raise ValueError(f"exposure_us must be a positive whole number of microseconds, got {exposure_us!r}")
    if np.isin(mask, (0.0, 1.0)).all():
        if exposure_us < min_exposure_us:
            raise ValueError(f"exposure_us must be at least {min_exposure_us} us, got {exposure_us}")
        return mask_to_frame(mask, geometry)[None], np.array([int(exposure_us)], dtype=np.int64)
    exposures = bitplane_exposures_us(exposure_us, bit_depth)
    if exposures[0] < min_exposure_us:
        levels = (1 << int(bit_depth)) - 1
        raise ValueError(f"exposure_us = {exposure_us} us gives a least significant bit plane of {exposures[0]} us "
                         f"with {bit_depth} bit planes; it must be at least {min_exposure_us} us (the 1-bit block-load "
                         f"minimum, DLPU018): use exposure_us >= {_shortest_total(min_exposure_us, levels)} or fewer "
                         "bit planes")
    frames, _ = mask_to_bitplanes(mask, geometry, int(bit_depth), rounding)
    return frames, exposures


def _shortest_total(min_exposure_us: int, levels: int) -> int:
    """The shortest exposure whose least significant plane (round(E / levels)) lasts min_exposure_us."""
    return int(levels * min_exposure_us - levels // 2)


def mask_to_equal_frames(mask, geometry: Mla2Geometry, n_frames: int, rounding: str = "nearest") -> np.ndarray:
    """A continuous mask in [0, 1] as ``n_frames`` binary frames of equal exposure (temporal dither).

    A ray of value r is on in n = r * n_frames frames (quantised, :func:`quantise`), spread evenly
    over the sequence (frame k is on when floor((k + 1) n / K) > floor(k n / K)), so its time
    average is n / K. K frames give K + 1 grey levels where K bit planes give 2^K; they need no
    exposure shorter than exposure / K (bit planes need exposure / (2^K - 1) for the least
    significant plane).

    Returns
    -------
    (K, H, W) bool
    """
    if isinstance(n_frames, bool) or int(n_frames) != n_frames or not 1 <= n_frames <= 400:
        raise ValueError(f"n_frames must be an integer in [1, 400], got {n_frames!r}")
    mask = check_mask(mask, geometry)
    if mask.size and (mask.min() < 0 or mask.max() > 1):
        raise ValueError("mask values must lie in [0, 1]")
    k_frames = int(n_frames)
    on = quantise(mask, k_frames, rounding)
    index = geometry.pixel_rays()
    frames = [mask_to_frame((((k + 1) * on) // k_frames - (k * on) // k_frames), geometry, 0.5, index)
              for k in range(k_frames)]
    return np.stack(frames)


def image_to_bitplanes(image, exposure_us: int, min_exposure_us: int = 105) -> tuple[np.ndarray, np.ndarray]:
    """An 8-bit grey DMD image as binary bit planes and their exposures (integer us).

    An image of only 0 and 255 is one frame of ``exposure_us``. A grey image is cut to the
    most bits whose least significant plane still lasts ``min_exposure_us`` (the controller's
    shortest 1-bit exposure, DLPU018): with k planes each pixel shows level
    ``floor(g (2^k - 1) / 255)`` of ``2^k - 1`` (rounded down, so no mirror is brighter than
    asked), the planes lasting :func:`bitplane_exposures_us` (they add up to ``exposure_us``).

    Returns
    -------
    frames : (K, H, W) bool, least significant first
    exposures_us : (K,) int64
    """
    image = np.asarray(image)
    if image.ndim != 2 or image.dtype != np.uint8:
        raise ValueError(f"image must be a 2D uint8 DMD image, got {image.dtype} of shape {image.shape}")
    if isinstance(exposure_us, bool) or not isinstance(exposure_us, (int, np.integer)) or exposure_us < min_exposure_us:
        raise ValueError(f"exposure_us must be a whole number of microseconds >= {min_exposure_us}, got {exposure_us!r}")
    if set(np.unique(image).tolist()) <= {0, 255}:  # a binary image: one frame
        return (image > 0)[None], np.array([int(exposure_us)], dtype=np.int64)
    bits = 8
    while bits > 1 and bitplane_exposures_us(exposure_us, bits)[0] < min_exposure_us:
        bits -= 1
    levels = (image.astype(np.int64) * ((1 << bits) - 1)) // 255
    frames = np.stack([((levels >> b) & 1).astype(bool) for b in range(bits)])
    return frames, bitplane_exposures_us(exposure_us, bits)


def save_frames(frames: np.ndarray, folder: str | os.PathLike, prefix: str = "frame",
                exposures_us: list[int] | None = None) -> list[Path]:
    """Write frames as 1-bit-valued PNGs (0/255), atomically, with a ``sequence.json`` index."""
    import json

    import imageio.v3 as iio

    frames = np.asarray(frames)
    if frames.ndim != 3:
        raise ValueError(f"frames must be (N, H, W), got shape {frames.shape}")
    if frames.dtype != bool:
        on = (frames == 1) | (frames == 255)
        if not (on | (frames == 0)).all():  # NaN or 0.3 would be written as "on"
            raise ValueError("frames must be binary: bool, or numbers 0 and 1 (or 0 and 255)")
        frames = on
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for k, frame in enumerate(frames):
        path = folder / f"{prefix}_{k:03d}.png"
        with atomic_path(path) as tmp:
            iio.imwrite(tmp, frame.astype(np.uint8) * 255, extension=".png")
        paths.append(path)
    index = {"frames": [p.name for p in paths], "shape": list(frames.shape[1:])}
    if exposures_us is not None:
        index["exposures_us"] = [int(e) for e in exposures_us]
    write_text_atomic(folder / f"{prefix}_sequence.json", json.dumps(index, indent=2, allow_nan=False) + "\n")
    return paths
