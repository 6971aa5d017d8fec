"""Simulation: pick the optical effects for the current scene, run, show illumination and re-recording."""

from typing import TYPE_CHECKING

import numpy as np
from magicgui.widgets import CheckBox, FloatSpinBox, Label

from napari_vlfe.core.metrics import format_contrast
from napari_vlfe.widgets._common import META, StepWidget
from napari_vlfe.widgets._imaging import _LayerChoice

if TYPE_CHECKING:
    import napari


class SimulationWidget(StepWidget):
    """Simulate what a mask does in the labelled sample, with only the effects ticked."""

    run_label = "Simulate"
    busy_text = "simulating the excitation"

    def __init__(self, viewer: "napari.viewer.Viewer"):
        super().__init__(viewer)
        self.labels_layer = _LayerChoice(self, "classes", "E/N/O labels", kinds=("Labels",))
        self.mask_layer = _LayerChoice(self, "mask", "mask")
        self.transmission = FloatSpinBox(label="object transmission", value=0.9, min=0.0, max=1.0, step=0.05)
        self.attenuation = CheckBox(label="attenuation (transmission < 1 along rays)", value=False)
        self.diffraction = CheckBox(label="diffraction (pixel beams)", value=True)
        self.wave_optics = CheckBox(label="wave optics (slow; replaces rays, attenuation, diffraction)", value=False)
        self.scattering = CheckBox(label="scattering", value=False)
        self.extinction = FloatSpinBox(label="  extinction (1/um)", value=0.01, min=0.0, max=10.0, step=0.005)
        self.blur = FloatSpinBox(label="  scattering blur (um/um)", value=0.1, min=0.0, max=10.0, step=0.05)
        self.rerecord = CheckBox(label="re-record the light field", value=True)
        self.camera_noise = CheckBox(label="camera noise", value=False)
        self.metrics = Label(value="")
        self.extend([self.labels_layer, self.mask_layer, self.transmission, self.attenuation, self.diffraction,
                     self.wave_optics, self.scattering, self.extinction, self.blur, self.rerecord, self.camera_noise])
        self.finish_layout()
        self.append(self.metrics)
        for combo in (self.labels_layer, self.mask_layer):
            viewer.layers.events.inserted.connect(lambda e, c=combo: c.reset_choices())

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
        grid = self.layer_meta(labels_layer, "grid", "a volume grid")
        mask = self.layer_meta(mask_layer, "mask", "an illumination mask")
        rays = mask_layer.metadata[META]["rays"]
        labels = np.asarray(labels_layer.data)
        imaging = paper_60x_setup().imaging
        for layer in self._viewer.layers:
            setup = layer.metadata.get(META, {}).get("setup")
            if setup is not None:
                imaging = setup.imaging
                break
        # the labels drawn in napari are the scene's objects, one transmission for E and N voxels
        scene = Scene(grid, [], imaging, rays.side, np.asarray(mask), self.effects(), name="current scene",
                      labels=labels, label_transmission=self.transmission.value)
        rerecord = self.rerecord.value

        def job(progress):
            return simulate(scene, rerecord=rerecord, progress=progress)

        def done(result: SimulationResult):
            self.add_or_update("simulated illumination", result.illumination, "image", **grid.napari_kwargs(),
                               colormap="inferno", metadata={META: {"grid": grid, "illumination": True}})
            if result.raw is not None:
                pixel_um = imaging.device.pixel_pitch_um / imaging.objective.magnification
                self.add_or_update("re-recorded light field", result.raw, "image", scale=(pixel_um, pixel_um),
                                   units=("um", "um"), colormap="gray")
            m = result.metrics
            contrast = format_contrast(m["contrast"])
            costs = ", ".join(f"{k} {v:.3f} s" for k, v in result.timings_s.items())
            self.metrics.value = f"contrast E/N {contrast}; {costs}"

        return job, done
