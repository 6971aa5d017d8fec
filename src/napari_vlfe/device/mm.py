"""Micro-Manager devices for pymmcore-plus's ``UniMMCore`` (the ``micromanager`` extra).

* :class:`DLPC900SLM`: the DLPC900 as a Micro-Manager SLM, on the project's own USB driver
  (:class:`~napari_vlfe.device.driver.DLPC900Driver`): ``setSLMImage`` / ``displaySLMImage`` upload
  an 8-bit image as a pattern-on-the-fly sequence (binary: one pattern; grey: bit planes of
  binary-weighted exposures), ``setSLMExposure`` sets how long the image lasts, and
  ``loadSLMSequence`` / ``startSLMSequence`` put binary images in the pattern LUT, each waiting
  for a trigger (a camera's exposure-out on TRIG_IN_1 steps through them).
* :class:`SimulatedLightFieldCamera`: a camera behind MLA1 that renders what a
  :class:`~napari_vlfe.core.simulation.microscope.SimulatedMicroscope` records under the image
  the SLM shows at that moment, as the DMD's own mirrors show it (the virtual controller's decoded
  pattern memory, not the image that was asked for).

:func:`simulated_core` loads both into a ``UniMMCore`` with no Micro-Manager installation;
:func:`load_dlpc900` adds the SLM to a core that already holds a real camera (from a Micro-Manager
configuration file), which is the real-hardware path of the closed loop.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence

import numpy as np
from pymmcore_plus.experimental.unicore import SimpleCameraDevice, SLMDevice, UniMMCore, pymm_property
from pymmcore_plus.mda import MDAEngine

from napari_vlfe.device.driver import DLPC900Driver, Microseconds
from napari_vlfe.device.frames import image_to_bitplanes
from napari_vlfe.device.virtual import VirtualBackend

__all__ = ["DLPC900SLM", "DLPC900MDAEngine", "SimulatedLightFieldCamera", "simulated_core", "load_dlpc900", "SLM_LABEL",
           "CAMERA_LABEL", "PIXEL_CONFIG"]

SLM_LABEL = "DLPC900"
CAMERA_LABEL = "LightFieldCamera"


class DLPC900SLM(SLMDevice):
    """A DLPC900 (DLP6500 or DLP9000) as a Micro-Manager SLM device.

    Parameters
    ----------
    backend : usb.backend.IBackend, optional
        pyusb backend; default libusb (a real controller). Tests pass
        :class:`~napari_vlfe.device.virtual.VirtualBackend`.
    driver : DLPC900Driver, optional
        An existing driver (it is connected on ``initialize`` if it is not).
    serial_number : str, optional
        Which controller, when several are attached (:func:`~napari_vlfe.device.driver.list_controllers`).

    Images and sequences stay in the controller's pattern memory: showing one again (the same
    pixels) sends only its LUT, a few HID reports instead of an upload (``reused_uploads``).
    """

    def __init__(self, backend=None, driver: DLPC900Driver | None = None, serial_number: str | None = None) -> None:
        super().__init__()
        self.driver = driver if driver is not None else DLPC900Driver(backend=backend, serial_number=serial_number)
        self._reused = 0
        self._trigger_in_delay_us = 105  # DLPU018 2.4.3.1 reset value
        self._trigger_out_delay_us = 0
        self._image: np.ndarray | None = None
        self._exposure_ms = 10.0
        self._bit_planes = 0
        self._upload_s = 0.0
        self._usb_reports = 0
        self._triggered = False
        self._pending = None  # a sequence loaded by send_sequence, uploaded by start_sequence

    # -- lifecycle -------------------------------------------------------------------------------
    def initialize(self) -> None:
        if not self.driver.connected:
            self.driver.connect()
        self._image = np.zeros(self.shape(), np.uint8)

    def shutdown(self) -> None:
        """Stop, leave the mirrors in idle mode (DLPU018 2.3.1.2) and release the controller."""
        if self.driver.connected:
            self.driver.close(idle=True)

    # -- image -----------------------------------------------------------------------------------
    def shape(self) -> tuple[int, int]:
        return self.driver.dmd_shape  # (height, width): numpy order, as UniMMCore's checks expect

    def dtype(self):
        return np.uint8

    def set_image(self, pixels: np.ndarray) -> None:
        """Load an 8-bit grey image (shown by :meth:`display_image`).

        UniMMCore's ``setSLMImage`` casts the caller's pixels to :meth:`dtype` (uint8) before this
        method sees them, so a NaN, a uint16 300 (44 after the cast) or a float 0.5 is no longer
        recognisable here: check them first with :func:`napari_vlfe.core.optics.mla2.slm_image`, as
        the closed loop does."""
        pixels = np.asarray(pixels)
        if pixels.shape != self.shape() or pixels.dtype != np.uint8:
            raise ValueError(f"an SLM image must be uint8 {self.shape()}, got {pixels.dtype} {pixels.shape}")
        self._image = pixels.copy()

    def get_image(self) -> np.ndarray:
        return np.zeros(self.shape(), np.uint8) if self._image is None else self._image.copy()

    def display_image(self) -> None:
        """Upload the loaded image as a free-running sequence (bit planes for grey) and start it.

        An image of only 0 and 1 is a binary mask (1 = on), as pymmcore-plus makes of a bool image
        or a bool ``useq.SLMImage`` for an SLM it does not know, and as Micro-Manager's binary SLMs
        read it: shown as one full-exposure frame, never as grey level 1/255."""
        image = self.get_image()
        if image.max(initial=0) <= 1:
            image = image * np.uint8(255)
        frames, exposures = image_to_bitplanes(image, int(round(self._exposure_ms * 1000)),
                                               self.driver.dmd.min_exposure_us)
        self._upload(frames, [int(e) for e in exposures], wait_for_trigger=False)

    def _upload(self, frames, exposures, wait_for_trigger: bool) -> None:
        report = self.driver.show_frames(frames, exposures, wait_for_trigger=wait_for_trigger, repeats=None)
        self._reused += bool(report.reused)
        self.driver.start()
        self._bit_planes = int(len(frames))
        self._upload_s = float(report.seconds)
        self._usb_reports = int(report.reports_sent)
        self._triggered = bool(wait_for_trigger)

    def set_exposure(self, interval_ms: float) -> None:
        interval_ms = float(interval_ms)
        minimum = self.driver.dmd.min_exposure_us / 1000 if self.driver.dmd is not None else 0.105
        if not minimum <= interval_ms <= 0xFFFFFF / 1000:
            raise ValueError(f"SLM exposure must be in [{minimum}, {0xFFFFFF / 1000}] ms (a 24-bit us field), "
                             f"got {interval_ms}")
        self._exposure_ms = interval_ms

    def get_exposure(self) -> float:
        return self._exposure_ms

    # -- sequences (the pattern LUT) -------------------------------------------------------------
    def get_sequence_max_length(self) -> int:
        return int(self.driver.dmd.max_lut_entries) if self.driver.dmd is not None else 400

    def send_sequence(self, sequence: Sequence[np.ndarray]) -> None:
        frames = np.stack([np.asarray(image) for image in sequence])
        values = set(np.unique(frames).tolist())
        if not (values <= {0, 255} or values <= {0, 1}):
            raise ValueError("an SLM sequence holds binary images (0 and 255, or 0 and 1, only); show grey with "
                             "setSLMImage")
        exposure = int(round(self._exposure_ms * 1000))
        self.driver.stop()
        self._pending = (frames > 0, [exposure] * len(frames))

    def start_sequence(self) -> None:
        if self._pending is None:
            raise RuntimeError("no sequence loaded: call loadSLMSequence first")
        self._upload(*self._pending, wait_for_trigger=True)

    def stop_sequence(self) -> None:
        self.driver.stop()
        self._triggered = False

    # -- what the mirrors do ---------------------------------------------------------------------
    def showing(self) -> np.ndarray | None:
        """What a camera exposure sees of the mirrors now, float (H, W) in [0, 1], None while dark.

        Read from the virtual controller's pattern memory (what it decoded from the USB traffic);
        a real controller cannot be read back, so this is None there."""
        backend = self.driver.backend
        if isinstance(backend, VirtualBackend):
            return backend.device.showing()
        return None

    def trigger(self) -> None:
        """A pulse on TRIG_IN_1 (the virtual controller's line; a real one is wired to the camera)."""
        backend = self.driver.backend
        if self._triggered and isinstance(backend, VirtualBackend):
            backend.device.trigger_in()

    @pymm_property(is_read_only=True)
    def bit_planes(self) -> int:
        """Binary patterns of the image shown last (1 for a binary image)."""
        return self._bit_planes

    @pymm_property(is_read_only=True)
    def upload_seconds(self) -> float:
        """Wall time of the last pattern upload over USB."""
        return self._upload_s

    @pymm_property(limits=(105, 65535))
    def trigger_in_delay_us(self) -> int:
        """TRIG_IN_1: microseconds from the trigger's edge to the pattern (DLPU018 2.4.3.1)."""
        return self._trigger_in_delay_us

    @trigger_in_delay_us.setter  # type: ignore[no-redef]
    def trigger_in_delay_us(self, value: int) -> None:
        self.driver.set_trigger_in(Microseconds(int(value)))
        self._trigger_in_delay_us = int(value)

    @pymm_property(limits=(-20, 20000))
    def trigger_out_delay_us(self) -> int:
        """TRIG_OUT_1's edges against each pattern's exposure, microseconds (DLPU018 2.4.2.1)."""
        return self._trigger_out_delay_us

    @trigger_out_delay_us.setter  # type: ignore[no-redef]
    def trigger_out_delay_us(self, value: int) -> None:
        self.driver.set_trigger_out(1, rising_delay_us=int(value), falling_delay_us=int(value))
        self._trigger_out_delay_us = int(value)

    @pymm_property(is_read_only=True)
    def reused_uploads(self) -> int:
        """Images or sequences shown from the pattern memory without uploading them again."""
        return self._reused

    @pymm_property(is_read_only=True)
    def usb_reports(self) -> int:
        """64-byte HID reports of the last upload (a full-speed HID link sends at most one per ms)."""
        return self._usb_reports


class SimulatedLightFieldCamera(SimpleCameraDevice):
    """A light-field camera that renders a simulated microscope under the SLM's current image.

    Parameters
    ----------
    microscope : SimulatedMicroscope
    slm : DLPC900SLM
        The SLM whose mirrors light the sample; after each frame the camera pulses its trigger
        line (exposure-out to TRIG_IN_1), which steps a triggered sequence to its next pattern.
    """

    def __init__(self, microscope, slm: DLPC900SLM) -> None:
        super().__init__()
        self.microscope = microscope
        self.slm = slm
        self._exposure_ms = 10.0
        self._sample = "sample"
        self.frames_taken = 0
        self.sample_frames = 0

    def sensor_shape(self) -> tuple[int, int]:
        return tuple(self.microscope.sensor_shape)

    def dtype(self):
        return np.uint16

    def get_exposure(self) -> float:
        return self._exposure_ms

    def set_exposure(self, exposure: float) -> None:
        exposure = float(exposure)
        if not 0 < exposure <= 10_000:
            raise ValueError(f"camera exposure must be in (0, 10000] ms, got {exposure}")
        self._exposure_ms = exposure

    @pymm_property(allowed_values=["sample", "mirror"])
    def sample(self) -> str:
        """What lies under the objective: the fluorescent sample, or the calibration mirror."""
        return self._sample

    @sample.setter
    def sample(self, value: str) -> None:
        self._sample = str(value)

    def snap(self, buffer: np.ndarray) -> Mapping:
        start = time.perf_counter()
        shown = self.slm.showing()
        dark = shown is None
        if dark:
            shown = np.zeros(self.slm.shape(), np.float64)
        # the sample drifts from one of its frames to the next; the calibration mirror does not count
        frame = self.sample_frames if self._sample == "sample" else self.frames_taken
        raw = self.microscope.render(shown, frame, self._exposure_ms, self._sample)
        buffer[:] = np.clip(np.rint(raw), 0, np.iinfo(np.uint16).max).astype(np.uint16)
        self.frames_taken += 1
        self.sample_frames += self._sample == "sample"
        self.slm.trigger()
        return {"napari_vlfe_frame": str(frame), "napari_vlfe_sample": self._sample,
                "napari_vlfe_slm_dark": str(dark), "napari_vlfe_render_s": f"{time.perf_counter() - start:.4f}"}


def load_dlpc900(core: UniMMCore, backend=None, label: str = SLM_LABEL, serial_number: str | None = None
                 ) -> DLPC900SLM:
    """Load a DLPC900 SLM device into ``core`` (initialised, and made the core's SLM); with several
    controllers attached, ``serial_number`` names the one.

    The core's MDA engine, when it is pymmcore-plus's default, is replaced by
    :class:`DLPC900MDAEngine`, so that ``core.mda.run`` shows every event's ``slm_image``.
    """
    slm = DLPC900SLM(backend=backend, serial_number=serial_number)
    core.loadPyDevice(label, slm)
    core.initializeDevice(label)
    core.setSLMDevice(label)
    if type(core.mda.engine) is MDAEngine:  # a user's own engine is left alone
        core.mda.set_engine(DLPC900MDAEngine(core))
    return slm


class DLPC900MDAEngine(MDAEngine):
    """pymmcore-plus's MDA engine, with events that carry an SLM image run one by one.

    pymmcore-plus 0.18.1 merges consecutive events into one hardware-sequenced event where it can;
    a merged event keeps no ``slm_image`` when every event shows the same one (the SLM then shows
    nothing), and fails to build when they differ (its ``slm_sequence`` wants bytes). Events with
    an SLM image are therefore never merged; the rest are, as before.
    """

    def event_iterator(self, events):
        batch = []
        for event in events:
            if getattr(event, "slm_image", None) is None:
                batch.append(event)
                continue
            if batch:
                yield from super().event_iterator(batch)
                batch = []
            yield event
        if batch:
            yield from super().event_iterator(batch)


#: the simulated camera's pixel-size configuration (sample-plane um per camera pixel)
PIXEL_CONFIG = "SamplePlane"


def simulated_core(microscope, core: UniMMCore | None = None, backend: VirtualBackend | None = None
                   ) -> tuple[UniMMCore, DLPC900SLM, SimulatedLightFieldCamera]:
    """A ``UniMMCore`` holding a virtual DLPC900 (over pyusb) and a simulated light-field camera.

    The DMD is the virtual controller's (a DLP6500, 1080 x 1920): ``microscope.dmd_shape`` must
    match it."""
    core = core if core is not None else UniMMCore()
    backend = backend if backend is not None else VirtualBackend()
    slm = load_dlpc900(core, backend)
    if tuple(microscope.geometry.dmd_shape) != tuple(slm.shape()):
        raise ValueError(f"the microscope's DMD is {microscope.geometry.dmd_shape}; the controller drives "
                         f"{slm.shape()}: build the microscope with dmd_shape={slm.shape()}")
    camera = SimulatedLightFieldCamera(microscope, slm)
    core.loadPyDevice(CAMERA_LABEL, camera)
    core.initializeDevice(CAMERA_LABEL)
    core.setCameraDevice(CAMERA_LABEL)
    # no shutter (the DMD is the light's switch): an autoshutter would look for one and fail
    core.setAutoShutter(False)
    # the camera pixel in the sample, um, so MDA outputs and napari-micromanager's layers are in um
    imaging = microscope.imaging
    core.definePixelSizeConfig(PIXEL_CONFIG)
    core.setPixelSizeUm(PIXEL_CONFIG, imaging.device.pixel_pitch_um / imaging.objective.magnification)
    core.setPixelSizeConfig(PIXEL_CONFIG)
    return core, slm, camera


def guv_scale_microscope(seed: int = 0, **kwargs):
    """The shipped GUV set-up's optics (camera side as recorded, the paper's 60x DMD path) with
    drifting vesicles under a misaligned DMD path: the simulated pair's default microscope."""
    from napari_vlfe._paths import sample_data_dir
    from napari_vlfe.core.illumination.structured_light import Misalignment
    from napari_vlfe.core.optics.setup_io import load_setup
    from napari_vlfe.core.simulation.microscope import drifting_vesicles

    setup = load_setup(sample_data_dir() / "guv" / "setup.json")
    kwargs.setdefault("misalignment", Misalignment(shift_um=(1.2, -0.8), scale=1.01, blur_lenslets=0.5, noise=0.01))
    kwargs.setdefault("dmd_shape", (1080, 1920))  # the virtual DLPC900's DLP6500
    return setup, drifting_vesicles(setup.imaging, setup.illumination, seed=seed, **kwargs)


def calibrate_core(core: UniMMCore, setup, white, *, dark=None, exposure_ms: float = 10.0, progress=None):
    """MLA1's lenslet grid from the white frame, then T through the core's SLM and camera (a mirror
    in the focal plane). Returns (lenslet_grid, DeviceCalibration)."""
    from napari_vlfe.core.closed_loop import calibrate_through_devices
    from napari_vlfe.core.imaging.calibration import calibrate_lenslet_grid

    if setup.illumination is None:
        raise ValueError("the set-up has no illumination side (MLA2 + DMD): the calibration T needs one")
    grid = calibrate_lenslet_grid(np.asarray(white, np.float32), setup.imaging.lenslet_pitch_px, dark=dark)
    return grid, calibrate_through_devices(core, setup.imaging, setup.illumination, grid, white=white, dark=dark,
                                           exposure_ms=exposure_ms, progress=progress)
