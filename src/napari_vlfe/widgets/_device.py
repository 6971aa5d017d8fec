"""Device dock: connect a DLPC900 (real or simulated), upload a mask or sequence, run it."""

from typing import TYPE_CHECKING

from magicgui.widgets import CheckBox, ComboBox, Label, PushButton, SpinBox

from napari_vlfe.widgets._common import META, LayerChoice, StepWidget, carries, describe, notify

if TYPE_CHECKING:
    import napari


class DeviceDock(StepWidget):
    """Drive the DMD: every device error is a message, uploads run in a worker with progress and cancel."""

    run_label = "Upload mask"
    busy_text = "uploading to the DMD"

    def __init__(self, viewer: "napari.viewer.Viewer"):
        super().__init__(viewer)
        self.simulated = describe(CheckBox(label="simulated DLPC900", value=True),
                                  "Talk to a virtual DLPC900 over the same USB HID protocol (no hardware needed).")
        self.connect_button = describe(PushButton(text="Connect"), "Open the DLPC900 controller over USB HID.")
        self.disconnect_button = describe(PushButton(text="Disconnect", enabled=False), "Close the controller.")
        self.info = Label(value="not connected")
        self.info.native.setWordWrap(True)
        self.info.tooltip = "The connected controller, its DMD, firmware and hardware status."
        self.mask_layer = LayerChoice(self, "mask", carries("mask"),
                                      tooltip="A mask of step 4 (its DMD image layer).")
        self.exposure_us = describe(SpinBox(label="exposure", value=10_000, min=105, max=16_777_215, step=100),
                                    "Exposure of a fully-on mirror; grey masks are split into binary-weighted bit "
                                    "planes.", "us")
        self.dark_us = describe(SpinBox(label="dark time", value=0, min=0, max=16_777_215, step=100),
                                "Dark time after each pattern.", "us")
        self.trigger = describe(ComboBox(label="trigger", choices=["internal", "external (wait for trigger)"],
                                         value="internal"), "Start each pattern on the controller's clock or on a "
                                                            "trigger input.")
        self.start_button = describe(PushButton(text="Start", enabled=False),
                                     "Start the uploaded sequence (after a complete upload only).")
        self.stop_button = describe(PushButton(text="Stop", enabled=False), "Stop the sequence.")
        self.live = Label(value="")
        self.live.tooltip = "The controller's sequencer state, polled every second."
        self.report = Label(value="")
        self.report.native.setWordWrap(True)
        self.report.tooltip = "What the last upload sent (kept until the next upload)."
        self.extend([self.simulated, self.connect_button, self.disconnect_button, self.info, self.mask_layer,
                     self.exposure_us, self.dark_us, self.trigger])
        self.finish_layout()
        self.extend([self.start_button, self.stop_button, self.live, self.report])
        self.driver = None
        self.virtual_device = None
        self.connect_button.changed.connect(self.connect)
        self.disconnect_button.changed.connect(self.disconnect)
        self.start_button.changed.connect(lambda *_: self._command("start"))
        self.stop_button.changed.connect(lambda *_: self._command("stop"))
        from qtpy.QtCore import QTimer

        # parented to the dock's widget, so it stops and dies with the dock
        self._timer = QTimer(self.native)
        self._timer.setInterval(1000)
        self._timer.timeout.connect(self.refresh_status)

    def _fail(self, exc: Exception) -> None:
        self.live.value = f"error: {exc}"
        notify(f"DMD: {exc}", error=True)
        self._sync_start()

    def connect(self, *_):
        from napari_vlfe.device import DeviceError, DLPC900Driver, VirtualBackend, VirtualDLPC900

        try:
            backend = None
            if self.simulated.value:
                self.virtual_device = VirtualDLPC900()
                backend = VirtualBackend(self.virtual_device)
            self.driver = DLPC900Driver(backend=backend).connect()
            hardware = self.driver.hardware_status()
            self.info.value = (f"{self.driver.commands.name} with a {self.driver.dmd.name} "
                               f"({self.driver.dmd.width} x {self.driver.dmd.height}), firmware "
                               f"{self.driver.firmware_version()}, hardware status {hardware['raw']:#04x}")
        except (DeviceError, TimeoutError, OSError, ValueError) as exc:
            self.driver = None
            self.info.value = "not connected"
            self._fail(exc)
            return False
        for button in (self.disconnect_button, self.stop_button):
            button.enabled = True
        self._sync_start()  # Start only once a complete sequence is uploaded
        self._timer.start()
        return True

    def _sync_start(self) -> None:
        """Start is offered only for a complete upload (the driver refuses a partial one anyway)."""
        driver = self.driver
        self.start_button.enabled = bool(driver is not None and driver.connected
                                         and driver.sequence_state == "complete")

    def disconnect(self, *_):
        self._timer.stop()
        if self.driver is not None:
            self.driver.close()
        self.driver = None
        self.info.value = "not connected"
        for button in (self.disconnect_button, self.start_button, self.stop_button):
            button.enabled = False

    def refresh_status(self):
        if self.driver is None or not self.driver.connected or (self.worker is not None and self.worker.is_running):
            return
        try:
            status = self.driver.main_status()
        except Exception as exc:  # a status poll must never take the UI down
            self._timer.stop()
            self._fail(exc)
            return
        self.live.value = "running" if status["running"] else "stopped"
        self._sync_start()

    def _command(self, name: str):
        try:
            getattr(self.driver, name)()
        except Exception as exc:
            self._fail(exc)
            return False
        self.refresh_status()
        return True

    def prepare(self):
        from napari_vlfe.device.frames import mask_to_dmd_frames

        if self.driver is None:
            raise ValueError("connect the DMD first")
        layer = self.mask_layer.value
        mask = self.layer_meta(layer, "mask", "an illumination mask")
        rays = layer.metadata[META]["rays"]
        rounding = layer.metadata[META].get("rounding", "nearest")  # "down" for a dose mask: budgets kept
        dark, exposure_us = int(self.dark_us.value), int(self.exposure_us.value)
        wait = self.trigger.value != "internal"
        driver = self.driver

        def job(progress):
            # the frames are made here, in the worker: for a grey mask six DMD-sized bit planes
            frames, exposures = mask_to_dmd_frames(mask, rays, driver.dmd_shape, exposure_us=exposure_us,
                                                   min_exposure_us=driver.dmd.min_exposure_us, rounding=rounding)
            return driver.upload_sequence(frames, exposure_us=[int(e) for e in exposures], dark_time_us=dark,
                                          wait_for_trigger=wait, progress=progress)

        def done(report):
            self.report.value = (f"uploaded {report.n_patterns} pattern(s): {report.encoded_bytes:,} bytes in "
                                 f"{report.reports_sent:,} HID reports ({report.seconds:.2f} s)")
            self._sync_start()

        return job, done
