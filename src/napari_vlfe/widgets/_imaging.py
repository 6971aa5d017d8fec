"""Light-field import and calibration; focal stack and deconvolution."""

from typing import TYPE_CHECKING

import numpy as np
from magicgui.widgets import ComboBox, FileEdit, FloatSpinBox, Label, PushButton, SpinBox

from napari_vlfe.widgets._common import META, StepWidget, checked_path, notify

if TYPE_CHECKING:
    import napari


def _image_layers(widget):
    viewer = widget._viewer
    return [layer for layer in viewer.layers if type(layer).__name__ == "Image"]


class _LayerChoice(ComboBox):
    """A combo box of the viewer's layers that carry a given pipeline key."""

    def __init__(self, owner, key: str, label: str, kinds=("Image",)):
        self._owner, self._key, self._kinds = owner, key, kinds
        super().__init__(label=label, choices=self._choices)

    def _choices(self, *_):
        viewer = self._owner._viewer
        return [(layer.name, layer) for layer in viewer.layers
                if type(layer).__name__ in self._kinds and self._key in layer.metadata.get(META, {})]


class CalibrationWidget(StepWidget):
    """Open a raw light field with its white and dark frames, fit the lenslet grid, decode to 4D."""

    run_label = "Calibrate and decode"
    busy_text = "calibrating the lenslet grid"

    def __init__(self, viewer: "napari.viewer.Viewer"):
        super().__init__(viewer)
        self.raw_file = FileEdit(label="raw light field", filter="*.tif *.tiff *.png", mode="r")
        self.open_button = PushButton(text="Open with its metadata")
        self.raw_layer = _LayerChoice(self, "setup", "raw layer")
        self.white_file = FileEdit(label="white frame (optional: else found beside the raw)", filter="*.tif *.tiff *.png",
                                   mode="r")
        self.dark_file = FileEdit(label="dark frame (optional)", filter="*.tif *.tiff *.png", mode="r")
        self.setup_file = FileEdit(label="set-up (optional: else the metadata)", filter="*.json *.txt", mode="r")
        self.optics = Label(value="")
        self.n_directions = SpinBox(label="directions per lenslet (0: auto)", value=0, min=0, max=64)
        self.extend([self.raw_file, self.open_button, self.raw_layer, self.white_file, self.dark_file,
                     self.setup_file, self.optics, self.n_directions])
        self.finish_layout()
        self.open_button.changed.connect(self.open_file)
        self.raw_layer.changed.connect(self.show_optics)
        viewer.layers.events.inserted.connect(lambda e: self.raw_layer.reset_choices())

    def show_optics(self, *_):
        """One line of the optics the layer's metadata (or the chosen set-up file) prefills."""
        layer = self.raw_layer.value
        if layer is None:
            self.optics.value = ""
            return
        side = layer.metadata.get(META, {}).get("setup").imaging
        o = side.objective
        self.optics.value = (f"{o.magnification:g}x/{o.numerical_aperture:g} NA, n = {o.immersion_index:g}, "
                             f"lenslets {side.microlens_array.pitch_um:g} um, pixels {side.device.pixel_pitch_um:g} um, "
                             f"{side.wavelength_nm:g} nm (edit in the Optical set-up widget)")

    def open_file(self, *_):
        from napari_vlfe._reader import read_raw_lightfield

        try:
            [(data, kwargs, _)] = read_raw_lightfield(str(checked_path(self.raw_file, "raw light field", required=True)))
        except (ValueError, FileNotFoundError, OSError) as exc:
            notify(str(exc), error=True)
            self.status.value = f"error: {exc}"
            return None
        layer = self._viewer.add_image(data, **kwargs)
        self.raw_layer.reset_choices()
        self.raw_layer.value = layer
        return layer

    def prepare(self):
        from napari_vlfe.core.imaging.calibration import calibrate_lenslet_grid
        from napari_vlfe.core.imaging.lightfield import decode_lightfield
        from napari_vlfe.core.imaging.raw_io import correct_raw, read_raw_image
        from napari_vlfe.core.optics.setup_io import load_setup

        layer = self.raw_layer.value
        meta = layer.metadata.get(META, {}) if layer is not None else {}
        setup = self.layer_meta(layer, "setup", "light-field optics (open a raw frame with its metadata)")
        white, dark = meta.get("white"), meta.get("dark")
        white_path = checked_path(self.white_file, "white frame")
        dark_path = checked_path(self.dark_file, "dark frame")
        setup_path = checked_path(self.setup_file, "set-up")
        if white_path is not None:
            white = read_raw_image(white_path)
        if dark_path is not None:
            dark = read_raw_image(dark_path)
        if setup_path is not None:
            setup = load_setup(setup_path, device_shape_px=layer.data.shape)
        for name, frame in (("white", white), ("dark", dark)):
            if frame is not None and frame.shape != layer.data.shape:
                raise ValueError(f"the {name} frame is {frame.shape}; the raw frame is {layer.data.shape}")
        if white is None:
            raise ValueError(f"no white (radiometry) frame was found beside '{layer.name}'; it is needed to calibrate")
        raw = np.asarray(layer.data)
        side = setup.imaging
        n_directions = self.n_directions.value or None

        def job(progress):
            progress(0, 2, "calibrating the lenslet grid")
            grid = calibrate_lenslet_grid(white, side.lenslet_pitch_px, dark=dark)
            progress(1, 2, "decoding the 4D light field")
            lf = decode_lightfield(correct_raw(raw, dark, white), grid, side, n_directions)
            progress(2, 2, "decoded")
            return grid, lf

        def done(result):
            from napari_vlfe.core.imaging.lightfield import perspective_views

            grid, lf = result
            pixel_um = side.device.pixel_pitch_um / side.objective.magnification
            centres = grid.centres_xy().reshape(-1, 2)[:, ::-1] * pixel_um  # (y, x) in um
            self.add_or_update("lenslet centres", centres, "points", size=pixel_um * 2, face_color="cyan",
                               units=("um", "um"), metadata={META: {"lenslet_grid": grid}})
            d = lf.lenslet_spacing_um
            views = perspective_views(lf)
            self.add_or_update("perspective views", views, "image", scale=(1, 1, d, d),
                               axis_labels=("v", "u", "t", "s"), units=("pixel", "pixel", "um", "um"),
                               metadata={META: {"lightfield": lf, "lenslet_grid": grid, "setup": setup}})
            self.status.value = (f"pitch {grid.pitch_x_px:.3f} x {grid.pitch_y_px:.3f} px, rotation "
                                 f"{grid.rotation_deg:+.3f} deg, lenslet centroids within "
                                 f"{grid.centroid_max_px:.2f} px (99 %: {grid.centroid_p99_px:.2f} px)")

        return job, done


class ReconstructionWidget(StepWidget):
    """Focal stack (synthetic aperture) and Richardson-Lucy z-stack from a decoded light field."""

    run_label = "Refocus and deconvolve"
    busy_text = "reconstructing the z-stack"

    def __init__(self, viewer: "napari.viewer.Viewer"):
        super().__init__(viewer)
        from napari_vlfe.core.imaging.pipeline import DEFAULT_RL_ITERATIONS

        self.lightfield_layer = _LayerChoice(self, "lightfield", "light field")
        self.mode = ComboBox(label="mode", value="fast", choices=[
            ("fast: focal stack + 3D Richardson-Lucy (the paper)", "fast"),
            ("wave: light-field PSF by diffraction (Broxton 2013), sharper", "wave")])
        self.z_min = FloatSpinBox(label="first depth (um)", value=0.0, min=-10000, max=10000, step=0.5)
        self.z_max = FloatSpinBox(label="last depth (um)", value=0.0, min=-10000, max=10000, step=0.5)
        self.dz = FloatSpinBox(label="spacing (um, 0: S)", value=0.0, min=0.0, max=1000, step=0.1)
        self.supersample = SpinBox(label="pixels per lenslet", value=1, min=1, max=8)
        self.n_iter = SpinBox(label="Richardson-Lucy iterations", value=DEFAULT_RL_ITERATIONS, min=0, max=1000)
        self.defaults_button = PushButton(text="Defaults from the optics (S over F)")
        self.extend([self.lightfield_layer, self.mode, self.defaults_button, self.z_min, self.z_max, self.dz,
                     self.supersample, self.n_iter])
        self.finish_layout()
        # (fields as use_defaults rounded them, the exact default planes) of the light field last shown
        self._defaults = (None, None)
        self.mode.changed.connect(self.use_mode_defaults)
        self.defaults_button.changed.connect(self.use_defaults)
        self.lightfield_layer.changed.connect(self.use_defaults)
        viewer.layers.events.inserted.connect(self._layer_inserted)
        self._defaults_if_unset()  # a light field already in the viewer: its depths, not 0 / 0 / 0

    def _layer_inserted(self, *_):
        self.lightfield_layer.reset_choices()
        self._defaults_if_unset()

    def _defaults_if_unset(self):
        # the fields still at 0 / 0 / 0 ("the defaults") show the chosen light field's real ones, so an
        # edit of one field keeps the others' range
        if self.z_min.value == self.z_max.value == 0 and self.dz.value == 0:
            self.use_defaults()

    def use_mode_defaults(self, *_):
        """Each mode's own supersampling and iterations (docs/imaging_modes.md)."""
        from napari_vlfe.core.imaging.pipeline import (
            DEFAULT_RL_ITERATIONS,
            DEFAULT_SUPERSAMPLE,
            DEFAULT_WAVE_ITERATIONS,
        )

        mode = self.mode.value
        self.supersample.value = DEFAULT_SUPERSAMPLE[mode]
        self.n_iter.value = DEFAULT_RL_ITERATIONS if mode == "fast" else DEFAULT_WAVE_ITERATIONS

    def use_defaults(self, *_):
        layer = self.lightfield_layer.value
        if layer is None:
            return
        side = layer.metadata[META]["lightfield"].side
        depths = side.default_depths_um()
        self.z_min.value, self.z_max.value, self.dz.value = float(depths[0]), float(depths[-1]), float(
            side.depth_of_field_um())
        # the fields round to their decimals, which can drop the last plane: while they show these
        # defaults, the defaults themselves are used
        self._defaults = ((self.z_min.value, self.z_max.value, self.dz.value), depths)

    def depths(self) -> np.ndarray | None:
        if self.z_min.value == self.z_max.value == 0 and self.dz.value == 0:
            return None
        shown, exact = self._defaults
        if shown == (self.z_min.value, self.z_max.value, self.dz.value):
            return exact
        spacing = self.dz.value
        if spacing <= 0:
            raise ValueError("spacing must be positive (or all three depth fields 0 for the defaults)")
        if self.z_max.value < self.z_min.value:
            raise ValueError("the last depth must not be above the first")
        if self.z_max.value == self.z_min.value:
            # one plane: a 3D deconvolution of it means nothing, and it is what an edit of the spacing
            # alone used to give from 0 / 0 / 0
            raise ValueError("the first and last depth are equal (one plane): set a range of depths, or all three "
                             "fields 0 for the optics' defaults")
        n = int(np.floor((self.z_max.value - self.z_min.value) / spacing + 1e-9)) + 1
        return self.z_min.value + np.arange(n) * spacing

    def prepare(self):
        from napari_vlfe.core.imaging.deconvolution import focal_stack_psf, richardson_lucy
        from napari_vlfe.core.imaging.refocus import focal_stack

        lf = self.layer_meta(self.lightfield_layer.value, "lightfield", "a decoded light field")
        depths, supersample, n_iter, mode = self.depths(), self.supersample.value, self.n_iter.value, self.mode.value

        def job(progress):
            if mode == "wave":
                from napari_vlfe.core.imaging.refocus import check_depths
                from napari_vlfe.core.imaging.wave_deconvolution import wave_richardson_lucy
                from napari_vlfe.core.imaging.wave_psf import wave_lightfield_psf

                planes = check_depths(lf, depths, allow_outside_range=False)
                psf = wave_lightfield_psf(lf.side, lf.data.shape[0], planes, supersample, progress=progress)
                return None, wave_richardson_lucy(lf, psf, n_iter, progress=progress)
            stack = focal_stack(lf, depths, supersample=supersample, progress=progress)
            psf = focal_stack_psf(lf, stack.grid, supersample=supersample)
            return stack, richardson_lucy(stack, psf, n_iter, progress=progress)

        def done(result):
            stack, zstack = result
            for name, volume in (("focal stack", stack), ("z-stack", zstack)):
                if volume is not None:
                    self.add_or_update(name, volume.data, "image", **volume.grid.napari_kwargs(),
                                       metadata={META: {"grid": volume.grid, "volume": volume}})
            self.status.value = (f"z-stack {zstack.data.shape} ({mode} mode), {zstack.grid.spacing_um[0]:.2f} um planes, "
                                 f"{zstack.grid.spacing_um[1]:.3f} um voxels")

        return job, done
