"""E/N/O annotation on a Labels layer: class colours and names, a 2D brush (3D on request), auto-seeding."""

from typing import TYPE_CHECKING

import numpy as np
from magicgui.widgets import CheckBox, ComboBox, FloatSpinBox, PushButton, SpinBox

from napari_vlfe._layers import META, class_labels_kwargs
from napari_vlfe.core.labels import LABEL_E, LABEL_N, LABEL_O
from napari_vlfe.widgets._common import (
    LayerChoice,
    StepWidget,
    _let_the_window_breathe,
    describe,
    layer_grid,
    notify,
    show_layer,
    source_name,
)

if TYPE_CHECKING:
    import napari

def make_class_layer(viewer, grid, name: str = "E/N/O labels", data=None, brush_3d: bool = False, **meta):
    """Create (or replace) the E/N/O Labels layer on a volume grid: fixed colours, class names; the
    brush paints the plane shown (``brush_3d``: a ball across the planes above and below too)."""
    labels = np.zeros(grid.shape, np.uint8) if data is None else np.asarray(data, np.uint8)
    if labels.shape != grid.shape:
        raise ValueError(f"labels of shape {labels.shape} do not fit the volume grid {grid.shape}")
    kwargs = class_labels_kwargs(grid, name, **meta)
    if name in viewer.layers:
        layer = viewer.layers[name]
        if layer.__class__.__name__ == "Labels" and layer.data.shape == labels.shape:
            # the same layer again (a reset, a reopened session): new data in place; removing and
            # adding a Labels layer costs napari about half a second of the GUI thread
            layer.data = labels
            layer.metadata, layer.features = kwargs["metadata"], kwargs["features"]
            layer.scale, layer.translate = kwargs["scale"], kwargs["translate"]
            layer.n_edit_dimensions = 3 if brush_3d else 2
            show_layer(viewer, layer)
            return layer
        viewer.layers.remove(name)
    layer = viewer.add_labels(labels, **kwargs)
    layer.n_edit_dimensions = 3 if brush_3d else 2
    layer.selected_label = LABEL_E
    show_layer(viewer, layer)
    _let_the_window_breathe()
    return layer


def _is_3d_image(layer) -> bool:
    return layer.__class__.__name__ == "Image" and layer.ndim == 3 and not layer.rgb and layer_grid(layer) is not None


def _is_reconstruction(layer) -> bool:
    # a z-stack, or a user's own 3D image; never a focal stack, a ground truth or a predicted light by default
    meta = layer.metadata.get(META, {})
    return _is_3d_image(layer) and meta.get("kind") not in ("focal stack", "ground truth") and not meta.get("illumination")


def _is_objects(layer) -> bool:
    return (layer.__class__.__name__ == "Labels" and layer.ndim == 3 and not layer.metadata.get(META, {}).get("classes")
            and layer_grid(layer) is not None)


class AnnotationWidget(StepWidget):
    """Create the E/N/O layer for a z-stack, seed objects automatically and click them into E or N."""

    run_label = "Auto-seed objects"
    busy_text = "segmenting the z-stack"

    def __init__(self, viewer: "napari.viewer.Viewer"):
        super().__init__(viewer)
        self.volume_layer = LayerChoice(self, "z-stack", _is_3d_image, _is_reconstruction,
                                        tooltip="The volume to label: a z-stack of step 2 or any 3D image layer "
                                                "(its scale in um is the grid).")
        self.create_button = describe(PushButton(text="Create / reset E/N/O labels"),
                                      "A Labels layer on the z-stack's grid: 1 = E (excite, red), 2 = N (keep dark, "
                                      "blue), 0 = O (ignore). Paint in 2D or 3D.")
        self.threshold = describe(FloatSpinBox(label="threshold (0: Otsu)", value=0.0, min=0.0, max=1e12),
                                  "Intensity above which a voxel belongs to an object (0: Otsu's threshold).",
                                  "z-stack units")
        self.min_voxels = describe(SpinBox(label="smallest object", value=4, min=1, max=100000),
                                   "Objects of fewer voxels are dropped.", "voxels")
        self.objects_layer = LayerChoice(self, "objects", _is_objects,
                                         tooltip="The objects a click assigns: the auto-seeded ones, or any 3D Labels "
                                                 "layer (cellpose, stardist, manual) on the z-stack's grid.")
        self.click_class = describe(ComboBox(label="a click makes it", choices=["E", "N", "O"], value="E"),
                                    "The class a click on an object gives all its voxels.")
        self.brush_3d = describe(CheckBox(text="3D brush (across planes)", value=False),
                                 "Off: a brush stroke paints the plane shown. On: a ball of the brush's size, "
                                 "across the neighbouring planes too.")
        self.extend([self.volume_layer, self.create_button, self.threshold, self.min_voxels, self.objects_layer,
                     self.click_class, self.brush_3d])
        self.finish_layout()
        self.create_button.changed.connect(self.create_labels)
        self.brush_3d.changed.connect(self._set_brush)
        self.objects_layer.changed.connect(self._listen_to_objects)
        self._listen_to_objects()

    def _grid(self):
        layer = self.volume_layer.value
        if layer is None:
            raise ValueError("choose a layer with a volume grid (a z-stack)")
        return layer_grid(layer)

    def _source(self) -> str:
        return source_name(self.volume_layer.value)

    def create_labels(self, *_):
        try:
            grid = self._grid()
            return make_class_layer(self._viewer, grid, f"E/N/O labels [{self._source()}]", source=self._source(),
                                    brush_3d=self.brush_3d.value)
        except ValueError as exc:
            notify(str(exc), error=True)
            self.status.value = f"error: {exc}"
            return None

    def _set_brush(self, *_):
        """The brush of every E/N/O layer in the viewer: one plane, or a ball across planes."""
        for layer in self._viewer.layers:
            if layer.metadata.get(META, {}).get("classes"):
                layer.n_edit_dimensions = 3 if self.brush_3d.value else 2

    def classes_layer(self):
        """The E/N/O layer of the chosen z-stack's source (made when there is none)."""
        source = self._source()
        for layer in reversed(list(self._viewer.layers)):
            meta = layer.metadata.get(META, {})
            if meta.get("classes") and meta.get("source", source) == source:
                return layer
        return self.create_labels()

    def _listen_to_objects(self, *_):
        layer = self.objects_layer.value
        if layer is not None and self.assign_on_click not in layer.mouse_drag_callbacks:
            layer.mouse_drag_callbacks.append(self.assign_on_click)

    def prepare(self):
        from napari_vlfe.core.illumination.segmentation import segment_objects

        volume_layer = self.volume_layer.value
        grid = self._grid()
        source = self._source()
        data = np.asarray(volume_layer.data)
        threshold = self.threshold.value or None
        min_voxels = self.min_voxels.value

        def job(progress):
            progress(0, 1, "segmenting the z-stack")
            return segment_objects(data, threshold, min_voxels)

        def done(objects):
            layer = self.add_or_update(f"objects [{source}]", objects, "labels", **grid.napari_kwargs(),
                                       metadata={META: {"grid": grid, "objects": True, "source": source}})
            layer.opacity = 0.4
            self.objects_layer.follow(layer)
            self._listen_to_objects()
            self.classes_layer()
            self._viewer.layers.selection.active = layer
            self.status.value = f"{int(objects.max())} objects: click one to make it {self.click_class.value}"

        return job, done

    def assign(self, object_id: int, cls: str) -> int:
        """Make every voxel of object ``object_id`` class ``cls`` (E, N or O); returns the voxel count."""
        if self.objects_layer.value is None:
            raise ValueError("auto-seed the objects first (or choose a Labels layer of objects)")
        objects = np.asarray(self.objects_layer.value.data)
        if object_id <= 0 or object_id > objects.max():
            raise ValueError(f"no object {object_id} (objects 1..{int(objects.max())})")
        layer = self.classes_layer()
        value = {"E": LABEL_E, "N": LABEL_N, "O": LABEL_O}[cls]
        data = np.array(layer.data)
        if data.shape != objects.shape:
            raise ValueError(f"the objects {objects.shape} and '{layer.name}' {data.shape} are on different grids")
        where = objects == object_id
        data[where] = value
        layer.data = data
        return int(where.sum())

    def assign_on_click(self, layer, event):
        value = layer.get_value(event.position, view_direction=event.view_direction, dims_displayed=event.dims_displayed,
                                world=True)
        if value is None or value == 0:
            return
        try:
            n = self.assign(int(value), self.click_class.value)
        except ValueError as exc:
            notify(str(exc), error=True)
            return
        self.status.value = f"object {int(value)} is now {self.click_class.value} ({n} voxels)"
