"""Optical set-up widget: load, edit and save a set-up; shows the sampling of each side."""


from pathlib import Path
from typing import TYPE_CHECKING

from magicgui.widgets import Container, FileEdit, FloatSpinBox, Label, PushButton, SpinBox, TextEdit
from psygnal import Signal

from napari_vlfe._tables import sampling_table_text
from napari_vlfe.core.optics.sampling import MicrolensArray, Objective, OpticalSetup, OpticalSide, PixelDevice
from napari_vlfe.core.optics.setup_io import load_setup, save_setup
from napari_vlfe.widgets._common import describe

if TYPE_CHECKING:
    import napari


class OpticalSetupWidget(Container):
    """Imaging-side optics form, prefilled from a set-up file, with the derived sampling table.

    It tells, never reaches into, the other steps: ``setup_changed`` carries every set-up the form
    takes (loaded, shown, updated), ``applied`` the one "Use for step 1's frame" hands to the steps.
    """

    setup_changed = Signal(object)
    applied = Signal(object)

    def __init__(self, viewer: "napari.viewer.Viewer"):
        super().__init__(labels=True)
        self._viewer = viewer
        self._setup: OpticalSetup | None = None
        self.path = FileEdit(label="set-up file", filter="*.json *.txt", mode="r")
        self.load_button = PushButton(text="Load")
        self.magnification = FloatSpinBox(label="magnification M", value=60, min=1, max=200, step=1)
        self.numerical_aperture = FloatSpinBox(label="NA", value=1.2, min=0.01, max=1.7, step=0.01)
        self.immersion_index = FloatSpinBox(label="immersion n", value=1.33, min=1.0, max=1.8, step=0.01)
        self.pitch_um = FloatSpinBox(label="lenslet pitch (um)", value=100, min=1, max=5000)
        self.focal_length_um = FloatSpinBox(label="lenslet focal length (um)", value=2500, min=1, max=100000)
        self.pixel_pitch_um = FloatSpinBox(label="pixel pitch (um)", value=6.5, min=0.1, max=100, step=0.1)
        self.width_px = SpinBox(label="width (px)", value=2048, min=1, max=100000)
        self.height_px = SpinBox(label="height (px)", value=2048, min=1, max=100000)
        self.wavelength_nm = FloatSpinBox(label="wavelength (nm)", value=593, min=100, max=20000)
        from napari_vlfe.core.threads import available_cpus

        # every step's core call runs with this many threads (0: the CPUs not busy when it starts)
        self.threads = SpinBox(label="threads (0: auto)", value=0, min=0, max=available_cpus())
        self.update_button = PushButton(text="Update sampling")
        self.apply_button = PushButton(text="Use for step 1's frame", enabled=False)
        self.save_button = PushButton(text="Save set-up as JSON…")
        self.save_path = FileEdit(label="save to", filter="*.json", mode="w")
        self.status = Label(value="")
        self.status.native.setWordWrap(True)
        self.table = TextEdit(value="", label="sampling")
        self.table.native.setReadOnly(True)
        self.table.native.setMinimumHeight(180)
        self.shown_from = ""
        self.extend([
            self.path, self.load_button, self.magnification, self.numerical_aperture, self.immersion_index,
            self.pitch_um, self.focal_length_um, self.pixel_pitch_um, self.width_px, self.height_px,
            self.wavelength_nm, self.update_button, self.apply_button, self.table, self.save_path, self.save_button,
            self.threads, self.status,
        ])
        for widget, text, unit in (
                (self.path, "A set-up file (setup.json, napari-LF's metadata.txt) to load into the form.", ""),
                (self.load_button, "Load the file above into the form.", ""),
                (self.magnification, "Objective magnification M.", ""),
                (self.numerical_aperture, "Objective numerical aperture.", ""),
                (self.immersion_index, "Refractive index of the immersion medium.", ""),
                (self.pitch_um, "Lenslet pitch m of the microlens array.", "um"),
                (self.focal_length_um, "Lenslet focal length.", "um"),
                (self.pixel_pitch_um, "Camera pixel pitch p.", "um"),
                (self.width_px, "Camera width.", "pixels"),
                (self.height_px, "Camera height.", "pixels"),
                (self.wavelength_nm, "Emission wavelength.", "nm"),
                (self.update_button, "Recompute the sampling table from the form.", ""),
                (self.apply_button, "The calibration (step 1) and every later step use the form's optics for the "
                                    "raw frame chosen in step 1.", ""),
                (self.table, "Sampling of each side (Eqs. 1-3 of the paper): lenslets, directions, focusable "
                             "range F, depth of field S.", ""),
                (self.save_path, "Where to save the form as JSON.", ""),
                (self.save_button, "Save the form's set-up (the illumination side is kept).", ""),
                (self.threads, "Threads every step's computation may use (numba, BLAS, FFTs, dask). 0: the CPUs "
                               "not busy with other work when a step starts (other users' jobs, other "
                               "plugins), so a shared machine is not oversubscribed.", ""),
                (self.status, "What the form did last.", "")):
            describe(widget, text, unit)
        self.load_button.changed.connect(self.load)
        self.update_button.changed.connect(self.update_sampling)
        self.apply_button.changed.connect(self.apply)
        self.save_button.changed.connect(self.save)

    # -- thin shell: the form <-> OpticalSetup, the physics lives in core.optics ----------------
    def _notify(self, message: str, error: bool = False) -> None:
        from napari.utils.notifications import show_error, show_info

        self.status.value = message
        (show_error if error else show_info)(message)

    def show_setup(self, setup: OpticalSetup | None, source: str) -> None:
        """Show the set-up of a frame the user chose (step 1): the form is what the steps use."""
        # something must listen: the workspace connects step 1 to ``applied``
        self.apply_button.enabled = setup is not None and len(self.applied) > 0
        if setup is None:
            return
        self.set_setup(setup)
        self.shown_from = source
        self.status.value = f"the set-up of {source}"

    def apply(self, *_):
        """Hand the form's set-up to the steps (step 1's chosen frame)."""
        try:
            setup = self.setup_from_form()
        except ValueError as exc:
            self._notify(str(exc), error=True)
            return None
        self._keep(setup)
        self.status.value = "no raw frame chosen in step 1"
        self.applied.emit(setup)  # the listener reports where it went (:meth:`report_applied`)
        return setup

    def report_applied(self, target: str | None) -> None:
        """Say where the last applied set-up went (the raw frame's name), or that none was chosen."""
        self.status.value = f"used for {target}" if target else "no raw frame chosen in step 1"

    @property
    def setup(self) -> OpticalSetup | None:
        """The set-up the form holds (loaded, shown or last updated)."""
        return self._setup

    def _keep(self, setup: OpticalSetup) -> None:
        self._setup = setup
        self.table.value = sampling_table_text(setup)
        self.setup_changed.emit(setup)

    def set_setup(self, setup: OpticalSetup) -> None:
        """Fill the form from a set-up (its imaging side; the illumination side is kept)."""
        side = setup.imaging
        self.magnification.value = side.objective.magnification
        self.numerical_aperture.value = side.objective.numerical_aperture
        self.immersion_index.value = side.objective.immersion_index
        self.pitch_um.value = side.microlens_array.pitch_um
        self.focal_length_um.value = side.microlens_array.focal_length_um
        self.pixel_pitch_um.value = side.device.pixel_pitch_um
        self.width_px.value = side.device.width_px
        self.height_px.value = side.device.height_px
        self.wavelength_nm.value = side.wavelength_nm
        self._keep(setup)

    def setup_from_form(self) -> OpticalSetup:
        imaging = OpticalSide(
            objective=Objective(self.magnification.value, self.numerical_aperture.value, self.immersion_index.value),
            microlens_array=MicrolensArray(self.pitch_um.value, self.focal_length_um.value),
            device=PixelDevice(self.pixel_pitch_um.value, self.width_px.value, self.height_px.value, "camera"),
            wavelength_nm=self.wavelength_nm.value,
            name="imaging",
        )
        previous = self._setup
        return OpticalSetup(
            imaging=imaging,
            illumination=None if previous is None else previous.illumination,
            description="" if previous is None else previous.description,
        )

    def load(self, *_):
        path = Path(self.path.value)
        if not str(self.path.value).strip() or path == Path(".") or path.is_dir():
            # an empty field is the current folder to magicgui: say what is missing, not "[Errno 21]"
            self._notify("choose a set-up file first (setup.json or napari-LF's metadata.txt)", error=True)
            return
        try:
            self.set_setup(load_setup(path))
        except (ValueError, FileNotFoundError, OSError) as exc:
            self._notify(str(exc), error=True)
            return
        self._notify(f"loaded {path.name}")

    def update_sampling(self, *_):
        try:
            setup = self.setup_from_form()
        except ValueError as exc:
            self._notify(str(exc), error=True)
            return
        self._keep(setup)
        self.status.value = "sampling updated"

    def save(self, *_):
        try:
            from napari_vlfe.widgets._common import checked_path

            setup = self.setup_from_form()
            # an empty field reads as the working folder: say so, not "[Errno 21] Is a directory"
            target = checked_path(self.save_path, "save to", required=True, must_exist=False)
            path = save_setup(setup, target)
        except (ValueError, OSError) as exc:
            self._notify(str(exc), error=True)
            return
        self._notify(f"saved {path}")
