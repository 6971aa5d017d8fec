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

from napari_vlfe.core.labels import CLASS_RGBA, LABEL_E, LABEL_N, LABEL_O

META = "napari_vlfe"

CLASS_NAMES = {LABEL_O: "O (ignore)", LABEL_E: "E (excite)", LABEL_N: "N (do not excite)"}
# a DirectLabelColormap's colour dict: None is the colour of any other value
CLASS_COLOURS: dict[int | None, str] = {
    LABEL_O: "transparent", **{k: "#{:02x}{:02x}{:02x}".format(*CLASS_RGBA[k][:3]) for k in (LABEL_E, LABEL_N)},
    None: "transparent"}

LayerData = tuple  # (data, kwargs, layer type), napari's LayerDataTuple


def class_labels_kwargs(grid, name: str = "E/N/O labels", **meta) -> dict:
    """Keyword arguments of the E/N/O Labels layer on a volume grid: scale and units, class colours,
    class names as features (the status bar shows them), and the grid in the metadata."""
    return {"name": name, **grid.napari_kwargs(), "colormap": dict(CLASS_COLOURS),
            "features": {"index": [LABEL_O, LABEL_E, LABEL_N],
                         "class": [CLASS_NAMES[k] for k in (LABEL_O, LABEL_E, LABEL_N)]},
            "metadata": {META: {"grid": grid, "classes": True, **meta}}}


def contrast_range(data) -> tuple[float, float]:
    """Contrast limits of an image (finite minimum and maximum), computed where the data is made
    (a worker thread), so napari does not scan a large volume on the main thread."""
    values = np.asarray(data)
    finite = values[np.isfinite(values)] if values.dtype.kind == "f" else values
    if finite.size == 0:
        return (0.0, 1.0)
    low, high = float(finite.min()), float(finite.max())
    return (low, high) if high > low else (low, low + 1.0)


def pixel_size_um(side) -> float:
    """The size of a camera pixel in the sample: pixel pitch / M (of an optical side)."""
    return side.device.pixel_pitch_um / side.objective.magnification


def centred_2d(shape, pixel_um: float) -> dict:
    """``scale`` and ``translate`` of a 2D frame centred on the optical axis, where the volume grids
    (:meth:`VolumeGrid.centred`) put their centre: before a calibration fixes where the lenslets are,
    the frame's centre is the best guess of the axis."""
    h, w = shape[-2:]
    return {"scale": (pixel_um, pixel_um), "translate": (-(h - 1) / 2 * pixel_um, -(w - 1) / 2 * pixel_um)}


def raw_layer(raw, setup, name: str, **meta) -> LayerData:
    """A raw light-field frame as an Image layer in sample micrometres (sensor pixel pitch / M),
    centred on the axis like the volumes; a calibration replaces this by the lenslets' own map."""
    return (raw, {"name": name, **centred_2d(np.shape(raw), pixel_size_um(setup.imaging)), "units": ("um", "um"),
                  "axis_labels": ("y", "x"), "colormap": "gray",
                  "metadata": {META: {"kind": "raw light field", "setup": setup, "source": name, **meta}}}, "image")


def raw_affine_kwargs(lenslet_grid, lenslet_spacing_um: float) -> dict:
    """``affine`` (with unit scale, no translate) that puts a calibrated raw frame under its z-stack."""
    from napari_vlfe.core.imaging.lightfield import raw_to_sample_affine

    return {"scale": (1.0, 1.0), "translate": (0.0, 0.0),
            "affine": raw_to_sample_affine(lenslet_grid, lenslet_spacing_um)}


def dmd_image(mask, rays, rounding: str = "nearest") -> tuple[np.ndarray, dict]:
    """The image the DMD's mirrors show for a mask, time-averaged over its bit planes (what
    :func:`mask_to_dmd_frames` sends), cropped to the lenslet block, and its ``scale`` and
    ``translate`` in the sample plane: a DMD pixel is d / (m / p) um there, the block centred on the
    axis (the nominal MLA2 geometry, before the calibration T)."""
    from napari_vlfe.core.optics.mla2 import Mla2Geometry
    from napari_vlfe.device.frames import mask_to_dmd_frames

    mask = np.clip(np.asarray(mask, dtype=np.float32), 0.0, 1.0)
    frames, exposures = mask_to_dmd_frames(mask, rays, rounding=rounding)
    binary = len(exposures) == 1
    image = np.tensordot(exposures.astype(np.float64), frames, axes=1) / float(exposures[0] if binary else exposures.sum())
    geometry = Mla2Geometry.nominal(rays)
    inside = geometry.pixel_rays() >= 0
    rows, cols = np.flatnonzero(inside.any(axis=1)), np.flatnonzero(inside.any(axis=0))
    if rows.size == 0:
        raise ValueError("no DMD pixel lies behind a lenslet of the mask's rays")
    image = image[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1].astype(np.float32)
    pixel_um = rays.lenslet_spacing_um / geometry.pitch_px
    h, w = geometry.dmd_shape
    translate = ((rows[0] - (h - 1) / 2) * pixel_um, (cols[0] - (w - 1) / 2) * pixel_um)
    return image, {"scale": (pixel_um, pixel_um), "translate": translate}


def mask_layer(mask, rays, name: str, **meta) -> LayerData:
    """An illumination mask shown as the DMD image its mirrors show (2D, in sample um); the 4D mask
    (V, U, T, S) and its rays travel in the metadata for the steps after it; ``rounding`` (metadata
    too) is how its grey levels are quantised on the mirrors ("down" keeps a dose mask's budgets)."""
    image, placement = dmd_image(mask, rays, meta.get("rounding", "nearest"))
    return (image, {"name": name, **placement, "units": ("um", "um"), "axis_labels": ("y", "x"), "colormap": "gray",
                    "contrast_limits": (0.0, 1.0), "blending": "additive",
                    "metadata": {META: {"mask": np.asarray(mask), "rays": rays, "kind": "DMD image", **meta}}}, "image")


def layer_grid(layer):
    """The volume grid of a 3D layer: the one napari-vlfe attached, else the layer's own scale and
    translate (a user's image or labels from any source), or None for a layer of another rank."""
    from napari_vlfe.core.grid import VolumeGrid

    grid = layer.metadata.get(META, {}).get("grid")
    if grid is not None:
        return grid
    if layer.ndim != 3 or np.any(np.asarray(layer.affine.linear_matrix) != np.eye(3)):
        return None
    return VolumeGrid(tuple(layer.data.shape), tuple(float(v) for v in layer.scale),
                      tuple(float(v) for v in layer.translate))


def session_layers(folder) -> list[LayerData]:
    """The layers of a saved session folder: the raw frame (on its lenslet calibration), the z-stack,
    the E/N/O labels (coloured, with the set-up and lenslet grid) and every mask, named after the
    session's source as the steps name them ("z-stack [GUV]"). The masks' DMD images are computed
    here: call it off the GUI thread (seconds for several masks)."""
    from napari_vlfe.core.io.session import load_session

    session = load_session(folder)
    source = session.source
    tag = f" [{source}]" if source else ""
    shared = {"source": source} if source else {}
    layers = []
    if session.raw is not None and session.setup is not None:
        data, kwargs, kind = raw_layer(session.raw, session.setup, source or "raw frame")
        if session.lenslet_grid is not None:
            spacing = session.setup.imaging.lateral_sample_spacing_um  # d = m / M
            kwargs = {**kwargs, **raw_affine_kwargs(session.lenslet_grid, spacing)}
            kwargs["metadata"][META]["lenslet_grid"] = session.lenslet_grid
        kwargs["contrast_limits"] = contrast_range(data)
        layers.append((data, kwargs, kind))
    if session.zstack is not None:
        layers.append((session.zstack, {"name": f"z-stack{tag}", **session.grid.napari_kwargs(),
                                        "contrast_limits": contrast_range(session.zstack),
                                        "metadata": {META: {"grid": session.grid, "kind": "z-stack", **shared}}},
                       "image"))
    if session.labels is not None:
        layers.append((session.labels, class_labels_kwargs(session.grid, f"E/N/O labels{tag}", setup=session.setup,
                                                           lenslet_grid=session.lenslet_grid, **shared), "labels"))
    for name, (mask, rays) in session.masks.items():
        rounding = session.mask_rounding.get(name, "nearest")
        layers.append(mask_layer(mask, rays, name, rounding=rounding, **shared))
    if not layers and session.setup is not None:
        raise ValueError(f"the session in {Path(folder)} holds a set-up only, no volume, labels or masks to show")
    return layers
