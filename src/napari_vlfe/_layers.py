"""Layer data for napari, without Qt: what the reader, the sample data, the writers and the widgets
all build and read.

A layer made by napari-vlfe carries its pipeline objects (set-up, lenslet grid, volume grid, ray
bundle, ...) in ``layer.metadata[META]``; the next step finds them there. The E/N/O labels have one
fixed colour and class name per class wherever they are made (reader, session, annotation step).

This module and the npe2 modules built on it (``_reader``, ``_writer``, ``_sample_data``) import
no Qt, no magicgui and no napari window: a test imports each in a fresh interpreter and checks.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from napari_vlfe.core.illumination.raycast import LABEL_E, LABEL_N, LABEL_O

META = "napari_vlfe"

CLASS_NAMES = {LABEL_O: "O (ignore)", LABEL_E: "E (excite)", LABEL_N: "N (do not excite)"}
# a DirectLabelColormap's colour dict: None is the colour of any other value
CLASS_COLOURS = {LABEL_O: "transparent", LABEL_E: "#ff3030", LABEL_N: "#3080ff", None: "transparent"}

LayerData = tuple  # (data, kwargs, layer type), napari's LayerDataTuple


def class_labels_kwargs(grid, name: str = "E/N/O labels", **meta) -> dict:
    """Keyword arguments of the E/N/O Labels layer on a volume grid: scale and units, class colours,
    class names as features (the status bar shows them), and the grid in the metadata."""
    return {"name": name, **grid.napari_kwargs(), "colormap": dict(CLASS_COLOURS),
            "features": {"index": [LABEL_O, LABEL_E, LABEL_N],
                         "class": [CLASS_NAMES[k] for k in (LABEL_O, LABEL_E, LABEL_N)]},
            "metadata": {META: {"grid": grid, "classes": True, **meta}}}


def raw_layer(raw, setup, name: str, **meta) -> LayerData:
    """A raw light-field frame as an Image layer in sample micrometres (sensor pixel pitch / M)."""
    side = setup.imaging
    pixel_um = side.device.pixel_pitch_um / side.objective.magnification
    return (raw, {"name": name, "scale": (pixel_um, pixel_um), "units": ("um", "um"), "colormap": "gray",
                  "metadata": {META: {"kind": "raw light field", "setup": setup, **meta}}}, "image")


def mask_layer(mask, rays, name: str, **meta) -> LayerData:
    """An illumination mask (V, U, T, S) with its ray bundle; spatial axes in um (lenslet spacing)."""
    d = rays.lenslet_spacing_um
    return (np.asarray(mask), {"name": name, "scale": (1, 1, d, d),
                               "metadata": {META: {"mask": np.asarray(mask), "rays": rays, **meta}}}, "image")


def session_layers(folder) -> list[LayerData]:
    """The layers of a saved session folder: the E/N/O labels (coloured, with the set-up and lenslet
    grid) and every mask."""
    from napari_vlfe.core.io.session import load_session

    session = load_session(folder)
    layers = []
    if session.labels is not None:
        layers.append((session.labels, class_labels_kwargs(session.grid, setup=session.setup,
                                                           lenslet_grid=session.lenslet_grid), "labels"))
    for name, (mask, rays) in session.masks.items():
        layers.append(mask_layer(mask, rays, name))
    if not layers and session.setup is not None:
        raise ValueError(f"the session in {Path(folder)} holds a set-up only, no labels or masks to show")
    return layers
