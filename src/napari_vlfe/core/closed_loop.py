"""The paper's closed loop, run against Micro-Manager devices: record, reconstruct, select, project,
re-record, and compare what was achieved with what was predicted.

One iteration (one time point of a useq-schema ``MDASequence``):

1. **record**: the SLM shows the wide-field image (every mirror on) and the camera records a light
   field of the whole sample;
2. **reconstruct** it (fast mode: focal stack and Richardson-Lucy with the PSF computed once);
3. **follow the targets**: the new z-stack is registered to the last by phase correlation
   (scikit-image), and the object labels drawn on the first z-stack move with the accumulated shift;
4. **mask**: the E/N/O labels give the illumination mask on the imaging rays (S1/S2/S3 ray cast),
   mapped to the DMD's rays through the calibration T (``imaging_to_illumination``) and onto its
   mirrors;
5. **project** it (``setSLMImage`` + ``displaySLMImage``);
6. **re-record** under the mask and reconstruct again;
7. **measure** the achieved excitation of each class, as fluorescence under the mask over
   fluorescence under wide-field light (the emitter density cancels), and **predict** the same from
   the simulator (the mask the mirrors show, through the calibration's fitted geometry, with the
   loop's declared effects).

The core imports no Qt, no napari and no pymmcore-plus: ``core`` is anything with Micro-Manager's
calls (``setSLMImage``, ``displaySLMImage``, ``snapImage``, ``getImage``, ``setExposure``,
``getSLMHeight``, ``getSLMWidth``), a ``UniMMCore`` above all.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from napari_vlfe.core.grid import VolumeGrid
from napari_vlfe.core.illumination.raycast import STRATEGIES, raycast_mask
from napari_vlfe.core.illumination.structured_light import (
    CalibrationResult,
    decode_calibration,
    fit_misalignment,
    gray_code_patterns,
    imaging_to_illumination,
)
from napari_vlfe.core.labels import LABEL_E, LABEL_N
from napari_vlfe.core.metrics import contrast_ratio
from napari_vlfe.core.optics.mla2 import slm_image
from napari_vlfe.core.optics.rays import RayBundle
from napari_vlfe.core.optics.sampling import OpticalSide
from napari_vlfe.core.progress import ProgressCallback, report

__all__ = ["LoopSetup", "IterationRecord", "LoopResult", "run_closed_loop", "calibrate_through_devices",
           "DeviceCalibration", "COMPUTE_STAGES", "DEVICE_STAGES", "ANALYSIS_STAGES"]

#: the stages that delay the projection (the loop's computation budget)
COMPUTE_STAGES = ("reconstruct", "register", "mask", "frame")
#: what the devices take: the wide-field record, the projection and the re-recording
DEVICE_STAGES = ("record", "project", "rerecord")
#: what follows the projection (measurement and prediction, overlapping the next exposure)
ANALYSIS_STAGES = ("reconstruct_measure", "measure", "predict")


@dataclass
class LoopSetup:
    """What the loop knows of the microscope (never the truth behind a simulated one).

    Attributes
    ----------
    imaging, illumination : OpticalSide
    lenslet_grid : LensletGrid
        MLA1 on the camera (from a white frame).
    calibration : CalibrationResult
        T between illumination and imaging rays (structured light on a mirror).
    white, dark : ndarray, optional
        Radiometry frames for ``correct_raw``.
    depths_um : array, optional
        Planes of the reconstruction; default spacing S over the focusable range.
    n_iter : int
        Richardson-Lucy iterations of the wide-field record's reconstruction (it only has to find
        and follow the targets: it is on the path to the projection).
    measure_n_iter : int
        Iterations of the re-recording's reconstruction, from which the achieved excitation is
        measured (after the projection; faint light on N needs more iterations to be resolved).
    strategy : str
        S1, S2 or S3.
    effects : tuple
        What the prediction simulates (the simulator's effects; the calibration's fitted shift and
        scale are added as ``misalignment``).
    exposure_ms : float
        Camera and SLM exposure when the sequence's events give none.
    """

    imaging: OpticalSide
    illumination: OpticalSide
    lenslet_grid: object
    calibration: CalibrationResult
    white: np.ndarray | None = None
    dark: np.ndarray | None = None
    depths_um: np.ndarray | None = None
    n_iter: int = 10
    measure_n_iter: int = 30
    strategy: str = "S2"
    effects: tuple = ("diffraction",)
    exposure_ms: float = 10.0

    def __post_init__(self):
        if self.strategy not in STRATEGIES:
            raise ValueError(f"strategy must be one of {STRATEGIES}, got {self.strategy!r}")
        for name in ("n_iter", "measure_n_iter"):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or value < 0:
                raise ValueError(f"{name} must be a whole number >= 0, got {value!r}")
        if not (math.isfinite(self.exposure_ms) and self.exposure_ms > 0):
            raise ValueError(f"exposure_ms must be positive, got {self.exposure_ms!r}")


@dataclass
class IterationRecord:
    """One projected pattern: when, how long, at what, and what it achieved."""

    index: int
    start_s: float  # when the pattern was displayed, from the loop's start
    exposure_ms: float
    targeted: list  # object ids lit (E)
    spared: list  # object ids kept dark (N)
    shift_um: list  # accumulated (z, y, x) motion of the targets
    mirrors_on: int
    predicted_e: float
    predicted_n: float
    predicted_contrast: float
    measured_e: float
    measured_n: float
    measured_contrast: float
    timings_s: dict = field(default_factory=dict)

    @property
    def compute_s(self) -> float:
        """Computation that delays the projection (record's reconstruction to the DMD frame)."""
        return float(sum(self.timings_s.get(k, 0.0) for k in COMPUTE_STAGES))


@dataclass
class LoopResult:
    """What :func:`run_closed_loop` did: one :class:`IterationRecord` per time point, and per time point
    the projected pattern, both raw frames, both z-stacks and the E/N/O labels as followed, on ``grid``;
    ``objects`` are the object ids on the first z-stack, ``info`` the loop's settings and the
    calibration's fitted misalignment."""

    records: list
    grid: VolumeGrid
    objects: np.ndarray  # object ids on the first z-stack
    patterns: np.ndarray  # (N, H, W) uint8, as projected
    raw_widefield: np.ndarray  # (N, H, W) camera frames
    raw_masked: np.ndarray
    zstack_widefield: np.ndarray  # (N, Z, Y, X)
    zstack_masked: np.ndarray
    labels: np.ndarray  # (N, Z, Y, X) uint8 E/N/O as followed
    setup: LoopSetup
    info: dict = field(default_factory=dict)

    def table(self) -> tuple[list[str], list[list[str]]]:
        """Per-iteration rows: contrast predicted and measured, and the time of each stage (ms)."""
        stages = COMPUTE_STAGES + DEVICE_STAGES + ANALYSIS_STAGES
        header = ["iteration", "predicted E/N", "measured E/N", "E measured", "N measured", "compute (ms)"] + [
            f"{s} (ms)" for s in stages]
        rows = []
        for r in self.records:
            rows.append([str(r.index), f"{r.predicted_contrast:.3g}", f"{r.measured_contrast:.3g}", f"{r.measured_e:.3f}",
                         f"{r.measured_n:.3f}", f"{1000 * r.compute_s:.1f}"]
                        + [f"{1000 * r.timings_s.get(s, 0.0):.1f}" for s in stages])
        return header, rows


class _Reconstructor:
    """Fast-mode reconstruction with everything that does not change between frames computed once."""

    def __init__(self, setup: LoopSetup):
        self.setup = setup
        self.psf = None
        self.grid = None
        self._white_stats = None

    def __call__(self, raw: np.ndarray, n_iter: int):
        from napari_vlfe.core.imaging.deconvolution import focal_stack_psf, richardson_lucy
        from napari_vlfe.core.imaging.lightfield import decode_lightfield
        from napari_vlfe.core.imaging.raw_io import correct_raw
        from napari_vlfe.core.imaging.refocus import focal_stack

        s = self.setup
        corrected = correct_raw(np.asarray(raw, dtype=np.float32), s.dark, s.white)
        lightfield = decode_lightfield(corrected, s.lenslet_grid, s.imaging)
        stack = focal_stack(lightfield, s.depths_um)
        if self.psf is None:
            self.psf = focal_stack_psf(lightfield, stack.grid)
            self.grid = stack.grid
        if int(n_iter) == 0:
            return np.asarray(stack.data, np.float32)
        return np.asarray(richardson_lucy(stack, self.psf, int(n_iter)).data, np.float32)


def _events(sequence):
    """(index, min_start_time_s, exposure_ms) per time point of an MDASequence (or a count)."""
    if isinstance(sequence, (int, np.integer)) and not isinstance(sequence, bool):
        if sequence < 1:
            raise ValueError(f"sequence must be a positive number of iterations or an MDASequence, got {sequence}")
        return [(k, None, None) for k in range(int(sequence))]
    events = []
    seen = set()
    for event in sequence:
        t = int(event.index.get("t", len(events)))
        if t in seen:  # one iteration per time point (other axes of the sequence do not apply)
            continue
        seen.add(t)
        events.append((t, event.min_start_time, event.exposure))
    if not events:
        raise ValueError("the MDASequence has no events")
    return events


def _snap(core) -> np.ndarray:
    core.snapImage()
    return np.asarray(core.getImage(), dtype=np.float32)


def _show(core, image: np.ndarray) -> None:
    # checked before pymmcore-plus casts it to the SLM's uint8 (where NaN or 300 would become some grey)
    core.setSLMImage(slm_image(image))
    core.displaySLMImage()


def _class_excitation(masked: np.ndarray, widefield: np.ndarray, where: np.ndarray) -> float:
    """Fluorescence under the mask over fluorescence under wide-field light, summed over a class."""
    if not where.any():
        return 0.0
    denominator = float(np.clip(widefield[where], 0, None).sum(dtype=np.float64))
    return float(np.clip(masked[where], 0, None).sum(dtype=np.float64)) / denominator if denominator > 0 else 0.0


class _Targets:
    """The targets of a loop: the objects drawn (or found) on the first z-stack, which of them are E
    and which N, and the motion that follows them onto each later z-stack (phase correlation)."""

    def __init__(self, objects, excite, spare):
        self.given, self.excite_arg, self.spare_arg = objects, excite, spare
        self.first = None
        self.excite: list[int] = []
        self.spare: list[int] = []
        self.motion = np.zeros(3)
        self.previous = None

    def _start(self, zstack: np.ndarray) -> np.ndarray:
        from napari_vlfe.core.illumination.segmentation import segment_objects

        if self.given is None:
            first = segment_objects(zstack)
        else:
            first = np.asarray(self.given)
            if first.shape != zstack.shape:
                raise ValueError(f"objects has shape {first.shape}; the z-stack is {zstack.shape}")
        ids = [int(i) for i in np.unique(first) if i > 0]
        if not ids:
            raise ValueError("no objects to target: the first z-stack shows none, and none were given")
        self.excite = list(ids[0::2]) if self.excite_arg is None else [int(i) for i in self.excite_arg]
        self.spare = [i for i in ids if i not in self.excite] if self.spare_arg is None else [int(i) for i in self.spare_arg]
        self.first = first
        return first

    def follow(self, zstack: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The object ids and the E/N/O labels on this z-stack: the first z-stack's, moved by the
        motion accumulated since (each new z-stack registered onto the last)."""
        from scipy import ndimage
        from skimage.registration import phase_cross_correlation

        from napari_vlfe.core.illumination.segmentation import classify_objects

        if self.previous is None:
            current = self._start(zstack)
        else:
            shift, _, _ = phase_cross_correlation(self.previous, zstack, upsample_factor=10, normalization=None)
            self.motion = self.motion - np.asarray(shift, dtype=np.float64)  # the shift registers the new onto the last
            current = ndimage.shift(self.first, self.motion, order=0, mode="constant", cval=0)
        self.previous = zstack
        if not np.any(current > 0):
            return current, np.zeros(current.shape, np.uint8)
        return current, classify_objects(current, self.excite, [i for i in self.spare if np.any(current == i)])


class _Projection:
    """The loop's DMD side: the mirror geometry, the wide-field image, the mask through T onto the
    mirrors, and the prediction of what a shown frame does (the simulator with the loop's effects
    and the calibration's fitted misalignment)."""

    def __init__(self, setup: LoopSetup, dmd_shape: tuple[int, int]):
        from napari_vlfe.core.optics.mla2 import Mla2Geometry
        from napari_vlfe.core.simulation.scene import Effect

        self.setup = setup
        self.geometry = Mla2Geometry.nominal(setup.calibration.illumination, dmd_shape)
        self.pixel_rays = self.geometry.pixel_rays()
        self.widefield_image = np.where(self.pixel_rays >= 0, 255, 0).astype(np.uint8)
        self.fitted = fit_misalignment(setup.calibration)
        effects = [Effect(e) if isinstance(e, str) else e for e in setup.effects
                   if (e if isinstance(e, str) else e.name) not in ("misalignment", "camera_noise")]
        effects.append(Effect("misalignment", {"shift_um": [float(self.fitted.shift_um[0]), float(self.fitted.shift_um[1])],
                                               "scale": float(self.fitted.scale)}))
        self.effects = effects
        self._predicted_wide = None

    def mask_frame(self, labels: np.ndarray, grid: VolumeGrid) -> tuple[np.ndarray, dict]:
        """The strategy's mask on the imaging rays, through T, as a binary mirror frame; and the
        time of each part (``mask``, ``frame``)."""
        from napari_vlfe.core.optics.mla2 import mask_to_frame

        start = time.perf_counter()
        imaging_rays = self.setup.calibration.imaging
        if np.any(labels == LABEL_E):
            mask_imaging = raycast_mask(labels, grid, imaging_rays, self.setup.strategy)
        else:
            mask_imaging = np.zeros(imaging_rays.shape, np.float32)
        mask_illumination = imaging_to_illumination(mask_imaging, self.setup.calibration)
        mask_s = time.perf_counter() - start
        start = time.perf_counter()
        frame = mask_to_frame(mask_illumination, self.geometry, 0.5, self.pixel_rays)
        return frame, {"mask": mask_s, "frame": time.perf_counter() - start}

    def _simulated(self, frame, labels, grid, name: str) -> np.ndarray:
        from napari_vlfe.core.optics.mla2 import frame_to_mask
        from napari_vlfe.core.simulation.engine import simulate
        from napari_vlfe.core.simulation.scene import Scene

        shown = frame_to_mask(frame, self.geometry, self.pixel_rays)[0]
        scene = Scene(grid, [], self.setup.imaging, self.setup.illumination, shown, self.effects, name=name,
                      labels=labels)
        return np.asarray(simulate(scene).illumination, np.float64)

    def predict(self, frame, labels, grid) -> tuple[float, float]:
        """Predicted excitation of E and N under ``frame``, relative to the wide-field light."""
        predicted = self._simulated(frame, labels, grid, "loop prediction")
        if self._predicted_wide is None:
            self._predicted_wide = self._simulated(self.widefield_image > 0, labels, grid, "loop prediction, wide field")
        return (_class_excitation(predicted, self._predicted_wide, labels == LABEL_E),
                _class_excitation(predicted, self._predicted_wide, labels == LABEL_N))


def _snap_under(core, image: np.ndarray) -> np.ndarray:
    """A camera frame with ``image`` on the SLM."""
    _show(core, image)
    return _snap(core)


def _measured(masked: np.ndarray, widefield: np.ndarray, labels: np.ndarray) -> tuple[float, float]:
    """Measured excitation of E and N: fluorescence under the mask over that under wide-field light."""
    return (_class_excitation(masked, widefield, labels == LABEL_E),
            _class_excitation(masked, widefield, labels == LABEL_N))


def _timed(timings: dict, stage: str, function, *args):
    """``function(*args)``, its time stored under ``stage``."""
    start = time.perf_counter()
    value = function(*args)
    timings[stage] = time.perf_counter() - start
    return value


def run_closed_loop(core, setup: LoopSetup, sequence=10, *, objects: np.ndarray | None = None, excite=None,
                    spare=None, progress: ProgressCallback = None, on_iteration=None) -> LoopResult:
    """Run the closed loop for every time point of ``sequence`` against the devices of ``core``.

    Parameters
    ----------
    core : CMMCorePlus or UniMMCore
        With a current camera and a current SLM (the DMD behind MLA2).
    setup : LoopSetup
    sequence : useq.MDASequence or int
        One iteration per time point (``time_plan``; its interval is honoured, its exposure used);
        an int is that many iterations back to back.
    objects : ndarray (Z, Y, X) of int, optional
        Object ids on the first z-stack's grid (a user's drawing); default: the first z-stack's
        bright objects (``segment_objects``).
    excite, spare : sequence of int, optional
        Object ids to light (E) and to keep dark (N); default every other object from the
        brightest (E), the rest N.
    on_iteration : callable, optional
        ``on_iteration(record)`` after each iteration (a dock updates its plot there).

    Returns
    -------
    LoopResult

    Notes
    -----
    The mask follows the paper's ``v = B T r'``: the strategy's binary mask on the imaging rays
    (where the labels are) is mapped to the illumination rays through T, each illumination ray
    taking the T-weighted mean of the imaging rays it reaches, and a mirror is on where that mean
    exceeds 1/2. Achieved excitation of a class is ``sum F_mask / sum F_wide`` over its voxels
    (the emitter density cancels), predicted as ``mean I_mask / mean I_wide`` of the simulated
    illumination; contrast is E over N (:func:`~napari_vlfe.core.metrics.contrast_ratio`).
    """
    events = _events(sequence)
    dmd_shape = (int(core.getSLMHeight()), int(core.getSLMWidth()))
    projection = _Projection(setup, dmd_shape)
    targets = _Targets(objects, excite, spare)
    reconstruct = _Reconstructor(setup)
    records, patterns, raws_w, raws_m, zs_w, zs_m, labels_t = [], [], [], [], [], [], []
    loop_start = time.perf_counter()
    for n, (_, min_start, exposure) in enumerate(events):
        report(progress, n, len(events), f"closed loop: iteration {n + 1} of {len(events)}")
        if min_start is not None:
            wait = loop_start + float(min_start) - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
        exposure_ms = float(exposure) if exposure else float(setup.exposure_ms)
        core.setExposure(exposure_ms)
        timings: dict = {}
        # 1. record under wide-field light, 2. reconstruct, 3. follow the targets
        raw_w = _timed(timings, "record", _snap_under, core, projection.widefield_image)
        z_w = _timed(timings, "reconstruct", reconstruct, raw_w, setup.n_iter)
        grid = reconstruct.grid
        current, labels = _timed(timings, "register", targets.follow, z_w)
        # 4. mask on the imaging rays, through T, onto the mirrors
        frame, mask_times = projection.mask_frame(labels, grid)
        timings.update(mask_times)
        image = frame.astype(np.uint8) * 255
        # 5. project, 6. re-record and reconstruct at the measuring iterations
        _timed(timings, "project", _show, core, image)
        shown_at = time.perf_counter() - loop_start
        raw_m = _timed(timings, "rerecord", _snap, core)
        start = time.perf_counter()
        z_m = reconstruct(raw_m, setup.measure_n_iter)
        # the wide-field record at the same iterations: a class's sums compare like with like
        z_w_measure = z_w if setup.measure_n_iter == setup.n_iter else reconstruct(raw_w, setup.measure_n_iter)
        timings["reconstruct_measure"] = time.perf_counter() - start
        # 7. measure and predict
        measured_e, measured_n = _timed(timings, "measure", _measured, z_m, z_w_measure, labels)
        predicted_e, predicted_n = _timed(timings, "predict", projection.predict, frame, labels, grid)
        record = IterationRecord(
            index=n, start_s=float(shown_at), exposure_ms=exposure_ms,
            targeted=[i for i in targets.excite if np.any(current == i)],
            spared=[i for i in targets.spare if np.any(current == i)],
            shift_um=[float(m * s) for m, s in zip(targets.motion, grid.spacing_um)], mirrors_on=int(frame.sum()),
            predicted_e=predicted_e, predicted_n=predicted_n,
            predicted_contrast=contrast_ratio(predicted_e, predicted_n),
            measured_e=measured_e, measured_n=measured_n, measured_contrast=contrast_ratio(measured_e, measured_n),
            timings_s=timings)
        records.append(record)
        for stored, value in zip((patterns, raws_w, raws_m, zs_w, zs_m, labels_t),
                                 (image, raw_w, raw_m, z_w_measure, z_m, labels)):
            stored.append(value)
        if on_iteration is not None:
            on_iteration(record)
    report(progress, len(events), len(events), "closed loop: done")
    info = {"strategy": setup.strategy, "n_iter": int(setup.n_iter), "measure_n_iter": int(setup.measure_n_iter),
            "effects": [e.name for e in projection.effects], "fitted_misalignment": asdict(projection.fitted),
            "dmd_shape": list(dmd_shape), "widefield_mirrors": int(np.count_nonzero(projection.widefield_image)),
            "illumination_rays": list(setup.calibration.illumination.shape),
            "imaging_rays": list(setup.calibration.imaging.shape), "excite": targets.excite, "spare": targets.spare}
    return LoopResult(records, reconstruct.grid, targets.first, np.stack(patterns), np.stack(raws_w), np.stack(raws_m),
                      np.stack(zs_w), np.stack(zs_m), np.stack(labels_t), setup, info)


@dataclass
class DeviceCalibration:
    """T measured through the devices, and what it took."""

    calibration: CalibrationResult
    n_patterns: int
    upload_s: float
    capture_s: float
    decode_s: float
    camera_bound_s: float  # the patterns at the camera's exposure alone

    @property
    def total_s(self) -> float:
        return self.upload_s + self.capture_s + self.decode_s


def calibrate_through_devices(core, imaging: OpticalSide, illumination: OpticalSide, lenslet_grid, *, white=None,
                              dark=None, exposure_ms: float = 10.0, slm_label: str | None = None,
                              min_signal: float = 0.1, progress: ProgressCallback = None) -> DeviceCalibration:
    """The structured-light calibration T, shown by the core's SLM and recorded by its camera.

    A front-surface mirror must lie at the focal plane (the simulated camera: property ``sample``
    = ``"mirror"``). The Gray codes over the illumination rays' (s, t, u, v) and their inverses
    (:func:`~napari_vlfe.core.illumination.structured_light.gray_code_patterns`; 45 patterns for
    the paper's 46 x 35 lenslets of 22 x 22 rays) go into the SLM's pattern LUT as one triggered
    sequence when it holds that many (the camera's exposure-out steps it), else one image at a
    time; each captured frame is decoded to an imaging light field with the lenslet grid, and the
    captures are decoded into T (:func:`~napari_vlfe.core.illumination.structured_light.decode_calibration`).
    """
    from napari_vlfe.core.imaging.lightfield import decode_lightfield
    from napari_vlfe.core.imaging.raw_io import correct_raw
    from napari_vlfe.core.optics.mla2 import Mla2Geometry, pattern_frames

    if not (math.isfinite(exposure_ms) and exposure_ms > 0):
        raise ValueError(f"exposure_ms must be positive, got {exposure_ms!r}")
    label = slm_label or core.getSLMDevice()
    if not label:
        raise ValueError("the core has no SLM device: load one (load_dlpc900) and make it the core's SLM")
    dmd_shape = (int(core.getSLMHeight(label)), int(core.getSLMWidth(label)))
    illumination_rays = RayBundle.from_side(illumination)
    geometry = Mla2Geometry.nominal(illumination_rays, dmd_shape)
    patterns, order = gray_code_patterns(illumination_rays)
    frames = pattern_frames(patterns, geometry).astype(np.uint8) * 255
    del patterns
    core.setExposure(float(exposure_ms))
    core.setSLMExposure(label, float(exposure_ms))
    captured = []
    n_directions = None
    start = time.perf_counter()
    sequenced = core.getSLMSequenceMaxLength(label) >= len(frames)
    if sequenced:
        core.loadSLMSequence(label, list(frames))
        core.startSLMSequence(label)
    upload_s = time.perf_counter() - start
    capture_s = 0.0
    decode_s = 0.0
    imaging_rays = None
    try:
        for k, frame in enumerate(frames):
            report(progress, k, len(frames), f"calibration: pattern {k + 1} of {len(frames)}")
            start = time.perf_counter()
            if not sequenced:
                core.setSLMImage(label, frame)
                core.displaySLMImage(label)
                upload_s += time.perf_counter() - start
                start = time.perf_counter()
            raw = _snap(core)
            capture_s += time.perf_counter() - start
            start = time.perf_counter()
            lightfield = decode_lightfield(correct_raw(raw, dark, white), lenslet_grid, imaging, n_directions)
            n_directions = lightfield.shape[0]
            imaging_rays = RayBundle(imaging, n_directions, *lightfield.shape[2:])
            captured.append(np.asarray(lightfield.data, np.float64).ravel())
            decode_s += time.perf_counter() - start
    finally:
        if sequenced:
            core.stopSLMSequence(label)
    start = time.perf_counter()
    calibration = decode_calibration(np.stack(captured), order, illumination_rays, imaging_rays, min_signal)
    decode_s += time.perf_counter() - start
    report(progress, len(frames), len(frames), "calibration: done")
    return DeviceCalibration(calibration, len(frames), upload_s, capture_s, decode_s, len(frames) * exposure_ms / 1000)
