"""Optical simulation of light-field excitation: scenes that declare their effects.

A :class:`Scene` holds a volume grid, spherical objects of class E/N/O (each with its own
transmission), both optical sides, the mask to apply and the list of optical **effects** it calls
for. :func:`simulate` composes exactly those effects and nothing else; the work of an effect that
is not listed is never done.

Effects (parameters in brackets):

``geometric`` (always)
    Each lit illumination ray is a line from its lenslet's centre along its direction (the 2D sine
    condition); it deposits its intensity times its chord over dz in every voxel it enters, through
    the exact traversal the ray cast and B share (:mod:`~napari_vlfe.core.illumination.traversal`).
    A voxel crossed along the axis receives the ray's intensity, an oblique chord more, a clipped
    corner less: the line integrated over each cell.
``attenuation`` []
    Rays lose intensity through objects: a voxel of transmission alpha crossed along a chord l
    multiplies it by ``alpha^(l / dz)`` (accumulated in log space; 0 is opaque).
``diffraction`` [directions_per_pixel]
    The beam of each illumination ray: the tube of light its DMD pixel sends through its lenslet,
    widened by the lenslet aperture's diffraction. The pixel's cell of directions (a square of side
    ``2 NA / (n U)`` in direction cosines, wider in slope towards the pupil's edge under the sine
    condition) is convolved with the aperture's far-field spread (``sinc^2`` of a square of side
    d = m / M, as a Gaussian of the same FWHM, ``sigma_k = 0.376 lambda / (n d)``) and covered by
    ``q x q`` sub-rays at the medians of equal-probability parts (``directions_per_pixel`` = q),
    each walked with the exact traversal and weight 1 / q^2 (sub-rays outside the NA carry
    nothing). Every plane is then convolved with the lenslet aperture (a box of width d), integrated
    exactly over each voxel: near z = 0 the beam is the aperture, far from it the angular spread.
    No factor is fitted to the paper's figures.
``wave_optics`` [directions_per_pixel]
    Scalar wave optics instead of rays (:mod:`~napari_vlfe.core.simulation.wave`): each lit pixel's
    tilted plane wave through its lenslet's aperture, propagated by the angular spectrum through the
    objective's pupil, incoherent over pixels and over ``q x q`` points across each pixel, the
    intensity integrated over voxels. It replaces the geometric transport, so it cannot be combined
    with ``diffraction``, ``attenuation`` or ``misalignment``; it costs one FFT per direction, point
    and plane.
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
from typing import NamedTuple

import numba
import numpy as np
from scipy import ndimage

from napari_vlfe.core.grid import VolumeGrid, check_allocation
from napari_vlfe.core.illumination.raycast import raycast_masks
from napari_vlfe.core.illumination.traversal import DEPOSIT, walk_rays
from napari_vlfe.core.labels import LABEL_E, LABEL_N, LABEL_O
from napari_vlfe.core.metrics import contrast_ratio
from napari_vlfe.core.optics.beams import beam_kernel, beam_sub_rays
from napari_vlfe.core.optics.rays import RayBundle, lenslet_index
from napari_vlfe.core.optics.sampling import OpticalSide
from napari_vlfe.core.progress import ProgressCallback, report
from napari_vlfe.core.simulation.scene import Effect, Scene, scene_labels
from napari_vlfe.core.simulation.wave import wave_illumination

__all__ = ["IlluminationMetrics", "SimulationResult", "simulate", "simulated_dose", "focus_mask", "light_field_focus_psf"]


# --- effects ------------------------------------------------------------------------------------

def _log_transmission(transmission: np.ndarray) -> np.ndarray:
    """The attenuation effect's input to the traversal: log alpha per voxel (-inf where opaque)."""
    with np.errstate(divide="ignore"):
        return np.log(transmission).ravel()


def _ray_geometry(scene: Scene, rays: RayBundle):
    """Lenslet positions (y, x at z = 0) and slopes of the rays as they land in the sample.

    With ``misalignment`` the DMD's rays land shifted and scaled against the nominal geometry the
    mask was computed for: position ``scale * x + shift``, slope ``scale * slope`` (a perturbed T)."""
    lens_y, lens_x = rays.lenslet_y_um(), rays.lenslet_x_um()
    misalignment = scene.effect("misalignment")
    if misalignment is None:
        return lens_y, lens_x, 1.0
    shift = misalignment.get("shift_um")
    scale = float(misalignment.get("scale"))
    if len(shift) != 2 or not scale > 0:
        raise ValueError(f"misalignment takes shift_um [dx, dy] and a positive scale, got {shift}, {scale}")
    return scale * lens_y + float(shift[1]), scale * lens_x + float(shift[0]), scale


def _transport(intensity, scene: Scene, rays: RayBundle, log_alpha: np.ndarray | None, slopes,
               sub_weight=None) -> np.ndarray:
    """Light per voxel from every lit ray through the shared exact traversal (every voxel seen;
    with ``log_alpha``, attenuated by the voxels crossed before)."""
    grid = scene.grid
    n_voxels = int(np.prod(grid.shape))
    lens_y, lens_x, scale = _ray_geometry(scene, rays)
    slope_y, slope_x = slopes
    # every voxel is a row of its own (row_of_voxel None): no table read at each step
    light = walk_rays(DEPOSIT, grid, lens_y, lens_x, scale * slope_y, scale * slope_x, None,
                      np.zeros(n_voxels) if log_alpha is None else log_alpha, intensity=intensity,
                      n_rows_out=n_voxels, pupil=rays.pupil(), sub_weight=sub_weight)
    return light.reshape(grid.shape)


def _beam_planes(volume: np.ndarray, grid: VolumeGrid, box_um: float) -> np.ndarray:
    """Each plane convolved laterally with the lenslet aperture's box, integrated over the cells
    (zero outside the volume); the kernel is the same in every plane."""
    _, dy, dx = grid.spacing_um
    along_x = ndimage.convolve1d(volume, beam_kernel(dx, box_um, 0.0), axis=2, mode="constant")
    return ndimage.convolve1d(along_x, beam_kernel(dy, box_um, 0.0), axis=1, mode="constant")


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


class IlluminationMetrics(NamedTuple):
    """The simulated light at E and N: means per voxel, whether N is exactly dark, their contrast
    (:func:`~napari_vlfe.core.metrics.contrast_ratio`: infinite when N is dark and E lit)."""

    mean_e: float
    mean_n: float
    n_leakage_zero: bool
    contrast: float


@dataclass
class SimulationResult:
    """What :func:`simulate` computed: the light per voxel (Z, Y, X), the labels and the mask it used,
    the metrics, each effect's time (s, by effect name), and with ``rerecord`` the fluorescence and
    the re-recorded raw frame."""

    illumination: np.ndarray  # (Z, Y, X) light per voxel
    labels: np.ndarray
    mask: np.ndarray
    metrics: IlluminationMetrics
    timings_s: dict
    fluorescence: np.ndarray | None = None
    raw: np.ndarray | None = None


def simulate(scene: Scene, *, rerecord: bool = False, n_lenslets_imaging: tuple[int, int] | None = None,
             seed: int = 0, progress: ProgressCallback = None) -> SimulationResult:
    """Simulate a scene: the 3D illumination of its mask, with exactly the effects it lists.

    With ``rerecord``, also the fluorescence (illumination x the objects' emission) and the raw
    light field the imaging side would record of it (the paper's Fig. 2 "orange" row).

    Metrics: mean illumination at E and at N voxels and their ratio (the paper's contrast).

    References
    ----------
    .. [1] D. C. Schedl and O. Bimber, "Volumetric Light-Field Excitation", Sci. Rep. 6, 29193 (2016), Fig. 2 (the illumination and the re-recorded light field) and Fig. 6 (contrast).

    Examples
    --------
    S2 through attenuating labels, geometric rays: N gets exactly no light.

    >>> from napari_vlfe.core import shadowed_target
    >>> labels, grid, rays = shadowed_target()  # E deep in the sample, N in front of it
    >>> from napari_vlfe.core import Effect, Scene
    >>> scene = Scene(grid, [], rays.side, rays.side, "S2", [Effect("attenuation")], labels=labels, label_transmission=0.5)
    >>> result = simulate(scene)
    >>> result.metrics.n_leakage_zero, bool(result.metrics.mean_e > 0)
    (True, True)
    """
    timings = {}
    rays = scene.rays()
    n_voxels = float(np.prod(scene.grid.shape))
    # the mask per ray (float64), the illumination and a deposit buffer per thread per voxel
    check_allocation(8.0 * rays.n_rays + 8.0 * (2 + numba.get_num_threads()) * n_voxels,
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
    wave = scene.effect("wave_optics")
    if wave is not None:
        clash = [name for name in ("diffraction", "attenuation", "misalignment") if scene.effect(name) is not None]
        if clash:
            raise ValueError(f"the wave_optics effect replaces the ray model; it cannot be combined with {clash}")
        q = wave.get("directions_per_pixel")
        if int(q) != q:
            raise ValueError(f"effect 'wave_optics' parameter 'directions_per_pixel' must be an integer, got {q!r}")
        illumination = wave_illumination(scene.grid, rays, mask, directions_per_pixel=int(q), progress=progress)
        timings["wave_optics"] = time.perf_counter() - start
        return _finish(scene, rays, labels, mask, illumination, timings, rerecord, n_lenslets_imaging, seed, progress)
    intensity = np.asarray(mask, dtype=np.float64).ravel()
    diffraction = scene.effect("diffraction")
    sub_weight = None
    if diffraction is None:
        slopes = rays.slopes()  # one line per ray
    else:
        q = diffraction.get("directions_per_pixel")
        if int(q) != q:
            raise ValueError(f"effect 'diffraction' parameter 'directions_per_pixel' must be an integer, got {q!r}")
        *slopes, sub_weight = beam_sub_rays(rays, int(q))
    log_alpha = _log_transmission(transmission) if scene.effect("attenuation") is not None else None
    illumination = _transport(intensity, scene, rays, log_alpha, slopes, sub_weight)
    timings["attenuation" if log_alpha is not None else "geometric"] = time.perf_counter() - start
    if diffraction is not None:
        report(progress, 1, 4, "simulation: diffraction")
        start = time.perf_counter()
        _, _, scale = _ray_geometry(scene, rays)
        # the lenslet aperture: every sub-ray stands for a box of one lenslet around its line
        illumination = _beam_planes(illumination, scene.grid, scale * rays.lenslet_spacing_um)
        timings["diffraction"] = time.perf_counter() - start
    return _finish(scene, rays, labels, mask, illumination, timings, rerecord, n_lenslets_imaging, seed, progress)


def simulated_dose(transport, mask, dose, budget, *, labels, alpha: float, directions_per_pixel: int = 16):
    """What a mask delivers at B's E and N voxels **in the simulator** with attenuation (labelled
    voxels of transmission ``alpha``) + diffraction (``directions_per_pixel`` sub-rays per axis):
    :class:`~napari_vlfe.core.illumination.dose.DoseMetrics` against the doses and budgets.

    The check of a plan against the project's better model: a mask planned on thin lines is short
    of its doses here; one planned on B_beam of the same quadrature meets them exactly."""
    from napari_vlfe.core.illumination.dose import dose_metrics

    rays, grid = transport.rays, transport.grid
    scene = Scene(grid, [], rays.side, rays.side, np.asarray(mask, dtype=np.float64).reshape(rays.shape),
                  [Effect("attenuation"), Effect("diffraction", {"directions_per_pixel": int(directions_per_pixel)})],
                  name="dose check", labels=np.asarray(labels), label_transmission=float(alpha))
    light = simulate(scene).illumination.astype(np.float64).ravel()[transport.voxel_index]
    return dose_metrics(transport, mask, dose, budget, light=light)


def _finish(scene, rays, labels, mask, illumination, timings, rerecord, n_lenslets_imaging, seed, progress):
    """The effects after transport (scattering), the metrics and the re-recording."""
    z_depth = scene.grid.z_um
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
    metrics = IlluminationMetrics(mean_e, mean_n, bool(not is_n.any() or mean_n == 0.0), contrast_ratio(mean_e, mean_n))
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
    nearest it (its lenslet is where the direction's line through the point crosses z = 0)."""
    z, y, x = (float(v) for v in point_um)
    slope_y, slope_x = rays.slopes()
    d = rays.lenslet_spacing_um
    s = np.rint(lenslet_index(x - z * slope_x, rays.n_s, d)).astype(int)  # (V, U)
    t = np.rint(lenslet_index(y - z * slope_y, rays.n_t, d)).astype(int)
    mask = np.zeros(rays.shape, np.float32)
    v, u = np.nonzero(rays.pupil() & (s >= 0) & (s < rays.n_s) & (t >= 0) & (t < rays.n_t))
    mask[v, u, t[v, u], s[v, u]] = 1.0
    return mask


def light_field_focus_psf(side: OpticalSide, z_focus_um: float, half_extent_um: float = 12.0,
                          spacing_um: float = 0.5, imaging: OpticalSide | None = None, model: str = "rays",
                          directions_per_pixel: int | None = None):
    """Illumination around a light-field focus at (z_focus, 0, 0) and its lateral and axial FWHM (um).

    ``model``: "rays" (the ``diffraction`` effect: beams of the pixels' cells and the aperture's
    spread) or "wave" (the ``wave_optics`` effect); ``directions_per_pixel`` the effect's quadrature
    (default the effect's). Returns (illumination, grid, lateral_fwhm_um, axial_fwhm_um); FWHM
    through the brightest voxel, lateral the mean of x and y.
    """
    from napari_vlfe.core.metrics import fwhm

    if model not in ("rays", "wave"):
        raise ValueError(f"model must be 'rays' or 'wave', got {model!r}")
    n = int(round(half_extent_um / spacing_um))
    axis = (np.arange(2 * n + 1) - n) * spacing_um
    grid = VolumeGrid((axis.size, axis.size, axis.size), (spacing_um,) * 3, (z_focus_um - n * spacing_um,
                                                                            -n * spacing_um, -n * spacing_um))
    rays = RayBundle.from_side(side)
    mask = focus_mask(rays, (z_focus_um, 0.0, 0.0))
    effect = "diffraction" if model == "rays" else "wave_optics"
    params = {} if directions_per_pixel is None else {"directions_per_pixel": int(directions_per_pixel)}
    scene = Scene(grid, [], imaging or side, side, mask, [Effect(effect, params)],
                  name="focus", labels=np.zeros(grid.shape, np.uint8))
    illumination = simulate(scene).illumination.astype(np.float64)
    k, j, i = np.unravel_index(np.argmax(illumination), illumination.shape)
    lateral = 0.5 * (fwhm(illumination[k, j, :], spacing_um) + fwhm(illumination[k, :, i], spacing_um))
    axial = fwhm(illumination[:, j, i], spacing_um)
    return illumination, grid, lateral, axial
