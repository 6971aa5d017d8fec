"""Closed-loop dock: calibrate T through Micro-Manager devices, run the loop, save the session + NWB.

The devices are a pymmcore-plus ``UniMMCore`` holding the simulated pair: a virtual DLPC900 over
pyusb and the simulated light-field camera. A real camera and DMD run the same loop from the
command line (``napari-vlfe closed-loop --config``), whose set-up and white frame come from files.
Every core call runs in a worker.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

from magicgui.widgets import ComboBox, FileEdit, FloatSpinBox, Label, PushButton, SpinBox

from napari_vlfe.widgets._common import StepWidget, describe, notify

if TYPE_CHECKING:
    import napari



def _micromanager_missing() -> str | None:
    try:
        import pymmcore_plus  # noqa: F401
        import useq  # noqa: F401
    except ImportError as exc:
        return f"needs the micromanager extra: pip install 'napari-vlfe[micromanager]' ({exc.name} is missing)"
    return None


class LoopDock(StepWidget):
    """The paper's loop against real Micro-Manager calls: record, reconstruct, follow, mask, project, re-record."""

    run_label = "Run loop"
    busy_text = "running the closed loop"

    def __init__(self, viewer: napari.viewer.Viewer):
        super().__init__(viewer)
        self.devices = Label(value="virtual DLPC900 + simulated camera")
        self.devices.native.setWordWrap(True)
        self.devices.tooltip = ("A UniMMCore holding a virtual DLPC900 (over pyusb) and a simulated light-field camera "
                                "(drifting vesicles at the GUV recording's scale). Real devices: napari-vlfe "
                                "closed-loop --config.")
        self.calibrate_button = describe(PushButton(text="Calibrate T"),
                                         "Structured light on a mirror: the Gray codes shown on the SLM, recorded by "
                                         "the camera, decoded into T (the simulated camera switches to its mirror).")
        self.calibration_info = Label(value="T: not measured")
        self.calibration_info.native.setWordWrap(True)
        self.calibration_info.tooltip = ("The calibration T in use: patterns shown, imaging rays mapped, and the "
                                         "fitted shift, rotation and scale of the DMD path against the camera's.")
        self.iterations = describe(SpinBox(label="iterations", value=10, min=1, max=10_000),
                                   "Time points of the loop (a useq-schema time plan).")
        self.interval = describe(FloatSpinBox(label="interval", value=0.0, min=0.0, max=3600.0, step=0.5),
                                 "Least time between the starts of two iterations.", "s")
        # in us, as the DMD tab's exposure: one unit per quantity across the tabs
        self.exposure_us = describe(SpinBox(label="exposure", value=10_000, min=200, max=10_000_000, step=1000),
                                    "Camera and DMD exposure of each record.", "us")
        self.strategy = describe(ComboBox(label="strategy", choices=["S1", "S2", "S3"], value="S2"),
                                 "The ray cast that makes each mask from the followed labels.")
        self.session_folder = describe(FileEdit(label="session", mode="d", value="out/closed_loop/session"),
                                       "Where Save writes the session (OME-Zarr + JSON) and its NWB file beside it.")
        self.save_button = describe(PushButton(text="Save session + NWB", enabled=False),
                                    "Write the last loop's patterns, frames, volumes and records.")
        self.extend([self.devices, self.calibrate_button, self.calibration_info, self.iterations, self.interval,
                     self.exposure_us, self.strategy])
        self.finish_layout()
        self.extend([self.session_folder, self.save_button])
        self.busy_buttons += [self.calibrate_button, self.save_button]
        self._missing = _micromanager_missing()
        #: the loop's own viewer: its (t, z, y, x) layers come from the simulated devices' world, not
        #: the user's sample, so they never lie over the user's layers in the main viewer
        self.loop_viewer: napari.Viewer | None = None
        #: the parts of making the loop's window still to run, one per turn of the event loop
        self._window_parts: list = []
        self.core = None
        self.setup = None
        self.white = None
        self.world = None
        self.grid = None
        self.calibration = None
        self.last = None
        self.sync_buttons()
        if self._missing:
            self.status.value = self._missing
        self.calibrate_button.changed.connect(self.calibrate)
        self.save_button.changed.connect(self.save)

    def sync_buttons(self) -> None:
        """Calibrate and run need the micromanager extra; Save needs a loop run."""
        for button in (self.calibrate_button, self.run_button):
            button.enabled = self._missing is None
        self.save_button.enabled = self.last is not None

    def _open_devices(self):
        """The core, its set-up and white frame, made once (in the calibration's worker)."""
        if self.core is not None:
            return
        import logging

        from napari_vlfe.device import mm

        logging.getLogger("pymmcore-plus").setLevel(logging.CRITICAL)  # no Micro-Manager installation is needed
        self.setup, self.world = mm.guv_scale_microscope()
        self.core, _, _ = mm.simulated_core(self.world)
        self.white = self.world.white()

    def calibrate(self, *_):
        from napari_vlfe.device import mm

        exposure = self.exposure_us.value / 1000.0

        def job(progress):
            # the devices are made here, in the worker: the simulated camera's world takes 0.3 s
            progress(0, 1, "opening the devices")
            self._open_devices()
            core, setup, white, world = self.core, self.setup, self.white, self.world
            if world is not None:
                core.setProperty(mm.CAMERA_LABEL, "sample", "mirror")
            try:
                return mm.calibrate_core(core, setup, white, exposure_ms=exposure, progress=progress)
            finally:
                if world is not None:
                    core.setProperty(mm.CAMERA_LABEL, "sample", "sample")

        def done(result):
            from napari_vlfe.core.illumination.structured_light import fit_misalignment

            self.grid, measured = result
            self.calibration = measured.calibration
            fit = fit_misalignment(measured.calibration)
            self.calibration_info.value = (
                f"T: {measured.n_patterns} patterns, {measured.total_s:.1f} s; shift ({fit.shift_um[0]:.2f}, "
                f"{fit.shift_um[1]:.2f}) um, {fit.rotation_deg:.2f} deg, x{fit.scale:.3f}")
            self.calibration_info.tooltip = (
                f"{measured.n_patterns} Gray-code patterns and inverses: upload {measured.upload_s:.2f} s, capture "
                f"{measured.capture_s:.2f} s (camera-bound {measured.camera_bound_s:.2f} s), decode "
                f"{measured.decode_s:.2f} s; {100 * measured.calibration.fraction_mapped:.1f} % of imaging rays mapped")
            self.status.value = "T measured"
            self._loop_window_in_turns()

        return self.run(job, done, busy_text="calibrating T")

    def prepare(self):
        import useq

        from napari_vlfe.core.closed_loop import LoopSetup, run_closed_loop

        if self.core is None or self.calibration is None:
            raise ValueError("calibrate T first (Calibrate T)")
        setup = LoopSetup(self.setup.imaging, self.setup.illumination, self.grid, self.calibration, white=self.white,
                          strategy=self.strategy.value, exposure_ms=self.exposure_us.value / 1000.0)
        sequence = useq.MDASequence(time_plan={"interval": float(self.interval.value),
                                               "loops": int(self.iterations.value)})
        core = self.core
        total = int(self.iterations.value)
        # made when T was measured; again here if the user closed it since
        self._loop_window()

        def job(progress):
            def said(record):
                progress(record.index + 1, total, f"closed loop: iteration {record.index + 1}: E/N measured "
                         f"{record.measured_contrast:.3g}, predicted {record.predicted_contrast:.3g}")

            from napari_vlfe._layers import contrast_range

            result = run_closed_loop(core, setup, sequence, progress=progress, on_iteration=said)
            # the z-stacks' contrast limits here, in the worker, not by a scan on the GUI thread
            return result, contrast_range(result.zstack_masked)

        return job, lambda outcome: self.show_result(*outcome)

    def _loop_window(self):
        """The loop's window with its two layers, empty until a run fills them in: made at once where
        :meth:`_loop_window_in_turns` has not made it (the user closed it since), finished at once
        where that is still under way."""
        while self._window_parts:
            self._window_parts.pop(0)()
        window = self._viewer_for_loop()
        for name, data, kind, extra in self._placeholders():
            if name not in window.layers:
                self.add_or_update(name, data, kind, viewer=window, axis_labels=self.AXES, units=self.UNITS,
                                   **extra)
        return window

    def _placeholders(self):
        import numpy as np

        return self._layer_kinds(np.zeros((1, 1, 2, 2), np.float32), np.zeros((1, 1, 2, 2), np.uint8), (0.0, 1.0))

    def _loop_window_in_turns(self) -> None:
        """The loop's window and its two layers, made when T has been measured, before any run, so
        that a run's result only fills the layers in. Each part in its own turn of the event loop,
        the window hidden until its layers are there: a full garbage collection first, then the
        viewer, each layer, the window shown. Together (a new viewer, two layers, and the collection
        that making them brought on) they had stalled the window 2.5x napari's cost of adding one
        layer (docs/ui_responsiveness.md).

        The collection is one Python would run anyway inside these parts: the objects that the
        calibration and a new viewer make pass its threshold, and a full collection takes 0.2-0.4 s
        in this process. Run in a turn of its own, it does not stack on the viewer's own cost."""
        import gc
        from functools import partial

        from qtpy.QtCore import QTimer

        from napari_vlfe.widgets._common import TURN_MS

        if self._window_alive() or self._window_parts:
            return
        self.loop_viewer = None  # closed by the user, if any: a new one

        def hidden():  # the viewer the second part made, still hidden
            if self.loop_viewer is None:
                raise RuntimeError("the loop's window was closed while it was made")
            return self.loop_viewer

        def add(name, data, kind, extra) -> None:
            self.add_or_update(name, data, kind, viewer=hidden(), axis_labels=self.AXES, units=self.UNITS, **extra)

        parts: list[Callable[[], object]] = [gc.collect, lambda: self._viewer_for_loop(show=False)]
        parts += [partial(add, *placeholder) for placeholder in self._placeholders()]
        parts.append(lambda: hidden().window.show())
        self._window_parts = parts

        def next_part():
            if not parts:  # a run finished them meanwhile (:meth:`_loop_window`)
                return
            try:
                parts.pop(0)()
            except RuntimeError:  # its window closed meanwhile: a run makes a new one
                parts.clear()
                self.loop_viewer = None
            if parts:
                QTimer.singleShot(TURN_MS, next_part)

        QTimer.singleShot(TURN_MS, next_part)

    def _window_alive(self) -> bool:
        window = self.loop_viewer
        if window is None or window.window is None or window.window._qt_window is None:
            return False
        try:
            return window.window._qt_window.isVisible()
        except RuntimeError:  # closed: its Qt window deleted
            return False

    def _viewer_for_loop(self, show: bool = True):
        """The loop's own napari viewer (made on first use, again after the user closed it); hidden
        with ``show=False``, for :meth:`_loop_window_in_turns` to show."""
        import napari

        if not self._window_alive():
            from napari_vlfe.widgets._common import _let_the_window_breathe

            self.loop_viewer = napari.Viewer(title="napari-vlfe closed loop (simulated devices)", show=show)
            if show:
                _let_the_window_breathe()  # the window drawn before its first layer is added
        return self.loop_viewer

    #: the loop's layers: iteration (s apart), then the z-stack's axes
    AXES = ("t", "z", "y", "x")
    UNITS = ("s", "um", "um", "um")

    @staticmethod
    def _layer_kinds(zstack, labels, limits):
        """(name, data, kind, look) of the loop's two layers; ``limits``: the z-stacks' contrast limits."""
        from napari_vlfe._layers import CLASS_COLOURS

        return (("loop: z-stack under the masks", zstack, "image",
                 {"colormap": "magma", "blending": "additive", "contrast_limits": limits}),
                ("loop: E/N/O followed", labels, "labels", {"colormap": dict(CLASS_COLOURS), "opacity": 0.5}))

    def show_result(self, result, limits):
        import numpy as np

        from napari_vlfe.widgets._common import _let_the_window_breathe

        self.last = result
        g = result.grid
        window = self._viewer_for_loop()
        placement = {"scale": (1.0, *g.spacing_um), "translate": (0.0, *g.origin_um)}
        reshaped = False
        for name, data, kind, extra in self._layer_kinds(result.zstack_masked, result.labels, limits):
            # the layers made before the run (or by the last run) take the result in place
            reshaped |= name in window.layers and window.layers[name].data.shape != data.shape
            self.add_or_update(name, data, kind, viewer=window, axis_labels=self.AXES, units=self.UNITS,
                               **placement, **extra)
            _let_the_window_breathe()
        window.dims.axis_labels = self.AXES
        if reshaped:  # the view framed the placeholders (or another run's volume)
            window.reset_view()
        measured = np.array([r.measured_contrast for r in result.records])
        predicted = np.array([r.predicted_contrast for r in result.records])
        compute = np.array([r.compute_s for r in result.records]) * 1000
        self.status.value = (f"{len(result.records)} patterns; E/N measured {np.median(measured):.3g}, predicted "
                             f"{np.median(predicted):.3g}; {np.median(compute):.0f} ms compute (medians); layers in "
                             "the closed loop's window")

    def save(self, *_):
        """Write the last loop's session and its NWB file beside it, in a worker (seconds of HDF5
        and Zarr writing that stalled the window on the GUI thread)."""
        from pathlib import Path

        from napari_vlfe.core.io.loop_records import save_and_export
        from napari_vlfe.widgets._common import checked_path

        if self.last is None:
            return None
        try:
            folder = Path(checked_path(self.session_folder, "session", folder=True, required=True, must_exist=False))
        except (ValueError, OSError) as exc:
            self.status.value = f"error: {exc}"
            notify(str(exc), error=True)
            return None
        last = self.last

        def job(progress):
            progress(0, 1, f"saving the loop session to {folder.name} and {folder.with_suffix('.nwb').name}")
            # in a process of its own: pynwb and h5py hold the GIL for seconds (the window froze)
            return save_and_export(last, folder, description="napari-vlfe closed loop (napari dock)")[1]

        def done(nwb):
            self.status.value = f"saved {folder} and {nwb.name}"

        return self.run(job, done, busy_text="saving the session")
