"""A simulated volumetric light-field excitation microscope: what a camera behind MLA1 records of a
sample lit by whatever the DMD behind MLA2 shows.

It stands in for the hardware of the closed loop (the Micro-Manager camera device of
:mod:`napari_vlfe.device.mm` renders its frames with it), so it knows things the loop must not:
where the objects truly are (they drift from frame to frame), and how the illumination path is truly
misaligned against the imaging path. Everything it renders goes through the simulator's public
forward model (:func:`~napari_vlfe.core.simulation.engine.simulate` with the effects the microscope
declares, and the mirror transport of :mod:`~napari_vlfe.core.illumination.structured_light`).

Two samples sit under the objective: ``"sample"`` (fluorescent objects, the loop's case) and
``"mirror"`` (the front-surface mirror of the structured-light calibration, which sends the
illumination light field straight back into the camera).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from napari_vlfe.core.grid import VolumeGrid
from napari_vlfe.core.illumination.structured_light import Misalignment, simulate_mirror_transport
from napari_vlfe.core.labels import LABEL_E
from napari_vlfe.core.optics.rays import RayBundle, pupil_mask
from napari_vlfe.core.optics.sampling import OpticalSide

__all__ = ["SimulatedMicroscope", "SAMPLES", "drifting_vesicles"]

#: what the simulated camera looks at: the drifting sample, or the calibration mirror
SAMPLES = ("sample", "mirror")


@dataclass
class SimulatedMicroscope:
    """The optics, the sample and the true misalignment of a simulated set-up.

    Parameters
    ----------
    imaging, illumination : OpticalSide
        Camera side (MLA1) and DMD side (MLA2).
    grid : VolumeGrid
        Where the sample lives (um); finer than the loop's reconstruction grid, so the loop is
        not handed its own voxels.
    centres_um : (K, 3) array
        Object centres (z, y, x) at frame 0; object k is label k + 1 of :meth:`objects`.
    radii_um : (K,) array
    drift_um_per_frame : (3,) array
        How far every object moves between two camera frames (z, y, x): a drifting or swimming
        sample that the loop must follow.
    misalignment : Misalignment
        The truth of how the illumination path lies against the imaging path. The sample
        rendering takes its shift and scale (the simulator's ``misalignment`` effect); the mirror
        rendering takes all of it (rotation, blur, noise included).
    effects : list of str or Effect
        Optical effects of the illumination (any of the simulator's, e.g. ``"diffraction"``,
        ``"scattering"``); ``misalignment`` is added from ``misalignment``.
    photons_per_unit_per_ms, read_noise : float
        Camera noise: Poisson on ``photons_per_unit_per_ms x exposure`` photons per unit of light,
        plus Gaussian read noise (electrons).
    dmd_shape : (H, W)
        The DMD the illumination rays sit on (nominal MLA2 geometry, centred).
    """

    imaging: OpticalSide
    illumination: OpticalSide
    grid: VolumeGrid
    centres_um: np.ndarray
    radii_um: np.ndarray
    drift_um_per_frame: np.ndarray = field(default_factory=lambda: np.zeros(3))
    misalignment: Misalignment = Misalignment()
    effects: list = field(default_factory=list)
    photons_per_unit_per_ms: float = 20.0
    read_noise: float = 2.0
    dmd_shape: tuple[int, int] | None = None
    seed: int = 0

    def __post_init__(self):
        from napari_vlfe.core.optics.mla2 import Mla2Geometry

        self.centres_um = np.atleast_2d(np.asarray(self.centres_um, dtype=np.float64))
        self.radii_um = np.broadcast_to(np.asarray(self.radii_um, dtype=np.float64), (len(self.centres_um),)).copy()
        self.drift_um_per_frame = np.asarray(self.drift_um_per_frame, dtype=np.float64)
        if self.centres_um.shape[1] != 3 or not np.all(np.isfinite(self.centres_um)):
            raise ValueError(f"centres_um must be finite (K, 3) (z, y, x) um, got shape {self.centres_um.shape}")
        if np.any(self.radii_um <= 0):
            raise ValueError("radii_um must be positive")
        if self.drift_um_per_frame.shape != (3,) or not np.all(np.isfinite(self.drift_um_per_frame)):
            raise ValueError(f"drift_um_per_frame must be three finite numbers (z, y, x), got {self.drift_um_per_frame!r}")
        if not self.photons_per_unit_per_ms > 0 or self.read_noise < 0:
            raise ValueError("photons_per_unit_per_ms must be > 0 and read_noise >= 0")
        self.illumination_rays = RayBundle.from_side(self.illumination)
        self.imaging_rays = RayBundle.from_side(self.imaging)
        self.geometry = Mla2Geometry.nominal(self.illumination_rays, self.dmd_shape)
        self._pixel_rays = self.geometry.pixel_rays()
        self._mirror = None
        pitch = self.imaging.lenslet_pitch_px
        n_t, n_s = self.imaging_rays.n_t, self.imaging_rays.n_s
        self.sensor_shape = (int(math.ceil(n_t * pitch)) + 4, int(math.ceil(n_s * pitch)) + 4)

    # -- what is under the objective --------------------------------------------------------------
    def centres_at(self, frame: int) -> np.ndarray:
        """Object centres (z, y, x) um at camera frame ``frame``."""
        return self.centres_um + int(frame) * self.drift_um_per_frame

    def objects(self, frame: int) -> np.ndarray:
        """Object index per voxel of :attr:`grid` at a frame (0: none; k + 1: object k), uint16;
        a voxel is an object's when its centre lies inside (the one sphere rasteriser)."""
        from napari_vlfe.core.grid import sphere_coverage

        out = np.zeros(self.grid.shape, np.uint16)
        for k, (c, r) in enumerate(zip(self.centres_at(frame), self.radii_um)):
            region, covered = sphere_coverage(self.grid, c, r)
            out[region][covered > 0] = k + 1
        return out

    # -- what the camera records ------------------------------------------------------------------
    def dmd_mask(self, dmd_image) -> np.ndarray:
        """The illumination light field (V', U', T', S') a DMD image in [0, 1] shows: each ray's mean
        over its mirrors (:func:`~napari_vlfe.device.frames.frame_to_mask`)."""
        from napari_vlfe.core.optics.mla2 import frame_to_mask

        image = np.asarray(dmd_image, dtype=np.float64)
        if image.shape != tuple(self.geometry.dmd_shape):
            raise ValueError(f"dmd_image has shape {image.shape}; the DMD is {self.geometry.dmd_shape}")
        if not np.all(np.isfinite(image)) or image.min() < 0 or image.max() > 1:
            raise ValueError("dmd_image must hold finite values in [0, 1] (time-averaged mirror states)")
        return frame_to_mask(image, self.geometry, self._pixel_rays)[0]

    def render(self, dmd_image, frame: int, exposure_ms: float, sample: str = "sample") -> np.ndarray:
        """The raw camera frame (float64, photo-electrons) of one exposure under ``dmd_image``.

        ``sample="sample"``: the fluorescent objects at ``frame``, lit by the DMD through the truly
        misaligned illumination path with the declared effects, re-recorded through MLA1
        (:func:`~napari_vlfe.core.simulation.engine.simulate` with ``rerecord``). ``"mirror"``: the
        DMD's light field reflected into the camera (:func:`simulate_mirror_transport`).
        """
        if sample not in SAMPLES:
            raise ValueError(f"sample must be one of {SAMPLES}, got {sample!r}")
        if not (isinstance(exposure_ms, (int, float)) and math.isfinite(exposure_ms) and exposure_ms > 0):
            raise ValueError(f"exposure_ms must be a positive number, got {exposure_ms!r}")
        mask = self.dmd_mask(dmd_image)
        photons = self.photons_per_unit_per_ms * float(exposure_ms)
        if sample == "mirror":
            return self._render_mirror(mask, photons, frame)
        result = self._simulate(mask, frame, photons, rerecord=True)
        return self._fit_sensor(result.raw.astype(np.float64))

    def true_illumination(self, dmd_image, frame: int) -> np.ndarray:
        """The true light per voxel of :attr:`grid` (float32) that ``dmd_image`` puts into the sample
        at a frame (what no camera sees directly: the truth a loop's measurement is held to)."""
        return self._simulate(self.dmd_mask(dmd_image), frame, None, rerecord=False).illumination

    def _simulate(self, mask, frame: int, photons, rerecord: bool):
        from napari_vlfe.core.simulation.engine import simulate
        from napari_vlfe.core.simulation.scene import Effect, Scene

        m = self.misalignment
        effects = [e for e in self.effects if (e if isinstance(e, str) else e.name) not in ("misalignment", "camera_noise")]
        effects.append(Effect("misalignment", {"shift_um": [float(m.shift_um[0]), float(m.shift_um[1])],
                                               "scale": float(m.scale)}))
        if photons is not None:
            effects.append(Effect("camera_noise", {"photons_per_unit": photons, "read_noise": float(self.read_noise)}))
        labels = np.where(self.objects(frame) > 0, LABEL_E, 0).astype(np.uint8)
        scene = Scene(self.grid, [], self.imaging, self.illumination, mask, effects, name="simulated microscope",
                      labels=labels)
        return simulate(scene, rerecord=rerecord, n_lenslets_imaging=(self.imaging_rays.n_t, self.imaging_rays.n_s),
                        seed=self.seed + int(frame))

    def _fit_sensor(self, raw: np.ndarray) -> np.ndarray:
        out = np.zeros(self.sensor_shape, np.float64)
        h, w = min(raw.shape[0], out.shape[0]), min(raw.shape[1], out.shape[1])
        out[:h, :w] = raw[:h, :w]
        return out

    def mirror_transport(self):
        """The true imaging x illumination transport of the mirror experiment (cached)."""
        if self._mirror is None:
            self._mirror = simulate_mirror_transport(self.illumination_rays, self.imaging_rays, self.misalignment)
        return self._mirror

    def _render_mirror(self, mask: np.ndarray, photons: float, frame: int) -> np.ndarray:
        from napari_vlfe.core.imaging.lightfield import LightField, encode_raw

        rays = self.imaging_rays
        lf = (self.mirror_transport() @ mask.ravel().astype(np.float64)).reshape(rays.shape)
        raw = encode_raw(LightField(lf.astype(np.float32), self.imaging, pupil_mask(*rays.shape[:2])),
                         self.lenslet_grid(), self.sensor_shape).astype(np.float64)
        rng = np.random.default_rng(self.seed + 1_000_003 + int(frame))
        if self.misalignment.noise > 0:  # the calibration's relative noise, as capture_patterns adds it
            raw = raw + rng.normal(0.0, self.misalignment.noise * max(float(raw.max()), 1e-12), raw.shape)
        raw = rng.poisson(np.clip(raw, 0, None) * photons).astype(np.float64) + rng.normal(0, self.read_noise, raw.shape)
        return np.clip(raw, 0.0, None)

    def lenslet_grid(self):
        """Where MLA1's lenslets truly sit on the sensor (regular, centred)."""
        from napari_vlfe.core.imaging.calibration import LensletGrid

        rays = self.imaging_rays
        return LensletGrid.regular(self.imaging.lenslet_pitch_px, self.sensor_shape, n_lenslets=(rays.n_t, rays.n_s))

    def white(self, exposure_ms: float = 10.0) -> np.ndarray:
        """A white (radiometry) frame: uniform light through every lenslet, with camera noise."""
        from napari_vlfe.core.imaging.lightfield import LightField, encode_raw

        rays = self.imaging_rays
        aperture = pupil_mask(*rays.shape[:2])
        lf = np.broadcast_to(aperture[:, :, None, None], rays.shape).astype(np.float32)
        raw = encode_raw(LightField(lf, self.imaging, aperture), self.lenslet_grid(), self.sensor_shape)
        rng = np.random.default_rng(self.seed + 7)
        photons = 50.0 * self.photons_per_unit_per_ms * float(exposure_ms)
        return np.clip(rng.poisson(raw * photons) + rng.normal(0, self.read_noise, raw.shape), 0, None)


def drifting_vesicles(imaging: OpticalSide, illumination: OpticalSide, n_objects: int = 6, *,
                      radius_range_um=(2.5, 4.0), drift_um_per_frame=(0.0, 0.3, -0.2), depth_um: float | None = None,
                      planes: int = 11, misalignment: Misalignment = Misalignment(shift_um=(1.2, -0.8), scale=1.01),
                      effects=("diffraction",), dmd_shape=None, seed: int = 0, **kwargs) -> SimulatedMicroscope:
    """Fluorescent vesicles at the imaging side's scale, drifting, under a misaligned DMD path.

    Non-overlapping spheres (radii in ``radius_range_um``) inside the central 60 % of the camera's
    field of view and within ``depth_um`` (default: the imaging side's focusable range F / 2) of the
    native plane; the sample grid has the lenslet spacing laterally and ``planes`` planes over F.
    """
    rng = np.random.default_rng(seed)
    rays = RayBundle.from_side(imaging)
    d = imaging.lateral_sample_spacing_um
    half_depth = 0.5 * imaging.focusable_range_um()
    depth = half_depth if depth_um is None else float(depth_um)
    half_fov = 0.3 * np.array([rays.n_t * d, rays.n_s * d])
    centres, radii = [], []
    for _ in range(20_000):
        if len(centres) == n_objects:
            break
        r = rng.uniform(*radius_range_um)
        c = np.array([rng.uniform(-0.5, 0.5) * depth, rng.uniform(-1, 1) * half_fov[0], rng.uniform(-1, 1) * half_fov[1]])
        if all(np.linalg.norm(c - o) > r + ro + d for o, ro in zip(centres, radii)):
            centres.append(c)
            radii.append(r)
    if len(centres) < n_objects:
        raise ValueError(f"{n_objects} vesicles of radius {radius_range_um} um do not fit the field of view")
    grid = VolumeGrid.centred(np.linspace(-half_depth, half_depth, int(planes)), rays.n_t, rays.n_s, d, d)
    return SimulatedMicroscope(imaging, illumination, grid, np.array(centres), np.array(radii),
                               np.asarray(drift_um_per_frame, float), misalignment, list(effects), dmd_shape=dmd_shape,
                               seed=seed, **kwargs)
