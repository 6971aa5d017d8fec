"""Save the working session (set-up, calibration, labels, masks) to a folder, and reopen it."""

from magicgui.widgets import Container, FileEdit, Label, PushButton

from ._common import META, notify


def session_from_viewer(viewer):
    from ..core.session import Session

    session = Session()
    for layer in viewer.layers:
        meta = layer.metadata.get(META, {})
        if "setup" in meta and session.setup is None:
            session.setup = meta["setup"]
        if "lenslet_grid" in meta and session.lenslet_grid is None:
            session.lenslet_grid = meta["lenslet_grid"]
        if meta.get("classes"):
            session.labels, session.grid = layer.data, meta["grid"]
        if "mask" in meta:
            session.masks[layer.name] = (layer.data, meta["rays"])
    return session


def session_layers(folder):
    """Layer data of a saved session (used by the reader and the widget)."""
    import numpy as np

    from ..core.session import load_session
    from ._annotation import CLASS_COLOURS

    session = load_session(folder)
    layers = []
    if session.labels is not None:
        layers.append((session.labels, {"name": "E/N/O labels", **session.grid.napari_kwargs(),
                                         "metadata": {META: {"grid": session.grid, "classes": True,
                                                             "setup": session.setup,
                                                             "lenslet_grid": session.lenslet_grid}}}, "labels"))
    for name, (mask, rays) in session.masks.items():
        d = rays.lenslet_spacing_um
        layers.append((np.asarray(mask), {"name": name, "scale": (1, 1, d, d),
                                          "metadata": {META: {"mask": np.asarray(mask), "rays": rays}}}, "image"))
    if not layers and session.setup is not None:
        raise ValueError(f"the session in {folder} holds a set-up only, no labels or masks to show")
    return layers


class SessionWidget(Container):
    def __init__(self, viewer: "napari.viewer.Viewer"):
        super().__init__(labels=True)
        self._viewer = viewer
        self.folder = FileEdit(label="session folder", mode="d")
        self.save_button = PushButton(text="Save session")
        self.open_button = PushButton(text="Open session")
        self.status = Label(value="")
        self.extend([self.folder, self.save_button, self.open_button, self.status])
        self.save_button.changed.connect(self.save)
        self.open_button.changed.connect(self.open)

    def save(self, *_):
        from ..core.session import save_session

        try:
            path = save_session(session_from_viewer(self._viewer), self.folder.value)
        except (ValueError, OSError) as exc:
            notify(str(exc), error=True)
            self.status.value = f"error: {exc}"
            return None
        self.status.value = f"saved {path.parent}"
        return path

    def open(self, *_):
        from ._annotation import make_class_layer

        try:
            layers = session_layers(self.folder.value)
        except (ValueError, OSError) as exc:
            notify(str(exc), error=True)
            self.status.value = f"error: {exc}"
            return []
        added = []
        for data, kwargs, kind in layers:
            if kind == "labels":
                layer = make_class_layer(self._viewer, kwargs["metadata"][META]["grid"], data=data)
                layer.metadata = kwargs["metadata"]
            else:
                layer = self._viewer.add_image(data, **kwargs)
            added.append(layer)
        self.status.value = f"opened {len(added)} layers"
        return added
