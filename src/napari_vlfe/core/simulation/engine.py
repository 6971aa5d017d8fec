"""Optical simulation of light-field excitation: scenes that declare their effects.

A :class:`Scene` holds a volume grid, spherical objects of class E/N/O (each with its own
transmission), both optical sides, the mask to apply and the list of optical **effects** it calls
for. :func:`simulate` composes exactly those effects and nothing else; the work of an effect that
is not listed is never done.

Effects (parameters in brackets):

``geometric`` (always)
    Each lit illumination ray deposits its intensity in the voxel it crosses in every plane, through
    the traversal the ray cast and B share (:mod:`~napari_vlfe.core.illumination.traversal`).
``attenuation`` []
    Rays lose intensity through objects: after crossing a voxel of an object its intensity is
    multiplied by that object's transmission (accumulated in log space; 0 is opaque).
``diffraction`` []
    The finite beam of each illumination ray. Three widths add in quadrature (as variances):
    the lenslet aperture (a box of width d = m/M in the sample: variance d^2/12), the angular
    width of one DMD pixel (a box of width |z| dtan, dtan the tangent step between neighbouring
    directions: variance (z dtan)^2/12), and the diffraction of the sub-aperture the pixel fills,
    a Gaussian beamlet with NA_b = NA / U, waist ``w0 = lambda / (pi NA_b)``, Rayleigh range
    ``z_R = pi n w0^2 / lambda`` and ``w(z) = w0 sqrt(1 + (z / z_R)^2)`` (sigma = w / 2). The
    nearest-voxel deposit already spreads light over one voxel (variance dx^2/12); every plane is
    blurred by a Gaussian with the remaining variance. No factor is fitted to the paper's figures.
``scattering`` [extinction_per_um, blur_um_per_um]
    Exponential extinction of the ballistic light, ``exp(-mu z)`` at depth z below the first plane,
    and the scattered remainder spread by a Gaussian of sigma ``b z``.
``misalignment`` [shift_um: [dx, dy], scale]
    The illumination rays land shifted and scaled against the nominal geometry the mask was
    computed for (a perturbed T).
``camera_noise`` [photons_per_unit, read_noise]
    Poisson shot noise and Gaussian read noise (in photons) on the re-recorded raw frame.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numba
import numpy as np
from scipy import ndimage

from napari_vlfe.core.grid import VolumeGrid, check_allocation
from napari_vlfe.core.illumination.raycast import LABEL_E, LABEL_N, LABEL_O, raycast_masks
from napari_vlfe.core.illumination.traversal import DEPOSIT, walk_rays
from napari_vlfe.core.metrics import contrast_ratio
from napari_vlfe.core.optics.rays import RayBundle, lenslet_index
from napari_vlfe.core.optics.sampling import OpticalSide
from napari_vlfe.core.progress import ProgressCallback, report
from napari_vlfe.core.simulation.scene import Scene, scene_labels

__all__ = ["SimulationResult", "simulate", "beam_sigma_um", "beamlet_sigma_um", "focus_mask", "light_field_focus_psf"]


# --- effects ------------------------------------------------------------------------------------

def _log_transmission(transmission: np.ndarray) -> np.ndarray:
    """The attenuation effect's input to the traversal: log alpha per voxel (-inf where opaque)."""
    with np.errstate(divide="ignore"):
        return np.log(transmission).ravel()


def _transport(rays_2d, iy, ix, grid: VolumeGrid, rays: RayBundle, log_alpha: np.ndarray | None) -> np.ndarray:
    """Light per voxel from every lit ray through the shared traversal (every voxel seen; with
    ``log_alpha``, attenuated by the voxels crossed before)."""
    n_voxels = int(np.prod(grid.shape))
    row_of_voxel = np.arange(n_voxels, dtype=np.int32).reshape(grid.shape)
    light = walk_rays(DEPOSIT, iy, ix, np.arange(grid.shape[0]), row_of_voxel,
                      np.zeros(n_voxels) if log_alpha is None else log_alpha, n_u=rays.n_directions, n_t=rays.n_t,
                      n_s=rays.n_s, intensity=rays_2d, n_rows_out=n_voxels, pupil=rays.pupil())
    return light.reshape(grid.shape)


def _tables(scene: Scene, rays: RayBundle):
    misalignment = scene.effect("misalignment")
    if misalignment is None:
        return rays.index_tables(scene.grid)
    # the DMD's rays land shifted and scaled against the nominal geometry (separable, exact tables)
    shift = misalignment.get("shift_um")
    scale = float(misalignment.get("scale"))
    if len(shift) != 2 or not scale > 0:
        raise ValueError(f"misalignment takes shift_um [dx, dy] and a positive scale, got {shift}, {scale}")
    grid = scene.grid
    moved = VolumeGrid(grid.shape, (grid.spacing_um[0], grid.spacing_um[1] / scale, grid.spacing_um[2] / scale),
                       (grid.origin_um[0], (grid.origin_um[1] - shift[1]) / scale, (grid.origin_um[2] - shift[0]) / scale))
    return rays.index_tables(moved)


# a Gaussian wider than this many times the plane is refused: its kernel would cost more than the
# whole simulation and spread nearly all the light out of the volume
MAX_BLUR_PLANES = 4.0


def _blur_planes(volume: np.ndarray, sigma_um: np.ndarray, grid: VolumeGrid, what: str = "blur") -> np.ndarray:
    sigma_um = np.asarray(sigma_um, dtype=np.float64)
    if not np.all(np.isfinite(sigma_um)) or np.any(sigma_um < 0):
        raise ValueError(f"{what}: the blur widths must be finite and >= 0")
    extent = MAX_BLUR_PLANES * max(grid.shape[1] * grid.spacing_um[1], grid.shape[2] * grid.spacing_um[2])
    if sigma_um.size and sigma_um.max() > extent:
        raise ValueError(f"{what}: a blur of sigma {sigma_um.max():.3g} um exceeds {MAX_BLUR_PLANES:g} times the "
                         f"volume's width ({extent:.3g} um); the light would leave the volume")
    out = np.empty_like(volume)
    for k in range(volume.shape[0]):
        sigma_px = (sigma_um[k] / grid.spacing_um[1], sigma_um[k] / grid.spacing_um[2])
        out[k] = ndimage.gaussian_filter(volume[k], sigma_px, mode="constant") if max(sigma_px) > 1e-3 else volume[k]
    return out


def beamlet_sigma_um(side: OpticalSide, n_directions: int, z_um: np.ndarray) -> np.ndarray:
    """Gaussian-beamlet sigma (um) of one ray at depth z (see the module docstring, diffraction)."""
    wavelength = side.wavelength_um
    na_beam = side.objective.numerical_aperture / n_directions
    w0 = wavelength / (math.pi * na_beam)
    z_rayleigh = math.pi * side.objective.immersion_index * w0**2 / wavelength
    return 0.5 * w0 * np.sqrt(1.0 + (np.asarray(z_um) / z_rayleigh) ** 2)


def beam_sigma_um(side: OpticalSide, n_directions: int, z_um: np.ndarray) -> np.ndarray:
    """Total lateral sigma (um) of one illumination ray's beam at depth z: lenslet aperture,
    angular pixel width and sub-aperture diffraction, added as variances."""
    z = np.asarray(z_um, dtype=np.float64)
    d = side.lateral_sample_spacing_um
    tangents = side.ray_direction_tangents(n_directions)
    # the tangent step between neighbouring directions, at the centre of the pupil (the smallest)
    d_tan = float(np.min(np.diff(tangents))) if n_directions > 1 else 2 * side.objective.numerical_aperture
    return np.sqrt(d * d / 12.0 + (z * d_tan) ** 2 / 12.0 + beamlet_sigma_um(side, n_directions, z) ** 2)


def beam_blur_sigma_um(side: OpticalSide, n_directions: int, z_um: np.ndarray, voxel_um: float) -> np.ndarray:
    """The blur still to apply after a nearest-voxel deposit (which spreads by voxel^2 / 12)."""
    return np.sqrt(np.maximum(beam_sigma_um(side, n_directions, z_um) ** 2 - voxel_um**2 / 12.0, 0.0))


@dataclass
class SimulationResult:
    illumination: np.ndarray  # (Z, Y, X) light per voxel
    labels: np.ndarray
    mask: np.ndarray
    metrics: dict
    timings_s: dict
    fluorescence: np.ndarray | None = None
    raw: np.ndarray | None = None


def simulate(scene: Scene, *, rerecord: bool = False, n_lenslets_imaging: tuple[int, int] | None = None,
             seed: int = 0, progress: ProgressCallback = None) -> SimulationResult:
    """Simulate a scene: the 3D illumination of its mask, with exactly the effects it lists.

    With ``rerecord``, also the fluorescence (illumination x the objects' emission) and the raw
    light field the imaging side would record of it (the paper's Fig. 2 "orange" row).

    Metrics: mean illumination at E and at N voxels and their ratio (the paper's contrast).
    """
    timings = {}
    rays = scene.rays()
    n_voxels = float(np.prod(scene.grid.shape))
    # a mask and its 2D copy per ray (float64), the illumination and a deposit buffer per thread per voxel
    check_allocation(16.0 * rays.n_rays + 8.0 * (2 + numba.get_num_threads()) * n_voxels,
                     f"simulating {rays.n_rays:,} rays in {int(n_voxels):,} voxels")
    start = time.perf_counter()
    labels, transmission = scene_labels(scene)
    if isinstance(scene.mask, str):
        mask = raycast_masks(labels, scene.grid, rays, (scene.mask,))[scene.mask]
    else:
        mask = np.asarray(scene.mask, dtype=np.float64)
        if mask.shape != rays.shape:
            raise ValueError(f"the scene's mask has shape {mask.shape}; its illumination rays are {rays.shape}")
    timings["mask"] = time.perf_counter() - start
    report(progress, 0, 4, "simulation: transport")
    start = time.perf_counter()
    iy, ix = _tables(scene, rays)
    rays_2d = rays.from_lightfield_layout(mask).astype(np.float64)
    n_y, n_x = scene.grid.shape[1:]
    if scene.effect("attenuation") is not None:
        illumination = _transport(rays_2d, iy, ix, scene.grid, rays, _log_transmission(transmission))
        timings["attenuation"] = time.perf_counter() - start
    else:
        illumination = _transport(rays_2d, iy, ix, scene.grid, rays, None)
        timings["geometric"] = time.perf_counter() - start
    z_depth = scene.grid.z_um
    if scene.effect("diffraction") is not None:
        report(progress, 1, 4, "simulation: diffraction")
        start = time.perf_counter()
        illumination = _blur_planes(illumination, beam_blur_sigma_um(scene.illumination, rays.n_directions, z_depth,
                                                                     scene.grid.spacing_um[2]), scene.grid)
        timings["diffraction"] = time.perf_counter() - start
    scattering = scene.effect("scattering")
    if scattering is not None:
        report(progress, 2, 4, "simulation: scattering")
        start = time.perf_counter()
        mu = float(scattering.get("extinction_per_um"))
        b = float(scattering.get("blur_um_per_um"))
        if not (math.isfinite(mu) and math.isfinite(b)) or mu < 0 or b < 0:
            raise ValueError(f"scattering extinction_per_um and blur_um_per_um must be finite and >= 0, got {mu}, {b}")
        depth = z_depth - z_depth[0]
        ballistic = np.exp(-mu * depth)[:, None, None]
        scattered = _blur_planes(illumination, b * depth, scene.grid, "scattering blur_um_per_um")
        illumination = ballistic * illumination + (1.0 - ballistic) * scattered
        timings["scattering"] = time.perf_counter() - start
    illumination = np.clip(illumination, 0.0, None)
    is_e, is_n = labels == LABEL_E, labels == LABEL_N
    mean_e = float(illumination[is_e].mean()) if is_e.any() else 0.0
    mean_n = float(illumination[is_n].mean()) if is_n.any() else 0.0
    metrics = {"mean_e": mean_e, "mean_n": mean_n, "n_leakage_zero": bool(not is_n.any() or mean_n == 0.0),
               "contrast": contrast_ratio(mean_e, mean_n)}
    result = SimulationResult(illumination.astype(np.float32), labels, mask.astype(np.float32), metrics, timings)
    if rerecord:
        report(progress, 3, 4, "simulation: re-recording")
        start = time.perf_counter()
        result.fluorescence, raw = _rerecord(scene, labels, illumination, n_lenslets_imaging, seed)
        timings["rerecord"] = time.perf_counter() - start
        noise = scene.effect("camera_noise")
        if noise is not None:
            start = time.perf_counter()
            raw = _camera_noise(raw, noise, seed)
            timings["camera_noise"] = time.perf_counter() - start
        result.raw = raw.astype(np.float32)
    report(progress, 4, 4, "simulation: done")
    return result


def _rerecord(scene: Scene, labels, illumination, n_lenslets, seed):
    from napari_vlfe.core.grid import Volume
    from napari_vlfe.core.imaging.calibration import LensletGrid
    from napari_vlfe.core.imaging.forward import project_volume
    from napari_vlfe.core.imaging.lightfield import encode_raw

    fluorescence = (illumination * (labels != LABEL_O)).astype(np.float32)
    side = scene.imaging
    d = side.lateral_sample_spacing_um
    if n_lenslets is None:
        n_lenslets = (max(1, int(round(scene.grid.shape[1] * scene.grid.spacing_um[1] / d))),
                      max(1, int(round(scene.grid.shape[2] * scene.grid.spacing_um[2] / d))))
    n = max(1, int(round(side.lenslet_pitch_px)))
    lf = project_volume(Volume(fluorescence, scene.grid), side, n_lenslets, n)
    pitch = side.lenslet_pitch_px
    shape = (int(math.ceil(n_lenslets[0] * pitch)) + 4, int(math.ceil(n_lenslets[1] * pitch)) + 4)
    raw = encode_raw(lf, LensletGrid.regular(pitch, shape, n_lenslets=n_lenslets), shape).astype(np.float64)
    return fluorescence, raw


def _camera_noise(raw: np.ndarray, noise, seed: int) -> np.ndarray:
    """Poisson shot noise on ``photons_per_unit`` photons per unit of light, plus Gaussian read noise."""
    photons = float(noise.get("photons_per_unit"))
    read = float(noise.get("read_noise"))
    if photons <= 0 or read < 0:
        raise ValueError(f"camera_noise needs photons_per_unit > 0 and read_noise >= 0, got {photons}, {read}")
    rng = np.random.default_rng(seed)
    raw = rng.poisson(np.clip(raw * photons, 0, None)).astype(np.float64) + rng.normal(0, read, raw.shape)
    return np.clip(raw, 0, None)


def focus_mask(rays: RayBundle, point_um) -> np.ndarray:
    """The mask that focuses on one point (z, y, x): for each direction inside the NA, the ray passing
    nearest it."""
    z, y, x = (float(v) for v in point_um)
    tangents = rays.tangents()
    d = rays.lenslet_spacing_um
    s = np.rint(lenslet_index(x - z * tangents, rays.n_s, d)).astype(int)  # per u
    t = np.rint(lenslet_index(y - z * tangents, rays.n_t, d)).astype(int)  # per v
    mask = np.zeros(rays.shape, np.float32)
    pupil = rays.pupil()
    for v in range(rays.n_directions):
        for u in range(rays.n_directions):
            if pupil[v, u] and 0 <= s[u] < rays.n_s and 0 <= t[v] < rays.n_t:
                mask[v, u, t[v], s[u]] = 1.0
    return mask


def light_field_focus_psf(side: OpticalSide, z_focus_um: float, half_extent_um: float = 12.0,
                          spacing_um: float = 0.5, imaging: OpticalSide | None = None):
    """Illumination around a light-field focus at (z_focus, 0, 0) with the diffraction effect, and its
    lateral and axial FWHM (um). Returns (illumination, grid, lateral_fwhm_um, axial_fwhm_um)."""
    from napari_vlfe.core.metrics import fwhm

    n = int(round(half_extent_um / spacing_um))
    axis = (np.arange(2 * n + 1) - n) * spacing_um
    grid = VolumeGrid((axis.size, axis.size, axis.size), (spacing_um,) * 3, (z_focus_um - n * spacing_um,
                                                                            -n * spacing_um, -n * spacing_um))
    rays = RayBundle.from_side(side)
    mask = focus_mask(rays, (z_focus_um, 0.0, 0.0))
    scene = Scene(grid, [], imaging or side, side, mask, ["diffraction"], name="focus",
                  labels=np.zeros(grid.shape, np.uint8))
    illumination = simulate(scene).illumination.astype(np.float64)
    k, j, i = np.unravel_index(np.argmax(illumination), illumination.shape)
    lateral = 0.5 * (fwhm(illumination[k, j, :], spacing_um) + fwhm(illumination[k, :, i], spacing_um))
    axial = fwhm(illumination[:, j, i], spacing_um)
    return illumination, grid, lateral, axial
