"""Mask computation: S1/S2/S3 ray casts or SART/FISTA on v = B r, with metrics and accuracy-time plot."""

from typing import TYPE_CHECKING, Any

import numpy as np
from magicgui.widgets import CheckBox, ComboBox, FileEdit, FloatSpinBox, Label, PushButton, SpinBox

from napari_vlfe._layers import contrast_range, mask_layer
from napari_vlfe.core.illumination.masks import MASK_STRATEGIES
from napari_vlfe.core.labels import LABEL_E, LABEL_N, LABEL_O
from napari_vlfe.core.metrics import format_contrast
from napari_vlfe.widgets._common import (
    META,
    LayerChoice,
    StepWidget,
    _let_the_window_breathe,
    checked_path,
    describe,
    layer_grid,
    open_4d_window,
    source_name,
)

if TYPE_CHECKING:
    import napari

STRATEGY_CHOICES = list(MASK_STRATEGIES)
DOSE_CLASSES = {1: "E", 2: "N"}  # rows of the labels layer's features table that hold dose and budget


def is_class_labels(layer) -> bool:
    """A 3D Labels layer on a grid (napari-vlfe's E/N/O layer, or a user's own with 1 = E, 2 = N)."""
    return layer.__class__.__name__ == "Labels" and layer.ndim == 3 and layer_grid(layer) is not None


def _is_classes(layer) -> bool:
    return is_class_labels(layer) and bool(layer.metadata.get(META, {}).get("classes"))


def check_class_values(labels, name: str) -> None:
    """E/N/O labels hold 0 (O), 1 (E) and 2 (N) only: instance labels (objects) are for step 3."""
    values = np.unique(labels)
    extra = np.setdiff1d(values, [LABEL_O, LABEL_E, LABEL_N])
    if extra.size:
        raise ValueError(f"'{name}' holds values {extra[:5].tolist()} besides 0 (O), 1 (E), 2 (N): it looks like "
                         "objects; assign them E or N in step 3 first")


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
        self.labels_layer = LayerChoice(self, "E/N/O labels", is_class_labels, _is_classes,
                                        tooltip="The targets: a 3D Labels layer with 1 = E (excite), 2 = N (keep "
                                                "dark), 0 = O (ignore); step 3's, or painted with any tool.")
        self.setup_file = describe(FileEdit(label="illumination set-up", filter="*.json", mode="r"),
                                   "Optional: a set-up file whose illumination side (DMD, MLA2, objective) is used; "
                                   "else the frame's set-up, else the paper's 60x path.")
        self.strategy = describe(ComboBox(label="strategy", choices=STRATEGY_CHOICES, value="S2"),
                                 "S1: every ray through E; S2: and through no N; S3: rays through N dimmed by the "
                                 "transmission; SART / FISTA: least squares on v = B r; dose: every E voxel at least "
                                 "its dose, every N voxel within its budget (a linear programme in B).")
        self.alpha = describe(FloatSpinBox(label="transmission alpha", value=0.9, min=0.0, max=1.0, step=0.05),
                              "Fraction of light a labelled voxel lets through (Eq. 3).")
        self.n_iter = describe(SpinBox(label="iterations", value=50, min=1, max=5000),
                               "SART or FISTA iterations.")
        self.objective = describe(ComboBox(label="dose objective", choices=["light", "weakest"], value="light"),
                                  "dose: 'light' meets every dose with the least total light; 'weakest' gives the "
                                  "weakest E voxel as much as the N budgets allow.")
        self.dose = describe(FloatSpinBox(label="dose at E", value=0.1, min=0.0, max=10.0, step=0.01),
                             "Light every E voxel must receive, as a fraction of the open-field dose F (what a "
                             "voxel of a transparent sample gets with every mirror on); kept in the labels "
                             "layer's features table (row 1 = E, column 'dose').", "F")
        self.budget = describe(FloatSpinBox(label="budget at N", value=0.02, min=0.0, max=10.0, step=0.005),
                               "Most light any N voxel may receive, fraction of F; kept in the labels layer's "
                               "features table (row 2 = N, column 'budget').", "F")
        self.compare = describe(CheckBox(label="compare strategies", value=False),
                                "Also run S1-S3 and SART at 1 / 10 / 50 iterations and plot contrast against time "
                                "(several seconds more).")
        self.window_button = describe(PushButton(text="4D mask in a new window", enabled=False),
                                      "Open the last mask as a 4D light field (v, u, t, s) in its own viewer.")
        self.metrics = Label(value="")
        self.metrics.native.setWordWrap(True)
        self.metrics.tooltip = "Contrast E/N, E coverage against S1, residual and lit rays of the last mask."
        self.extend([self.labels_layer, self.setup_file, self.strategy, self.alpha, self.n_iter, self.objective,
                      self.dose, self.budget, self.compare])
        self.finish_layout()
        self.extend([self.metrics, self.window_button])
        self.targets = self._target_table()
        self.native.layout().addWidget(self.targets)
        self.labels_layer.changed.connect(self._read_features)
        self.dose.changed.connect(self._write_features)
        self.budget.changed.connect(self._write_features)
        self.strategy.changed.connect(self._show_dose_controls)
        self._read_features()
        self._show_dose_controls()
        self._canvas: Any = None  # the comparison plot's QLabel, made on first use
        self._last = None
        self.mask_window = None
        self.window_button.changed.connect(self.open_window)

    def _target_table(self):
        from qtpy.QtWidgets import QAbstractItemView, QTableWidget

        from napari_vlfe.core.illumination.feasibility import TARGET_HEADER

        table = QTableWidget(0, len(TARGET_HEADER))
        table.setHorizontalHeaderLabels(TARGET_HEADER)
        table.setEditTriggers(QAbstractItemView.EditTrigger.NoEditTriggers)
        table.verticalHeader().setVisible(False)  # the first column names the object already
        table.setToolTip("Each E object (connected E voxels) alone: the share of its dose the N budgets allow, the "
                         "N budget its whole dose needs, and what S2 gives it ('dropped': S2 leaves a voxel dark).")
        table.setMinimumHeight(160)
        table.setVisible(False)
        return table

    def _show_dose_controls(self, *_):
        dose = self.strategy.value == "dose"
        for widget in (self.objective, self.dose, self.budget):
            widget.visible = dose
        self.n_iter.visible = self.strategy.value in ("SART", "FISTA")

    def _read_features(self, *_):
        """Dose and budget from the labels layer's features table, where a user (or another tool)
        may have put them: rows with index 1 (E) and 2 (N), columns 'dose' and 'budget'."""
        layer = self.labels_layer.value
        features = getattr(layer, "features", None)
        if features is None or "index" not in features:
            self._write_features()
            return
        for widget, cls, column in ((self.dose, 1, "dose"), (self.budget, 2, "budget")):
            rows = features[features["index"] == cls]
            if column in features and len(rows) and np.isfinite(rows[column].iloc[0]):
                with widget.changed.blocked():
                    widget.value = float(rows[column].iloc[0])
        self._write_features()

    def _write_features(self, *_):
        import pandas as pd

        layer = self.labels_layer.value
        if layer is None:
            return
        features = pd.DataFrame(layer.features).copy() if len(getattr(layer, "features", [])) else pd.DataFrame()
        if "index" not in features:
            features = pd.DataFrame({"index": [0, 1, 2]})
        for cls in (1, 2):
            if not (features["index"] == cls).any():
                features = pd.concat([features, pd.DataFrame({"index": [cls]})], ignore_index=True)
        features["class"] = features["index"].map({0: "O", **DOSE_CLASSES})
        for column in ("dose", "budget"):
            if column not in features:
                features[column] = np.nan
        features.loc[features["index"] == 1, "dose"] = float(self.dose.value)
        features.loc[features["index"] == 2, "budget"] = float(self.budget.value)
        layer.features = features

    def _fill_targets(self, table):
        from qtpy.QtWidgets import QTableWidgetItem

        self.targets.setRowCount(len(table))
        for i, row in enumerate(table):
            for j, text in enumerate(row.as_row()):
                self.targets.setItem(i, j, QTableWidgetItem(text))
        self.targets.resizeColumnsToContents()
        self.targets.setVisible(bool(table))

    def open_window(self, *_):
        if self._last is None:
            raise ValueError("compute a mask first")
        mask, rays, name = self._last
        self.mask_window = open_4d_window(np.asarray(mask), rays.lenslet_spacing_um, name, "mask (V, U, T, S)",
                                          (0.0, 1.0))
        return self.mask_window

    def prepare(self):
        from napari_vlfe.core.illumination.masks import compare_strategies, compute_mask
        from napari_vlfe.core.optics.rays import RayBundle

        layer = self.labels_layer.value
        if layer is None:
            raise ValueError("choose a layer with E/N/O labels (step 3, or a 3D Labels layer)")
        grid = layer_grid(layer)
        labels = np.asarray(layer.data)
        check_class_values(labels, layer.name)
        if not np.any(labels == LABEL_E):
            # every mask would be dark and its contrast meaningless: say so before computing
            raise ValueError(f"'{layer.name}' has no E (excite) voxels: assign E to the targets first (step 3)")
        setup_path = checked_path(self.setup_file, "illumination set-up")
        setup_file = None if setup_path is None else str(setup_path)
        side = _illumination_side(self._viewer, setup_file)
        strategy, alpha, n_iter, compare = self.strategy.value, self.alpha.value, self.n_iter.value, self.compare.value
        if strategy == "dose":
            # the features table is where the dose and budget live: an edit there (napari's own features
            # table widget, another tool) counts over the spin boxes
            self._read_features()
        objective, dose, budget = self.objective.value, float(self.dose.value), float(self.budget.value)
        source = source_name(layer)

        def job(progress):
            rays = RayBundle.from_side(side)
            result = compute_mask(labels, grid, rays, strategy, alpha=alpha, n_iter=n_iter, dose=dose, budget=budget,
                                  objective=objective, feasibility=True, progress=progress)
            curve = None
            if compare:  # only when asked: S1-S3 and SART at 1 / 10 / 50 iterations, each timed alone
                curve = compare_strategies(labels, grid, rays, alpha=alpha, transport=result.transport,
                                           transport_s=result.timings.transport_s, progress=progress)
                curve = compare_plot(curve)  # drawn here: the GUI thread only shows its pixels
            # the DMD image and the contrast limits here, in the worker, not on the main thread
            dmd = mask_layer(result.mask, rays, f"DMD image {strategy} [{source}]", strategy=strategy, source=source,
                             rounding=result.rounding)
            return result, contrast_range(result.illumination), dmd, curve

        def done(outcome):
            result, limits, (image, kwargs, _), curve = outcome
            # the DMD image (the whole lenslet block of the DMD, larger than the camera's field) first,
            # then the illumination in the volume, which the camera frames
            dmd_layer = self.add_or_update(kwargs.pop("name"), image, "image", **kwargs)
            # how large a mirror is, then what its grey means (fraction of the frame time it is on):
            # each overlay's first draw compiles its shaders and renders its text (0.1-0.2 s here),
            # so each is drawn in a paint of its own, and both before the next layer is added
            scale_bar = self._viewer.canvas.overlays.scale_bar
            if not scale_bar.visible:
                scale_bar.visible = True
                _let_the_window_breathe()
            dmd_layer.colorbar.visible = True
            _let_the_window_breathe()
            self.add_or_update(f"illumination {strategy} [{source}]", result.illumination, "image",
                               **grid.napari_kwargs(), colormap="inferno", blending="additive", contrast_limits=limits,
                               metadata={META: {"grid": grid, "illumination": True, "source": source}})
            self._last = (result.mask, result.rays, f"4D mask {strategy} of {source}")
            self.window_button.enabled = True
            metrics = result.metrics
            contrast = format_contrast(metrics.contrast)
            self.metrics.value = (f"{strategy}: contrast E/N {contrast}, E coverage vs S1 {metrics.coverage_vs_s1:.3f}, "
                                  f"residual {metrics.residual:.3g}, rays lit {100 * metrics.fraction_lit:.2f} %")
            self.status.value = f"{strategy} mask: contrast E/N {contrast}, {100 * metrics.fraction_lit:.2f} % of rays lit"
            if strategy == "dose":
                from napari_vlfe.core.illumination.dose import dose_metrics

                dose_result, targets, B = result.solver, result.targets, result.transport
                # what the mirrors show: the plan on their grey levels, rounded down and repaired
                m = dose_metrics(B, result.mask, dose, budget)
                dropped = sum(1 for row in targets if row.s2_fraction == 0)
                short = sum(1 for row in targets if not row.reachable)
                model = f"beams, q = {B.directions_per_pixel}" if B.model == "beam" else "thin lines"
                self.metrics.value = (
                    f"dose ({objective}, {dose_result.method}, planned on {model}, on the mirrors' 6-bit levels): "
                    f"E dose min {m.min_dose_e:.3f} / mean {m.mean_dose_e:.3f}"
                    f" F (CV {m.cv_dose_e:.2f}), {m.doses_met} of {m.n_e} E voxels at their dose; N max "
                    f"{m.max_dose_n:.4f} F, budgets {'kept' if m.budgets_met else 'EXCEEDED'}; total light "
                    f"{m.total_light:.1f}; {len(targets)} objects, {short} short of their dose within the budgets, "
                    f"{dropped} left dark by S2")
                self.status.value = (f"dose mask: {m.doses_met} of {m.n_e} E voxels at {dose:g} F, N within "
                                     f"{budget:g} F, in {dose_result.time_s:.2f} s")
                self._fill_targets(targets)
            else:
                self._fill_targets([])
            if curve is not None:
                self._plot(curve)

        return job, done

    def _plot(self, picture: np.ndarray) -> None:
        """Show the comparison plot (an RGBA image drawn in the worker by :func:`compare_plot`)."""
        from qtpy.QtGui import QImage, QPixmap
        from qtpy.QtWidgets import QLabel

        if self._canvas is None:
            canvas = QLabel()
            canvas.setToolTip("Contrast E/N against time of each strategy on these labels (log-log); "
                              "a triangle at the top: no light at N (infinite contrast).")
            self.native.layout().addWidget(canvas)
            self._canvas = canvas
        h, w = picture.shape[:2]
        pixels = np.ascontiguousarray(picture).tobytes()
        image = QImage(pixels, w, h, 4 * w, QImage.Format.Format_RGBA8888).copy()  # owns its pixels
        self._canvas.setPixmap(QPixmap.fromImage(image))
        self._canvas.setMinimumHeight(h)


def compare_plot(curve, width_px: int = 300, height_px: int = 240) -> np.ndarray:
    """The comparison plot (contrast E/N against seconds, log-log) as an RGBA image, drawn with
    matplotlib's Agg canvas without pyplot: safe in a worker thread, so the GUI thread only shows
    pixels (drawing it there stalled the window a second). A strategy that leaves every N voxel dark
    (infinite contrast, S2) is drawn as a triangle on the plot's top edge and named so; labels
    alternate above and below their points so that neighbours do not overlap."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    dpi = 100
    figure = Figure(figsize=(width_px / dpi, height_px / dpi), dpi=dpi, layout="constrained")
    canvas = FigureCanvasAgg(figure)
    ax = figure.add_subplot(111)
    points = [(name, max(seconds, 1e-5), m.contrast) for name, seconds, m in curve]
    finite = [c for _, _, c in points if np.isfinite(c) and c > 0]
    top = 10 * max(finite) if finite else 10.0
    for k, (name, seconds, contrast) in enumerate(sorted(points, key=lambda p: p[1])):
        infinite = not np.isfinite(contrast)
        value = top if infinite else max(contrast, 1e-6)
        ax.plot(seconds, value, "^" if infinite else "o", clip_on=False)
        ax.annotate(f"{name} (inf)" if infinite else name, (seconds, value), fontsize=6,
                    xytext=(3, 4 if k % 2 == 0 else -9), textcoords="offset points")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_ylim(top=top * 1.5)
    ax.set_xlabel("time (s)", fontsize=7)
    ax.set_ylabel("contrast E/N (triangle: no light at N)", fontsize=6)
    ax.tick_params(labelsize=6)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba()).copy()
