"""Forward model of light-field imaging: a known volume -> light field -> raw sensor frame.

Used to check the inverse pipeline (decode, refocus, deconvolve) on scenes with a known answer,
such as the paper's fluorescent microspheres, and to predict re-recordings.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from napari_vlfe.core.grid import Volume, VolumeGrid, sphere_coverage
from napari_vlfe.core.imaging._projector import forward_project_plane
from napari_vlfe.core.imaging.calibration import LensletGrid
from napari_vlfe.core.imaging.lightfield import LightField, encode_raw
from napari_vlfe.core.optics.rays import pupil_mask
from napari_vlfe.core.optics.sampling import OpticalSide
from napari_vlfe.core.progress import ProgressCallback, report

__all__ = ["project_volume", "microsphere_volume", "SyntheticSample", "synthetic_microsphere_sample"]


def project_volume(
    volume: Volume,
    side: OpticalSide,
    n_lenslets: tuple[int, int],
    n_directions: int,
    progress: ProgressCallback = None,
) -> LightField:
    """Light field emitted by a fluorescent volume, ``L[v,u,t,s] = sum_z vol(x_ray(z), y_ray(z), z)``.

    Parameters
    ----------
    volume : Volume
        Emission density on a grid (um); transparent, no scattering.
    side : OpticalSide
        Imaging optics: lenslet spacing m/M and ray directions.
    n_lenslets : (T, S)
    n_directions : int
        U = V.

    Notes
    -----
    Each ray integrates the emission it meets plane by plane (linear interpolation laterally, one
    sample per grid plane), the exact transpose of the refocusing operator of
    :func:`~.refocus.focal_stack` before its normalisation. Rays outside the NA carry nothing.

    References
    ----------
    .. [1] M. Levoy et al., "Light field microscopy", ACM Trans. Graph. 25, 924-934 (2006).

    Examples
    --------
    A point on the axis at the native plane lights the central lenslet alone, in every direction:

    >>> import numpy as np
    >>> from napari_vlfe.core import Volume, VolumeGrid, paper_60x_setup
    >>> side = paper_60x_setup().imaging
    >>> d = side.lateral_sample_spacing_um
    >>> grid = VolumeGrid.centred([0.0], 5, 5, d, d)
    >>> point = np.zeros(grid.shape, np.float32)
    >>> point[0, 2, 2] = 1
    >>> lightfield = project_volume(Volume(point, grid), side, (5, 5), 9)
    >>> per_lenslet = lightfield.data.sum(axis=(0, 1))
    >>> bool(per_lenslet[2, 2] > 0 and per_lenslet.sum() == per_lenslet[2, 2])
    True
    """
    data = np.asarray(volume.data, dtype=np.float32)
    if not np.all(np.isfinite(data)):
        raise ValueError("volume contains NaN or inf; expected finite emission values")
    n_t, n_s = (int(v) for v in n_lenslets)
    n = int(n_directions)
    if n_t < 1 or n_s < 1 or n < 1:
        raise ValueError(f"n_lenslets and n_directions must be positive, got {n_lenslets}, {n_directions}")
    slope_y, slope_x = side.ray_slopes(n, n)
    aperture = pupil_mask(n, n)
    d = side.lateral_sample_spacing_um
    grid = volume.grid
    lf = np.zeros((n, n, n_t, n_s), dtype=np.float64)
    for k, z in enumerate(grid.z_um):
        report(progress, k, grid.shape[0], "forward projection")
        plane = data[k]
        if not plane.any():
            continue
        forward_project_plane(plane, aperture, slope_y, slope_x, d, z, grid.y_um, grid.x_um, lf)
    report(progress, grid.shape[0], grid.shape[0], "forward projection")
    lf = np.where(aperture[:, :, None, None], lf, 0.0).astype(np.float32)
    return LightField(data=lf, side=side, aperture=aperture)


def microsphere_volume(grid: VolumeGrid, centres_um, radii_um, brightness=1.0, supersample: int = 3) -> Volume:
    """Uniformly fluorescent spheres on a grid; each voxel holds the covered fraction (area-sampled).

    Parameters
    ----------
    centres_um : (N, 3) array of (z, y, x) in um
    radii_um : float or (N,) array
    brightness : float or (N,) array
    supersample : int
        Sub-samples per voxel and axis used to estimate the covered fraction.
    """
    centres = np.atleast_2d(np.asarray(centres_um, dtype=np.float64))
    if centres.shape[1] != 3:
        raise ValueError(f"centres_um must have shape (N, 3) as (z, y, x), got {centres.shape}")
    radii = np.broadcast_to(np.asarray(radii_um, dtype=np.float64), (centres.shape[0],))
    bright = np.broadcast_to(np.asarray(brightness, dtype=np.float64), (centres.shape[0],))
    if np.any(radii <= 0):
        raise ValueError("radii_um must be positive")
    out = np.zeros(grid.shape, dtype=np.float32)
    for c, r, b in zip(centres, radii, bright):
        region, fraction = sphere_coverage(grid, c, r, supersample)
        out[region] += (b * fraction).astype(np.float32)
    return Volume(out, grid, kind="emission")


@dataclass
class SyntheticSample:
    """A raw frame rendered from a known volume, with its white and dark frames and true geometry."""

    raw: np.ndarray
    white: np.ndarray
    dark: np.ndarray
    truth: Volume
    lightfield: LightField
    lenslet_grid: LensletGrid
    side: OpticalSide


def synthetic_microsphere_sample(
    side: OpticalSide,
    n_lenslets: tuple[int, int] = (24, 24),
    centres_um=None,
    radii_um=None,
    depths_um=None,
    lenslet_pitch_px: float | None = None,
    rotation_deg: float = 0.0,
    dark_level: float = 100.0,
    peak_counts: float = 2000.0,
    seed: int | None = 0,
    n_directions: int | None = None,
    image_shape: tuple[int, int] | None = None,
) -> SyntheticSample:
    """Render a light-field frame of fluorescent microspheres through ``side``'s geometry.

    The lateral grid is the lenslet grid (spacing m/M); the axial grid is ``depths_um`` (default:
    spacing S over F). With ``seed`` not None, Poisson shot noise and a Gaussian read noise of 2
    counts are added; white and dark frames come from the same geometry. ``image_shape`` pads the
    sensor to a given size (the lenslet block stays centred).
    """
    pitch = side.lenslet_pitch_px if lenslet_pitch_px is None else float(lenslet_pitch_px)
    n_t, n_s = n_lenslets
    n = n_directions or max(1, int(round(pitch)))
    depths = side.default_depths_um() if depths_um is None else np.asarray(depths_um, dtype=np.float64)
    d = side.lateral_sample_spacing_um
    grid = VolumeGrid.centred(depths, n_t, n_s, d, d)
    if centres_um is None:
        centres_um = [(0.0, 0.0, 0.0)]
    if radii_um is None:
        radii_um = d
    truth = microsphere_volume(grid, centres_um, radii_um)
    lightfield = project_volume(truth, side, (n_t, n_s), n)
    margin = 2
    theta = math.radians(rotation_deg)
    extent = pitch * (abs(math.cos(theta)) + abs(math.sin(theta)))
    shape = (int(math.ceil(n_t * extent)) + 2 * margin, int(math.ceil(n_s * extent)) + 2 * margin)
    if image_shape is not None:
        if image_shape[0] < shape[0] or image_shape[1] < shape[1]:
            raise ValueError(f"image_shape {image_shape} is smaller than the {shape} the lenslets need")
        shape = tuple(int(v) for v in image_shape)
    lenslet_grid = LensletGrid.regular(pitch, shape, rotation_deg, n_lenslets=(n_t, n_s))
    if (lenslet_grid.n_t, lenslet_grid.n_s) != (n_t, n_s):
        raise ValueError(f"cannot place {n_t} x {n_s} lenslets of {pitch} px on a {shape} sensor")
    signal = encode_raw(lightfield, lenslet_grid, shape)
    white_lf = LightField(np.ones_like(lightfield.data), side, lightfield.aperture)
    white = encode_raw(white_lf, lenslet_grid, shape)
    scale = peak_counts / max(float(signal.max()), 1e-12)
    signal = signal * scale
    white = white / max(float(white.max()), 1e-12) * 20000.0
    rng = np.random.default_rng(seed) if seed is not None else None
    dark = np.full(shape, dark_level, dtype=np.float32)
    if rng is not None:
        signal = rng.poisson(np.clip(signal, 0, None)).astype(np.float32) + rng.normal(0, 2.0, shape).astype(np.float32)
        dark = dark + rng.normal(0, 2.0, shape).astype(np.float32)
    raw = np.clip(signal + dark_level, 0, 65535).astype(np.uint16)
    white = np.clip(white + dark_level, 0, 65535).astype(np.uint16)
    dark = np.clip(dark, 0, 65535).astype(np.uint16)
    return SyntheticSample(raw=raw, white=white, dark=dark, truth=truth, lightfield=lightfield,
                           lenslet_grid=lenslet_grid, side=side)
