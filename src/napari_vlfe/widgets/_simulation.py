"""Simulation: pick the optical effects for the current scene, run, show illumination and re-recording."""

from typing import TYPE_CHECKING

import numpy as np
from magicgui.widgets import CheckBox, FloatSpinBox, Label

from napari_vlfe._layers import centred_2d, contrast_range, pixel_size_um, raw_affine_kwargs
from napari_vlfe.core.metrics import format_contrast
from napari_vlfe.widgets._common import META, LayerChoice, StepWidget, carries, describe, layer_grid, source_name
from napari_vlfe.widgets._masks import _is_classes, check_class_values, is_class_labels

if TYPE_CHECKING:
    import napari


class SimulationWidget(StepWidget):
    """Simulate what a mask does in the labelled sample, with only the effects ticked."""

    run_label = "Simulate"
    busy_text = "simulating the excitation"

    def __init__(self, viewer: "napari.viewer.Viewer"):
        super().__init__(viewer)
        self.labels_layer = LayerChoice(self, "E/N/O labels", is_class_labels, _is_classes,
                                        tooltip="The labelled sample: E and N voxels are the scene's objects.")
        self.mask_layer = LayerChoice(self, "mask", carries("mask"),
                                      tooltip="A mask of step 4 (its DMD image layer carries the 4D mask).")
        self.transmission = describe(FloatSpinBox(label="object transmission", value=0.9, min=0.0, max=1.0, step=0.05),
                                     "Fraction of light an E or N voxel lets through.")
        self.attenuation = describe(CheckBox(label="attenuation", value=False),
                                    "Rays lose light in the objects they cross (transmission < 1).")
        self.diffraction = describe(CheckBox(label="diffraction", value=True),
                                    "Each DMD pixel's beam spreads by diffraction instead of being a thin ray.")
        self.wave_optics = describe(CheckBox(label="wave optics (slow)", value=False),
                                    "The scalar wave model; replaces rays, attenuation and diffraction.")
        self.scattering = describe(CheckBox(label="scattering", value=False),
                                   "Light scattered out of the rays and blurred with depth.")
        self.extinction = describe(FloatSpinBox(label="  extinction", value=0.01, min=0.0, max=10.0, step=0.005),
                                   "Scattering extinction coefficient.", "1/um")
        self.blur = describe(FloatSpinBox(label="  scattering blur", value=0.1, min=0.0, max=10.0, step=0.05),
                             "Lateral blur width gained per um of depth.", "um/um")
        self.rerecord = describe(CheckBox(label="re-record", value=True),
                                 "Also simulate the camera's raw frame of the excited fluorescence.")
        self.camera_noise = describe(CheckBox(label="camera noise", value=False),
                                     "Shot and read noise on the re-recorded frame.")
        self.metrics = Label(value="")
        self.metrics.native.setWordWrap(True)
        self.metrics.tooltip = "Contrast E/N of the simulated excitation and the time of each effect."
        self.extend([self.labels_layer, self.mask_layer, self.transmission, self.attenuation, self.diffraction,
                     self.wave_optics, self.scattering, self.extinction, self.blur, self.rerecord, self.camera_noise])
        self.finish_layout()
        self.append(self.metrics)

    def effects(self) -> list:
        from napari_vlfe.core.simulation.scene import Effect

        chosen = []
        if self.wave_optics.value:
            chosen.append(Effect("wave_optics"))  # the scalar wave model replaces the ray model's effects
        else:
            if self.attenuation.value:
                chosen.append(Effect("attenuation"))
            if self.diffraction.value:
                chosen.append(Effect("diffraction"))
        if self.scattering.value:
            chosen.append(Effect("scattering", {"extinction_per_um": self.extinction.value,
                                                "blur_um_per_um": self.blur.value}))
        if self.camera_noise.value:
            chosen.append(Effect("camera_noise"))
        return chosen

    def prepare(self):
        from napari_vlfe.core.optics.presets import paper_60x_setup
        from napari_vlfe.core.simulation.engine import SimulationResult, simulate
        from napari_vlfe.core.simulation.scene import Scene

        labels_layer, mask_layer = self.labels_layer.value, self.mask_layer.value
        if labels_layer is None:
            raise ValueError("choose a layer with E/N/O labels")
        grid = layer_grid(labels_layer)
        mask = self.layer_meta(mask_layer, "mask", "an illumination mask")
        rays = mask_layer.metadata[META]["rays"]
        labels = np.asarray(labels_layer.data)
        check_class_values(labels, labels_layer.name)
        source = source_name(labels_layer)
        imaging, raw = paper_60x_setup().imaging, None
        for layer in self._viewer.layers:  # the raw frame of the labels' source: its optics and its map
            meta = layer.metadata.get(META, {})
            if meta.get("setup") is not None and (raw is None or meta.get("source") == source):
                imaging, raw = meta["setup"].imaging, layer
        # the labels drawn in napari are the scene's objects, one transmission for E and N voxels
        scene = Scene(grid, [], imaging, rays.side, np.asarray(mask), self.effects(), name="current scene",
                      labels=labels, label_transmission=self.transmission.value)
        rerecord = self.rerecord.value

        lenslet_grid = None if raw is None else raw.metadata[META].get("lenslet_grid")

        def job(progress):
            result = simulate(scene, rerecord=rerecord, progress=progress)
            limits = [contrast_range(result.illumination), None if result.raw is None else contrast_range(result.raw)]
            return result, limits

        def done(outcome):
            result, limits = outcome
            result: SimulationResult
            self.add_or_update(f"simulated illumination [{source}]", result.illumination, "image",
                               **grid.napari_kwargs(), colormap="inferno", contrast_limits=limits[0],
                               metadata={META: {"grid": grid, "illumination": True, "source": source}})
            if result.raw is not None:
                # the re-recorded frame lies where its raw frame lies: the lenslets' map when calibrated
                same = lenslet_grid is not None and tuple(lenslet_grid.image_shape) == tuple(result.raw.shape)
                placement = (raw_affine_kwargs(lenslet_grid, imaging.lateral_sample_spacing_um) if same
                             else centred_2d(result.raw.shape, pixel_size_um(imaging)))
                self.add_or_update(f"re-recorded light field [{source}]", result.raw, "image", **placement,
                                   units=("um", "um"), axis_labels=("y", "x"), colormap="gray",
                                   contrast_limits=limits[1], metadata={META: {"source": source}})
            m = result.metrics
            contrast = format_contrast(m.contrast)
            costs = ", ".join(f"{k} {v:.3f} s" for k, v in result.timings_s.items())
            self.metrics.value = f"contrast E/N {contrast}; {costs}"

        return job, done
