"""E/N/O annotation on a Labels layer: class colours and names, 3D painting, auto-seeding."""

from typing import TYPE_CHECKING

import numpy as np
from magicgui.widgets import ComboBox, FloatSpinBox, PushButton, SpinBox

from napari_vlfe._layers import META, class_labels_kwargs
from napari_vlfe.core.illumination.raycast import LABEL_E, LABEL_N, LABEL_O
from napari_vlfe.widgets._common import StepWidget, notify
from napari_vlfe.widgets._imaging import _LayerChoice

if TYPE_CHECKING:
    import napari

def make_class_layer(viewer, grid, name: str = "E/N/O labels", data=None, **meta):
    """Create (or replace) the E/N/O Labels layer on a volume grid: fixed colours, class names, 3D painting."""
    labels = np.zeros(grid.shape, np.uint8) if data is None else np.asarray(data, np.uint8)
    if labels.shape != grid.shape:
        raise ValueError(f"labels of shape {labels.shape} do not fit the volume grid {grid.shape}")
    if name in viewer.layers:
        viewer.layers.remove(name)
    layer = viewer.add_labels(labels, **class_labels_kwargs(grid, name, **meta))
    layer.n_edit_dimensions = 3
    layer.selected_label = LABEL_E
    return layer


class AnnotationWidget(StepWidget):
    """Create the E/N/O layer for a z-stack, seed objects automatically and click them into E or N."""

    run_label = "Auto-seed objects"
    busy_text = "segmenting the z-stack"

    def __init__(self, viewer: "napari.viewer.Viewer"):
        super().__init__(viewer)
        self.volume_layer = _LayerChoice(self, "grid", "z-stack")
        self.create_button = PushButton(text="Create / reset E/N/O labels")
        self.threshold = FloatSpinBox(label="threshold (0: Otsu)", value=0.0, min=0.0, max=1e12)
        self.min_voxels = SpinBox(label="smallest object (voxels)", value=4, min=1, max=100000)
        self.click_class = ComboBox(label="a click on an object makes it", choices=["E", "N", "O"], value="E")
        self.extend([self.volume_layer, self.create_button, self.threshold, self.min_voxels, self.click_class])
        self.finish_layout()
        self.create_button.changed.connect(self.create_labels)
        viewer.layers.events.inserted.connect(lambda e: self.volume_layer.reset_choices())

    def _grid(self):
        return self.layer_meta(self.volume_layer.value, "grid", "a volume grid (a z-stack)")

    def create_labels(self, *_):
        try:
            return make_class_layer(self._viewer, self._grid())
        except ValueError as exc:
            notify(str(exc), error=True)
            self.status.value = f"error: {exc}"
            return None

    def classes_layer(self):
        for layer in self._viewer.layers:
            if layer.metadata.get(META, {}).get("classes"):
                return layer
        return self.create_labels()

    def prepare(self):
        from napari_vlfe.core.illumination.segmentation import segment_objects

        volume_layer = self.volume_layer.value
        grid = self._grid()
        data = np.asarray(volume_layer.data)
        threshold = self.threshold.value or None
        min_voxels = self.min_voxels.value

        def job(progress):
            progress(0, 1, "segmenting the z-stack")
            return segment_objects(data, threshold, min_voxels)

        def done(objects):
            layer = self.add_or_update("objects", objects, "labels", **grid.napari_kwargs(),
                                       metadata={META: {"grid": grid, "objects": True}})
            layer.opacity = 0.4
            if self.assign_on_click not in layer.mouse_drag_callbacks:
                layer.mouse_drag_callbacks.append(self.assign_on_click)
            self.classes_layer()
            self.status.value = f"{int(objects.max())} objects: click one to make it {self.click_class.value}"

        return job, done

    def assign(self, object_id: int, cls: str) -> int:
        """Make every voxel of object ``object_id`` class ``cls`` (E, N or O); returns the voxel count."""
        if "objects" not in self._viewer.layers:
            raise ValueError("auto-seed the objects first")
        objects = np.asarray(self._viewer.layers["objects"].data)
        if object_id <= 0 or object_id > objects.max():
            raise ValueError(f"no object {object_id} (objects 1..{int(objects.max())})")
        layer = self.classes_layer()
        value = {"E": LABEL_E, "N": LABEL_N, "O": LABEL_O}[cls]
        data = np.array(layer.data)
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
