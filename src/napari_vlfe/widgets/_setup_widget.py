"""Optical set-up widget: load, edit and save a set-up; shows the sampling of each side."""


from pathlib import Path
from typing import TYPE_CHECKING

from magicgui.widgets import Container, FileEdit, FloatSpinBox, Label, PushButton, SpinBox, TextEdit

from napari_vlfe._tables import sampling_table_text
from napari_vlfe.core.optics.sampling import MicrolensArray, Objective, OpticalSetup, OpticalSide, PixelDevice
from napari_vlfe.core.optics.setup_io import load_setup, save_setup

if TYPE_CHECKING:
    import napari


class OpticalSetupWidget(Container):
    """Imaging-side optics form, prefilled from a set-up file, with the derived sampling table."""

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
        self.update_button = PushButton(text="Update sampling")
        self.save_button = PushButton(text="Save set-up as JSON…")
        self.save_path = FileEdit(label="save to", filter="*.json", mode="w")
        self.status = Label(value="")
        self.table = TextEdit(value="", label="sampling")
        self.table.native.setReadOnly(True)
        self.extend([
            self.path, self.load_button, self.magnification, self.numerical_aperture, self.immersion_index,
            self.pitch_um, self.focal_length_um, self.pixel_pitch_um, self.width_px, self.height_px,
            self.wavelength_nm, self.update_button, self.table, self.save_path, self.save_button, self.status,
        ])
        self.load_button.changed.connect(self.load)
        self.update_button.changed.connect(self.update_sampling)
        self.save_button.changed.connect(self.save)

    # -- thin shell: the form <-> OpticalSetup, the physics lives in core.optics ----------------
    def _notify(self, message: str, error: bool = False) -> None:
        from napari.utils.notifications import show_error, show_info

        self.status.value = message
        (show_error if error else show_info)(message)

    def set_setup(self, setup: OpticalSetup) -> None:
        side = setup.imaging
        self._setup = setup
        self.magnification.value = side.objective.magnification
        self.numerical_aperture.value = side.objective.numerical_aperture
        self.immersion_index.value = side.objective.immersion_index
        self.pitch_um.value = side.microlens_array.pitch_um
        self.focal_length_um.value = side.microlens_array.focal_length_um
        self.pixel_pitch_um.value = side.device.pixel_pitch_um
        self.width_px.value = side.device.width_px
        self.height_px.value = side.device.height_px
        self.wavelength_nm.value = side.wavelength_nm
        self.table.value = sampling_table_text(setup)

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
        self._setup = setup
        self.table.value = sampling_table_text(setup)
        self.status.value = "sampling updated"

    def save(self, *_):
        try:
            setup = self.setup_from_form()
            path = save_setup(setup, Path(self.save_path.value))
        except (ValueError, OSError) as exc:
            self._notify(str(exc), error=True)
            return
        self._notify(f"saved {path}")
