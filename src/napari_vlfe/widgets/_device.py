"""Device dock: connect a DLPC900 (real or simulated), upload a mask or sequence, run it; masks stay in the
controller's pattern memory, so showing one again sends only its LUT."""

from typing import TYPE_CHECKING

from magicgui.widgets import CheckBox, ComboBox, Label, LineEdit, PushButton, SpinBox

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
        self.serial_number = describe(LineEdit(label="serial number", value=""),
                                      "With several controllers attached, the USB serial number of the one to "
                                      "drive (blank: the only one attached).")
        self.connect_button = describe(PushButton(text="Connect"), "Open the DLPC900 controller over USB HID.")
        self.disconnect_button = describe(PushButton(text="Disconnect", enabled=False), "Close the controller.")
        self.info = Label(value="not connected")
        self.info.native.setWordWrap(True)
        self.info.tooltip = "The connected controller, its DMD, firmware and hardware status."
        self.mask_layer = LayerChoice(self, "mask", carries("mask"),
                                      tooltip="A mask of step 4 (its DMD image layer).")
        self.exposure_us = describe(SpinBox(label="exposure (us)", value=10_000, min=105, max=16_777_215, step=100),
                                    "Exposure of a fully-on mirror; grey masks are split into binary-weighted bit "
                                    "planes whose exposures add up to it.", "us")
        self.dark_us = describe(SpinBox(label="dark time (us)", value=0, min=0, max=16_777_215, step=100),
                                "Dark time after each mask (after the last bit plane of a grey one).", "us")
        self.trigger = describe(ComboBox(label="trigger", choices=["internal", "external (wait for trigger)"],
                                         value="internal"), "Start each mask on the controller's clock or on a "
                                                            "trigger input (a grey mask takes one trigger: its bit "
                                                            "planes after the first run on the internal clock).")
        self.trigger_delay_us = describe(SpinBox(label="trigger-in delay (us)", value=105, min=105, max=65_535),
                                         "TRIG_IN_1: time from the trigger's edge to the pattern (DLPU018 2.4.3.1; "
                                         "at least the DMD's 105 us block load).", "us")
        self.trigger_out_us = describe(SpinBox(label="trigger-out delay (us)", value=0, min=-20, max=20_000),
                                       "TRIG_OUT_1's rising and falling edges against each pattern's exposure "
                                       "(DLPU018 2.4.2.1).", "us")
        self.keep_as = describe(LineEdit(label="keep as", value=""),
                                "A name for the uploaded mask in the controller's pattern memory (blank: named "
                                "after its content); a mask already there is shown again without an upload.")
        self.stored = describe(ComboBox(label="stored", choices=[]),
                               "Masks the controller holds: Show puts one in the LUT without uploading it.")
        self.order = describe(LineEdit(label="order", value=""),
                              "Show the stored patterns in this order, e.g. 2, 0, 1 (blank: as uploaded); each "
                              "keeps its exposure and trigger.")
        self.show_button = describe(PushButton(text="Show stored"),
                                    "Put the stored mask in the LUT (a few HID reports, no upload).")
        self.start_button = describe(PushButton(text="Start", enabled=False),
                                     "Start the uploaded sequence (after a complete upload only).")
        self.stop_button = describe(PushButton(text="Stop", enabled=False), "Stop the sequence.")
        self.live = Label(value="")
        self.live.tooltip = "The controller's sequencer state, polled every second."
        self.report = Label(value="")
        self.report.native.setWordWrap(True)
        self.report.tooltip = "What the last upload sent (kept until the next upload)."
        self.extend([self.simulated, self.serial_number, self.connect_button, self.disconnect_button, self.info,
                     self.mask_layer, self.exposure_us, self.dark_us, self.trigger, self.trigger_delay_us,
                     self.trigger_out_us, self.keep_as])
        self.finish_layout()
        self.extend([self.stored, self.order, self.show_button, self.start_button, self.stop_button, self.live,
                     self.report])
        self.driver = None
        self.virtual_device = None
        # while an upload runs, nothing else talks to the controller (one message at a time on its link)
        self.busy_buttons += [self.connect_button, self.disconnect_button, self.show_button, self.start_button,
                              self.stop_button]
        self.connect_button.changed.connect(self.connect)
        self.disconnect_button.changed.connect(self.disconnect)
        self.start_button.changed.connect(lambda *_: self._command("start"))
        self.stop_button.changed.connect(lambda *_: self._command("stop"))
        self.show_button.changed.connect(self.show_stored)
        from qtpy.QtCore import QTimer

        # parented to the dock's widget, so it stops and dies with the dock
        self._timer = QTimer(self.native)
        self._timer.setInterval(1000)
        self._timer.timeout.connect(self.refresh_status)
        self.sync_buttons()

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
            serial = self.serial_number.value.strip() or None
            self.driver = DLPC900Driver(backend=backend, serial_number=serial).connect()
            self.driver.set_idle(False)  # a previous session may have left the mirrors idling
            hardware = self.driver.hardware_status()
            self.info.value = (f"{self.driver.commands.name} with a {self.driver.dmd.name} "
                               f"({self.driver.dmd.width} x {self.driver.dmd.height}), firmware "
                               f"{self.driver.firmware_version()}, hardware status {hardware['raw']:#04x}")
        except (DeviceError, TimeoutError, OSError, ValueError) as exc:
            self.driver = None
            self.info.value = "not connected"
            self._fail(exc)
            return False
        self.sync_buttons()  # Start only once a complete sequence is uploaded
        self._sync_stored()
        self._timer.start()
        return True

    def _sync_stored(self) -> None:
        driver = self.driver
        names: list[str] = list(driver.library) if driver is not None else []
        self.stored.choices = names
        if driver is not None and driver.selected in names:
            self.stored.value = driver.selected

    def show_stored(self, *_):
        """Put a stored mask (in the given order) in the LUT; nothing is uploaded."""
        if self.driver is None or not self.stored.value:
            self._fail(ValueError("connect and upload a mask first: nothing is stored on the controller"))
            return None
        try:
            text = self.order.value.strip()
            order = [int(k) for k in text.replace(",", " ").split()] if text else None
            sent = self.driver.select_sequence(self.stored.value, order=order)
        except Exception as exc:
            self._fail(exc)
            return None
        self.report.value = f"showing stored {self.stored.value!r}: {sent} HID reports, nothing uploaded"
        self._sync_start()
        return sent

    def sync_buttons(self) -> None:
        """After an upload: Connect while none is connected, the rest while one is; Start after a
        complete upload only."""
        connected = self.driver is not None and self.driver.connected
        self.connect_button.enabled = not connected
        for button in (self.disconnect_button, self.stop_button, self.show_button, self.run_button):
            button.enabled = connected
        self._sync_start()

    def _sync_start(self) -> None:
        """Start is offered only for a complete upload (the driver refuses a partial one anyway)."""
        driver = self.driver
        self.start_button.enabled = bool(driver is not None and driver.connected
                                         and driver.sequence_state == "complete")

    def disconnect(self, *_):
        self._timer.stop()
        if self.driver is not None:
            self.driver.close(idle=True)  # stopped, mirrors idling (DLPU018 2.3.1.2), released
        self.driver = None
        self.info.value = "not connected"
        self.sync_buttons()
        self.stored.choices = []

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
        from napari_vlfe.device.frames import grey_sequence_timing, mask_to_dmd_frames

        if self.driver is None:
            raise ValueError("connect the DMD first")
        layer = self.mask_layer.value
        mask = self.layer_meta(layer, "mask", "an illumination mask")
        rays = layer.metadata[META]["rays"]
        rounding = layer.metadata[META].get("rounding", "nearest")  # "down" for a dose mask: budgets kept
        dark, exposure_us = int(self.dark_us.value), int(self.exposure_us.value)
        wait = self.trigger.value != "internal"
        delay, out_delay = int(self.trigger_delay_us.value), int(self.trigger_out_us.value)
        name = self.keep_as.value.strip() or None
        driver = self.driver

        def job(progress):
            # the frames are made here, in the worker: for a grey mask six DMD-sized bit planes
            frames, exposures = mask_to_dmd_frames(mask, rays, driver.dmd_shape, exposure_us=exposure_us,
                                                   min_exposure_us=driver.dmd.min_exposure_us, rounding=rounding)
            exposures, darks, waits = grey_sequence_timing(exposures, dark, wait)
            if wait:
                driver.set_trigger_in(delay)
            driver.set_trigger_out(1, rising_delay_us=out_delay, falling_delay_us=out_delay)
            return driver.show_frames(frames, exposures, darks, wait_for_trigger=waits, name=name, progress=progress)

        def done(report):
            if report.reused:
                self.report.value = (f"{report.n_patterns} pattern(s) already on the controller: LUT only, "
                                     f"{report.reports_sent:,} HID reports ({report.seconds:.2f} s)")
            else:
                self.report.value = (f"uploaded {report.n_patterns} pattern(s): {report.encoded_bytes:,} bytes in "
                                     f"{report.reports_sent:,} HID reports ({report.seconds:.2f} s)")
            self._sync_start()
            self._sync_stored()

        return job, done
