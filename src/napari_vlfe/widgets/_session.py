"""Save the working session (set-up, calibration, z-stack, labels, masks) to a folder, and reopen it."""

from typing import TYPE_CHECKING

import numpy as np
from magicgui.widgets import Container, FileEdit, Label, PushButton

from napari_vlfe._layers import META, session_layers
from napari_vlfe.widgets._common import checked_path, notify

if TYPE_CHECKING:
    import napari


def session_from_viewer(viewer):
    from napari_vlfe.core.io.session import Session

    session = Session()
    source = None
    for layer in viewer.layers:
        meta = layer.metadata.get(META, {})
        if "setup" in meta and session.setup is None:
            session.setup = meta["setup"]
        if "lenslet_grid" in meta and session.lenslet_grid is None:
            session.lenslet_grid = meta["lenslet_grid"]
        if meta.get("classes"):
            session.labels, session.grid = layer.data, meta["grid"]
            source = meta.get("source")
        if "mask" in meta:  # the layer shows the DMD image; the 4D mask is in its metadata
            session.masks[layer.name] = (meta["mask"], meta["rays"])
    # the z-stack the labels were drawn on: on their grid, of their source when there are several
    if session.grid is not None:
        stacks = [layer for layer in viewer.layers if layer.metadata.get(META, {}).get("kind") == "z-stack"
                  and layer.metadata[META].get("grid") == session.grid]
        same = [layer for layer in stacks if layer.metadata[META].get("source") == source]
        if same or stacks:
            session.zstack = np.asarray((same or stacks)[-1].data)
    return session


class SessionWidget(Container):
    def __init__(self, viewer: "napari.viewer.Viewer"):
        super().__init__(labels=True)
        self._viewer = viewer
        self.folder = FileEdit(label="session folder", mode="d",
                               tooltip="The folder a session is saved to (made when missing) or opened from.")
        self.save_button = PushButton(text="Save session",
                                      tooltip="Save the set-up, lenslet calibration, z-stack, E/N/O labels and masks.")
        self.open_button = PushButton(text="Open session", tooltip="Open a saved session's z-stack, labels and masks.")
        self.status = Label(value="")
        self.status.tooltip = "What was saved or opened last."
        self.extend([self.folder, self.save_button, self.open_button, self.status])
        self.save_button.changed.connect(self.save)
        self.open_button.changed.connect(self.open)

    def save(self, *_):
        from napari_vlfe.core.io.session import save_session

        try:
            # an empty field would save into the working directory
            folder = checked_path(self.folder, "session folder", folder=True, required=True, must_exist=False)
            path = save_session(session_from_viewer(self._viewer), folder)
        except (ValueError, OSError) as exc:
            notify(str(exc), error=True)
            self.status.value = f"error: {exc}"
            return None
        self.status.value = f"saved {path.parent}"
        return path

    def open(self, *_):
        from napari_vlfe.widgets._annotation import make_class_layer

        try:
            layers = session_layers(checked_path(self.folder, "session folder", folder=True, required=True))
        except (ValueError, OSError) as exc:
            notify(str(exc), error=True)
            self.status.value = f"error: {exc}"
            return []
        added = []
        for data, kwargs, kind in layers:
            if kind == "labels":
                meta = dict(kwargs["metadata"][META])
                layer = make_class_layer(self._viewer, meta.pop("grid"), data=data, **{k: v for k, v in meta.items() if k != "classes"})
            else:
                layer = getattr(self._viewer, f"add_{kind}")(data, **kwargs)
            added.append(layer)
        self.status.value = f"opened {len(added)} layers"
        return added
