"""Mask computation: S1/S2/S3 ray casts or SART/FISTA on v = B r, with metrics and accuracy-time plot."""

import time
from typing import TYPE_CHECKING

import numpy as np
from magicgui.widgets import ComboBox, FileEdit, FloatSpinBox, Label, SpinBox

from napari_vlfe.core.metrics import format_contrast
from napari_vlfe.widgets._common import META, StepWidget, checked_path
from napari_vlfe.widgets._imaging import _LayerChoice

if TYPE_CHECKING:
    import napari

STRATEGY_CHOICES = ["S1", "S2", "S3", "SART", "FISTA"]


def _illumination_side(viewer, setup_file):
    """The illumination side: from a set-up file, else from a layer's set-up, else the paper's 60x path."""
    from napari_vlfe.core.optics.presets import paper_60x_setup
    from napari_vlfe.core.optics.setup_io import load_setup

    if setup_file:
        setup = load_setup(setup_file)
        if setup.illumination is None:
            raise ValueError(f"{setup_file} has no illumination side")
        return setup.illumination
    for layer in viewer.layers:
        setup = layer.metadata.get(META, {}).get("setup")
        if setup is not None and setup.illumination is not None:
            return setup.illumination
    return paper_60x_setup().illumination


class MaskWidget(StepWidget):
    """Compute the illumination light field for the E/N/O labels and show what it puts where."""

    run_label = "Compute mask"
    busy_text = "computing the illumination mask"

    def __init__(self, viewer: "napari.viewer.Viewer"):
        super().__init__(viewer)
        self.labels_layer = _LayerChoice(self, "classes", "E/N/O labels", kinds=("Labels",))
        self.setup_file = FileEdit(label="illumination set-up (optional)", filter="*.json", mode="r")
        self.strategy = ComboBox(label="strategy", choices=STRATEGY_CHOICES, value="S2")
        self.alpha = FloatSpinBox(label="transmission alpha", value=0.9, min=0.0, max=1.0, step=0.05)
        self.n_iter = SpinBox(label="iterations (SART / FISTA)", value=50, min=1, max=5000)
        self.metrics = Label(value="")
        self.extend([self.labels_layer, self.setup_file, self.strategy, self.alpha, self.n_iter])
        self.finish_layout()
        self.append(self.metrics)
        self._canvas = None
        viewer.layers.events.inserted.connect(lambda e: self.labels_layer.reset_choices())

    def prepare(self):
        from napari_vlfe.core.illumination.metrics import mask_metrics
        from napari_vlfe.core.illumination.raycast import LABEL_E, STRATEGIES, raycast_mask, raycast_masks
        from napari_vlfe.core.illumination.solvers import projected_fista, sart
        from napari_vlfe.core.illumination.transport import transport_matrix
        from napari_vlfe.core.optics.rays import RayBundle

        layer = self.labels_layer.value
        grid = self.layer_meta(layer, "grid", "a volume grid")
        labels = np.asarray(layer.data)
        if not np.any(labels == LABEL_E):
            # every mask would be dark and its contrast meaningless: say so before computing
            raise ValueError(f"'{layer.name}' has no E (excite) voxels: assign E to the targets first (step 3)")
        setup_path = checked_path(self.setup_file, "illumination set-up")
        setup_file = None if setup_path is None else str(setup_path)
        side = _illumination_side(self._viewer, setup_file)
        strategy, alpha, n_iter = self.strategy.value, self.alpha.value, self.n_iter.value

        def job(progress):
            rays = RayBundle.from_side(side)
            masks = raycast_masks(labels, grid, rays, progress=progress)
            cast_time = {}
            for name in STRATEGIES:  # each strategy timed alone, as the plot compares them one by one
                start = time.perf_counter()
                raycast_mask(labels, grid, rays, name)
                cast_time[name] = time.perf_counter() - start
            start = time.perf_counter()
            B = transport_matrix(labels, grid, rays, alpha, progress=progress)
            b_time = time.perf_counter() - start
            curve = [(name, cast_time[name], mask_metrics(B, masks[name], masks["S1"])) for name in STRATEGIES]
            for k in (1, 10, 50):
                start = time.perf_counter()
                r = sart(B, n_iter=k, progress=progress).r
                curve.append((f"SART {k}", b_time + time.perf_counter() - start, mask_metrics(B, r, masks["S1"])))
            if strategy in masks:
                mask = masks[strategy]
            elif strategy == "SART":
                mask = sart(B, n_iter=n_iter, progress=progress).r.reshape(rays.shape).astype(np.float32)
            else:
                mask = projected_fista(B, n_iter=n_iter, progress=progress).r.reshape(rays.shape).astype(np.float32)
            metrics = mask_metrics(B, mask, masks["S1"])
            illumination = np.zeros(grid.shape, np.float32)
            illumination.ravel()[B.voxel_index] = B.matrix @ mask.ravel().astype(np.float64)
            return rays, mask, metrics, illumination, curve

        def done(result):
            rays, mask, metrics, illumination, curve = result
            d = rays.lenslet_spacing_um
            self.add_or_update(f"mask {strategy}", mask, "image", scale=(1, 1, d, d), colormap="gray",
                               axis_labels=("v", "u", "t", "s"), units=("pixel", "pixel", "um", "um"),
                               metadata={META: {"mask": mask, "rays": rays, "strategy": strategy}})
            self.add_or_update(f"illumination {strategy}", illumination, "image", **grid.napari_kwargs(),
                               colormap="inferno", blending="additive",
                               metadata={META: {"grid": grid, "illumination": True}})
            contrast = format_contrast(metrics.contrast)
            self.metrics.value = (f"{strategy}: contrast E/N {contrast}, E coverage vs S1 {metrics.coverage_vs_s1:.3f}, "
                                  f"residual {metrics.residual:.3g}, rays lit {100 * metrics.fraction_lit:.2f} %")
            self._plot(curve)

        return job, done

    def _plot(self, curve):
        from matplotlib.backends.backend_qtagg import FigureCanvasQTAgg
        from matplotlib.figure import Figure

        if self._canvas is None:
            self._canvas = FigureCanvasQTAgg(Figure(figsize=(3.5, 2.4)))
            self.native.layout().addWidget(self._canvas)
        figure = self._canvas.figure
        figure.clear()
        ax = figure.add_subplot(111)
        for name, seconds, m in curve:
            value = min(m.contrast, 1e4)
            ax.plot(max(seconds, 1e-5), value, "o")
            ax.annotate(name, (max(seconds, 1e-5), value), fontsize=6, xytext=(2, 2), textcoords="offset points")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("time (s)", fontsize=7)
        ax.set_ylabel("contrast E/N", fontsize=7)
        ax.tick_params(labelsize=6)
        figure.tight_layout()
        self._canvas.draw_idle()
