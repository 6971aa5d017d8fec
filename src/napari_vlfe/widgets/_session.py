"""Save the working session (set-up, calibration, raw frame, z-stack, labels, masks) to a folder, and
reopen it; both in a worker (writing, reading and the masks' DMD images take seconds)."""

from typing import TYPE_CHECKING

import numpy as np
from magicgui.widgets import FileEdit, PushButton

from napari_vlfe._layers import META, session_layers
from napari_vlfe.widgets._common import StepWidget, checked_path, notify, source_name

if TYPE_CHECKING:
    import napari


def session_from_viewer(viewer):
    """The session the viewer's layers hold: the E/N/O labels with the z-stack and the raw frame of
    their source, the set-up and lenslet grid, and every mask with its rounding on the mirrors.
    Arrays a user can edit (labels) are copied, so a save in a worker writes what was there."""
    from napari_vlfe.core.io.session import Session

    session = Session()
    for layer in viewer.layers:
        meta = layer.metadata.get(META, {})
        if "setup" in meta and session.setup is None:
            session.setup = meta["setup"]
        if "lenslet_grid" in meta and session.lenslet_grid is None:
            session.lenslet_grid = meta["lenslet_grid"]
        if meta.get("classes"):
            session.labels, session.grid = np.array(layer.data), meta["grid"]
            session.source = meta.get("source")
        if "mask" in meta:  # the layer shows the DMD image; the 4D mask is in its metadata
            session.masks[layer.name] = (meta["mask"], meta["rays"])
            if meta.get("rounding", "nearest") != "nearest":
                session.mask_rounding[layer.name] = meta["rounding"]

    def newest(kind, **required):
        """The newest layer of a kind (with the metadata ``required``), of the labels' source when
        there are several."""
        meta = [(layer, layer.metadata.get(META, {})) for layer in viewer.layers]
        layers = [layer for layer, m in meta
                  if m.get("kind") == kind and all(m.get(k) == v for k, v in required.items())]
        same = [layer for layer in layers if source_name(layer) == session.source]
        return (same or layers or [None])[-1]

    # the z-stack the labels were drawn on: on their grid, of their source when there are several
    if session.grid is not None:
        stack = newest("z-stack", grid=session.grid)
        if stack is not None:
            session.zstack = np.asarray(stack.data)
    raw = newest("raw light field")
    if raw is not None and raw.ndim == 2:
        meta = raw.metadata[META]
        session.raw = np.asarray(raw.data)
        session.setup = meta.get("setup", session.setup)
        session.lenslet_grid = meta.get("lenslet_grid", session.lenslet_grid)
        session.source = session.source or source_name(raw)
    return session


class SessionWidget(StepWidget):
    """Save or reopen the work; the dock stays usable meanwhile."""

    run_label = "Save session"
    busy_text = "saving the session"

    def __init__(self, viewer: "napari.viewer.Viewer"):
        super().__init__(viewer)
        self.folder = FileEdit(label="session folder", mode="d",
                               tooltip="The folder a session is saved to (made when missing) or opened from.")
        self.open_button = PushButton(text="Open session",
                                      tooltip="Open a saved session's raw frame, z-stack, labels and masks.")
        self.run_button.tooltip = "Save the set-up, lenslet calibration, raw frame, z-stack, E/N/O labels and masks."
        self.status.tooltip = "What was saved or opened last."
        self.append(self.folder)
        self.finish_layout()
        self.insert(2, self.open_button)  # beside Save
        self.busy_buttons.append(self.open_button)
        self.open_button.changed.connect(self.open)

    def prepare(self):
        from napari_vlfe.core.io.session import save_session

        # an empty field would save into the working directory
        folder = checked_path(self.folder, "session folder", folder=True, required=True, must_exist=False)
        session = session_from_viewer(self._viewer)

        def job(progress):
            progress(0, 1, f"writing {folder.name}")
            return save_session(session, folder)

        def done(path):
            self.status.value = f"saved {path.parent}"

        return job, done

    def save(self, *_):
        """Save (the Save button): the worker, or None when the field is wrong (the status says why)."""
        return self._start()

    def open(self, *_):
        """Open the folder's session (the Open button): its layers are read and their DMD images made
        in a worker, then added one by one; returns the worker, or None (the status says why)."""
        from napari_vlfe.widgets._annotation import make_class_layer

        try:
            folder = checked_path(self.folder, "session folder", folder=True, required=True)
        except (ValueError, OSError) as exc:
            notify(str(exc), error=True)
            self.status.value = f"error: {exc}"
            return None

        def job(progress):
            progress(0, 1, f"reading {folder.name}")
            return session_layers(folder)

        def done(layers):
            added = []
            for data, kwargs, kind in layers:
                if kind == "labels":
                    meta = dict(kwargs["metadata"][META])
                    layer = make_class_layer(self._viewer, meta.pop("grid"), data=data, name=kwargs["name"],
                                             **{k: v for k, v in meta.items() if k != "classes"})
                else:
                    layer = self.add_or_update(kwargs.pop("name"), data, kind, **kwargs)
                added.append(layer)
            self.opened = added
            self.status.value = f"opened {len(added)} layers"

        return self.run(job, done, busy_text="opening the session")
