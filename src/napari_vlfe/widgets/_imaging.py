"""Light-field import and calibration; focal stack and deconvolution."""

from typing import TYPE_CHECKING

import numpy as np
from magicgui.types import FileDialogMode
from magicgui.widgets import CheckBox, ComboBox, FileEdit, FloatSpinBox, Label, PushButton, SpinBox

from napari_vlfe._layers import contrast_range, raw_affine_kwargs
from napari_vlfe.widgets._common import (
    META,
    LayerChoice,
    StepWidget,
    carries,
    checked_path,
    describe,
    notify,
    open_4d_window,
    show_layer,
    source_name,
)

if TYPE_CHECKING:
    import napari


def _is_2d_image(layer) -> bool:
    return layer.__class__.__name__ == "Image" and layer.ndim == 2 and not layer.rgb


def _is_raw_frame(layer) -> bool:
    return _is_2d_image(layer) and layer.metadata.get(META, {}).get("kind") == "raw light field"


class CalibrationWidget(StepWidget):
    """Open a raw light field with its white and dark frames, fit the lenslet grid, decode to 4D."""

    run_label = "Calibrate and decode"
    busy_text = "calibrating the lenslet grid"

    def __init__(self, viewer: "napari.viewer.Viewer"):
        super().__init__(viewer)
        #: the Set-up tab's set-up, for a frame that carries none (:meth:`use_default_setup`)
        self._default_setup = None
        self.raw_file = describe(FileEdit(label="raw frame", filter="*.tif *.tiff *.png", mode="r"),
                                 "A raw light-field frame (TIFF or PNG); its set-up (setup.json, napari-LF's "
                                 "metadata.txt or an .lfc) and white/dark frames are found beside it.")
        self.open_button = describe(PushButton(text="Open with its metadata"),
                                    "Open the raw frame above as a layer in sample um, with what is beside it.")
        self.raw_layer = LayerChoice(self, "raw layer", _is_2d_image, _is_raw_frame,
                                     tooltip="The raw frame to calibrate: any 2D image layer (a frame napari opened "
                                             "itself uses the set-up of the Set-up tab).")
        self.white_file = describe(FileEdit(label="white frame", filter="*.tif *.tiff *.png", mode="r"),
                                   "Optional: the white (radiometry) frame; empty: the one found beside the raw frame.")
        self.dark_file = describe(FileEdit(label="dark frame", filter="*.tif *.tiff *.png", mode="r"),
                                  "Optional: the dark frame, subtracted before calibrating and decoding.")
        self.setup_file = describe(FileEdit(label="set-up file", filter="*.json *.txt", mode="r"),
                                   "Optional: a set-up (setup.json or metadata.txt) that replaces the frame's own.")
        self.grid_file = describe(FileEdit(label="saved lenslet grid", filter="*.json", mode=FileDialogMode.EXISTING_FILE),
                                  "Optional: a lenslet grid saved before (napari-vlfe calibrate, or a reconstruction's "
                                  "lenslet_grid.json) for this set-up: no calibration, and the white frame becomes "
                                  "optional (without one, no flat-field correction).")
        self.optics = Label(value="")
        self.optics.native.setWordWrap(True)
        self.optics.tooltip = "The optics the calibration uses (edit them in the Set-up tab)."
        self.n_directions = describe(SpinBox(label="directions (0: auto)", value=0, min=0, max=64),
                                     "Directions per lenslet and axis decoded (0: the lenslet pitch in pixels).",
                                     "pixels")
        self.views_button = describe(PushButton(text="Views in a new window", enabled=False),
                                     "Open the decoded 4D light field's views L[v, u] in their own viewer, on the "
                                     "centre view.")
        self.extend([self.raw_file, self.open_button, self.raw_layer, self.white_file, self.dark_file,
                     self.setup_file, self.grid_file, self.optics, self.n_directions])
        self.finish_layout()
        self.append(self.views_button)
        self.views_window = None
        self.open_button.changed.connect(self.open_file)
        self.raw_layer.changed.connect(self.show_optics)
        self.views_button.changed.connect(self.open_views)
        self.show_optics()

    def chosen_setup(self):
        """The set-up of the chosen frame, else the Set-up tab's, else None."""
        layer = self.raw_layer.value
        setup = None if layer is None else layer.metadata.get(META, {}).get("setup")
        return self._default_setup if setup is None else setup

    def use_default_setup(self, setup) -> None:
        """The set-up for a frame that carries none (the workspace connects the Set-up tab's)."""
        self._default_setup = setup

    def show_optics(self, *_):
        """One line of the optics the layer's metadata (or the Set-up tab) gives."""
        layer = self.raw_layer.value
        setup = self.chosen_setup()
        self.views_button.enabled = layer is not None and "lightfield" in layer.metadata.get(META, {})
        if layer is None or setup is None:
            self.optics.value = "" if layer is None else "no set-up: load one in the Set-up tab"
            return
        side = setup.imaging
        o = side.objective
        self.optics.value = (f"{o.magnification:g}x/{o.numerical_aperture:g} NA, n = {o.immersion_index:g}, "
                             f"lenslets {side.microlens_array.pitch_um:g} um, pixels {side.device.pixel_pitch_um:g} um, "
                             f"{side.wavelength_nm:g} nm (edit in the Set-up tab)")

    def open_file(self, *_):
        from napari_vlfe._reader import read_raw_lightfield

        try:
            [(data, kwargs, _)] = read_raw_lightfield(str(checked_path(self.raw_file, "raw frame", required=True)))
        except (ValueError, FileNotFoundError, OSError) as exc:
            notify(str(exc), error=True)
            self.status.value = f"error: {exc}"
            return None
        layer = self._viewer.add_image(data, **kwargs)
        show_layer(self._viewer, layer)
        self.raw_layer.value = layer
        return layer

    def open_views(self, *_):
        """The perspective views L[v, u, t, s] in a viewer of their own, opened on the centre view."""
        from napari_vlfe.core.imaging.lightfield import perspective_views

        layer = self.raw_layer.value
        lightfield = self.layer_meta(layer, "lightfield", "a decoded light field")
        views = perspective_views(lightfield)
        self.views_window = open_4d_window(views, lightfield.lenslet_spacing_um, f"perspective views of {layer.name}",
                                           "perspective views", contrast_range(views))
        return self.views_window

    def prepare(self):
        from napari_vlfe.core.imaging.calibration import calibrate_lenslet_grid
        from napari_vlfe.core.imaging.lightfield import decode_lightfield
        from napari_vlfe.core.imaging.raw_io import correct_raw, read_raw_image
        from napari_vlfe.core.optics.setup_io import load_setup

        layer = self.raw_layer.value
        if layer is None:
            raise ValueError("choose a layer with a raw light-field frame (or open one)")
        meta = layer.metadata.get(META, {})
        setup = self.chosen_setup()
        white, dark = meta.get("white"), meta.get("dark")
        white_path = checked_path(self.white_file, "white frame")
        dark_path = checked_path(self.dark_file, "dark frame")
        setup_path = checked_path(self.setup_file, "set-up file")
        if white_path is not None:
            white = read_raw_image(white_path)
        if dark_path is not None:
            dark = read_raw_image(dark_path)
        if setup_path is not None:
            setup = load_setup(setup_path, device_shape_px=layer.data.shape)
        if setup is None:
            raise ValueError(f"layer '{layer.name}' carries no light-field optics: load a set-up in the Set-up tab "
                             "or choose a set-up file")
        for name, frame in (("white", white), ("dark", dark)):
            if frame is not None and frame.shape != layer.data.shape:
                raise ValueError(f"the {name} frame is {frame.shape}; the raw frame is {layer.data.shape}")
        grid_path = checked_path(self.grid_file, "saved lenslet grid")
        saved = None
        if grid_path is not None:
            from napari_vlfe.core.imaging.calibration import check_saved_grid, load_lenslet_grid

            saved = check_saved_grid(load_lenslet_grid(grid_path), layer.data.shape, setup.imaging.lenslet_pitch_px,
                                     grid_path.name)
        saved_name = None if grid_path is None else grid_path.name
        if white is None and saved is None and meta.get("lenslet_grid") is not None:
            # a frame already calibrated (a reopened session keeps its grid, not its white frame)
            saved, saved_name = meta["lenslet_grid"], "the frame's own lenslet grid"
        if white is None and saved is None:
            raise ValueError(f"no white (radiometry) frame was found beside '{layer.name}'; it is needed to calibrate "
                             "(or choose a saved lenslet grid)")
        raw = np.asarray(layer.data)
        side = setup.imaging
        n_directions = self.n_directions.value or None

        def job(progress):
            progress(0, 2, "calibrating the lenslet grid" if saved is None else "the saved lenslet grid")
            grid = saved if saved is not None else calibrate_lenslet_grid(white, side.lenslet_pitch_px, dark=dark)
            progress(1, 2, "decoding the 4D light field")
            lf = decode_lightfield(correct_raw(raw, dark, white), grid, side, n_directions)
            progress(2, 2, "decoded")
            placement = raw_affine_kwargs(grid, lf.lenslet_spacing_um)
            centres_px = grid.centres_xy().reshape(-1, 2)[:, ::-1]  # (row, column)
            affine = placement["affine"]
            centres_um = centres_px @ affine[:2, :2].T + affine[:2, 2]
            return grid, lf, placement, centres_um

        def done(result):
            grid, lf, placement, centres_um = result
            source = source_name(layer)
            # the raw frame moves under its z-stack: the lenslets' own map replaces the centred guess
            layer.affine = placement["affine"]
            layer.scale, layer.translate = placement["scale"], placement["translate"]
            layer.metadata = {**layer.metadata, META: {**meta, "setup": setup, "lightfield": lf, "lenslet_grid": grid,
                                                       "source": source, "kind": "raw light field"}}
            d = lf.lenslet_spacing_um
            self.add_or_update(f"lenslet centres [{source}]", centres_um, "points", size=d / 6, face_color="cyan",
                               border_width=0, units=("um", "um"), axis_labels=("y", "x"),
                               metadata={META: {"lenslet_grid": grid, "source": source}})
            self._viewer.layers.selection.active = layer
            self.show_optics()
            self.status.value = ((f"saved grid {saved_name}: " if saved is not None else "")
                                 + f"pitch {grid.pitch_x_px:.3f} x {grid.pitch_y_px:.3f} px, rotation "
                                 f"{grid.rotation_deg:+.3f} deg, lenslet centroids within "
                                 f"{grid.centroid_max_px:.2f} px (99 %: {grid.centroid_p99_px:.2f} px); "
                                 f"light field {lf.data.shape[0]} x {lf.data.shape[1]} directions, "
                                 f"{lf.data.shape[2]} x {lf.data.shape[3]} lenslets")

        return job, done


class ReconstructionWidget(StepWidget):
    """Focal stack (synthetic aperture) and Richardson-Lucy z-stack from a decoded light field."""

    run_label = "Refocus and deconvolve"
    busy_text = "reconstructing the z-stack"

    def __init__(self, viewer: "napari.viewer.Viewer"):
        super().__init__(viewer)
        from napari_vlfe.core.imaging.pipeline import DEFAULT_MODE, default_iterations

        self.lightfield_layer = LayerChoice(self, "light field", carries("lightfield"),
                                            tooltip="A raw frame decoded in step 1 (its 4D light field).")
        self.mode = describe(ComboBox(label="mode", value=DEFAULT_MODE, choices=[
            ("rays: light-field RL, separates depths", "rays"), ("fast: focal stack + 3D RL, preview", "fast"),
            ("wave: diffraction PSF, sharpest", "wave")]),
            "rays (default): the light field deconvolved with the ray model, which puts each structure in its "
            "plane; fast: the synthetic-aperture focal stack deconvolved by 3D Richardson-Lucy (the paper), a quick "
            "preview that shows nearly the same picture on every plane of a thick sample; wave: the light-field PSF "
            "by scalar diffraction (Broxton 2013), sharpest and slowest (docs/imaging_modes.md).")
        self.z_min = describe(FloatSpinBox(label="first depth", value=0.0, min=-10000, max=10000, step=0.5),
                              "Depth of the first plane from the focal plane (+z into the sample).", "um")
        self.z_max = describe(FloatSpinBox(label="last depth", value=0.0, min=-10000, max=10000, step=0.5),
                              "Depth of the last plane.", "um")
        self.dz = describe(FloatSpinBox(label="spacing", value=0.0, min=0.0, max=1000, step=0.1),
                           "Distance between planes (the optics' default: the depth of field S).", "um")
        self.supersample = describe(SpinBox(label="voxels per lenslet", value=1, min=1, max=8),
                                    "Lateral voxels per lenslet and axis (wave mode resolves finer than a lenslet).")
        self.n_iter = describe(SpinBox(label="RL iterations", value=default_iterations(DEFAULT_MODE), min=0, max=1000),
                               "Richardson-Lucy iterations (0: the focal stack alone).")
        self.defaults_button = describe(PushButton(text="Depths from the optics"),
                                        "Planes spaced by the depth of field S over the focusable range F.")
        self.show_focal_stack = describe(CheckBox(label="show the focal stack", value=False),
                                         "Add the focal stack (the deconvolution's input) as a layer too.")
        self.extend([self.lightfield_layer, self.mode, self.defaults_button, self.z_min, self.z_max, self.dz,
                     self.supersample, self.n_iter, self.show_focal_stack])
        self.finish_layout()
        # (fields as use_defaults rounded them, the exact default planes) of the light field last shown
        self._defaults = (None, None)
        self.mode.changed.connect(self.use_mode_defaults)
        self.defaults_button.changed.connect(self.use_defaults)
        self.lightfield_layer.changed.connect(self.use_defaults)
        viewer.layers.events.inserted.connect(self._layer_inserted)
        self._defaults_if_unset()  # a light field already in the viewer: its depths, not 0 / 0 / 0

    def _layer_inserted(self, *_):
        self._defaults_if_unset()

    def light_field_ready(self):
        """A light field was decoded on a layer already in the list: offer it, as the new default."""
        self.lightfield_layer.reset_choices()
        for layer in reversed(list(self._viewer.layers)):
            if "lightfield" in layer.metadata.get(META, {}):
                self.lightfield_layer.follow(layer)
                break
        self._defaults_if_unset()

    def _defaults_if_unset(self):
        # the fields still at 0 / 0 / 0 ("the defaults") show the chosen light field's real ones, so an
        # edit of one field keeps the others' range
        if self.z_min.value == self.z_max.value == 0 and self.dz.value == 0:
            self.use_defaults()

    def use_mode_defaults(self, *_):
        """Each mode's own supersampling and iterations (docs/imaging_modes.md)."""
        from napari_vlfe.core.imaging.pipeline import DEFAULT_SUPERSAMPLE, default_iterations

        mode = self.mode.value
        self.supersample.value = DEFAULT_SUPERSAMPLE[mode]
        self.n_iter.value = default_iterations(mode)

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

        source_layer = self.lightfield_layer.value
        lf = self.layer_meta(source_layer, "lightfield", "a decoded light field")
        source = source_name(source_layer)
        depths, supersample, n_iter, mode = self.depths(), self.supersample.value, self.n_iter.value, self.mode.value
        show_stack = self.show_focal_stack.value
        if mode == "rays" and supersample != 1:
            raise ValueError("the rays mode deconvolves on the lenslet grid: set voxels per lenslet to 1 (or choose "
                             "the wave mode for finer voxels)")

        def job(progress):
            if mode == "wave":
                from napari_vlfe.core.imaging.refocus import check_depths
                from napari_vlfe.core.imaging.wave_deconvolution import wave_deconvolve
                from napari_vlfe.core.imaging.wave_psf import wave_lightfield_psf

                planes = check_depths(lf, depths, allow_outside_range=False)
                psf = wave_lightfield_psf(lf.side, lf.data.shape[0], planes, supersample, progress=progress)
                # a large frame runs in tiles, within the wave mode's memory budget
                stack, zstack = None, wave_deconvolve(lf, psf, n_iter, progress=progress)
            elif mode == "rays":
                from napari_vlfe.core.imaging.ray_deconvolution import ray_richardson_lucy

                stack = focal_stack(lf, depths, supersample=1, progress=progress)
                zstack = ray_richardson_lucy(lf, stack.grid.z_um, n_iter, allow_outside_range=True, progress=progress)
            else:
                stack = focal_stack(lf, depths, supersample=supersample, progress=progress)
                psf = focal_stack_psf(lf, stack.grid, supersample=supersample, progress=progress)
                zstack = richardson_lucy(stack, psf, n_iter, progress=progress)
            # contrast limits here, in the worker: napari would scan the volumes on the main thread
            return [(kind, volume, contrast_range(volume.data)) for kind, volume in
                    (("focal stack", stack if show_stack else None), ("z-stack", zstack)) if volume is not None]

        def done(result):
            for kind, volume, limits in result:
                self.add_or_update(f"{kind} [{source}]", volume.data, "image", **volume.grid.napari_kwargs(),
                                   contrast_limits=limits,
                                   metadata={META: {"grid": volume.grid, "volume": volume, "kind": kind,
                                                    "source": source}})
            zstack = result[-1][1]
            self.status.value = (f"z-stack {zstack.data.shape} ({mode} mode), {zstack.grid.spacing_um[0]:.2f} um planes, "
                                 f"{zstack.grid.spacing_um[1]:.3f} um voxels")

        return job, done
