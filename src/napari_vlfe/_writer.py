"""npe2 writers: volumes as OME-TIFF with physical sizes; masks as DMD-ready frames (PNG or TIFF)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from napari_vlfe._layers import META


def write_volume(path: str, data, meta: dict) -> list[str]:
    """A 3D image layer on a volume grid -> OME-TIFF (PhysicalSize in um)."""
    from napari_vlfe.core.grid import Volume, VolumeGrid
    from napari_vlfe.core.io.volume_io import write_ome_tiff

    data = np.asarray(data)
    if data.ndim != 3:
        raise ValueError(f"only 3D volumes are written as OME-TIFF, got shape {data.shape}")
    grid = meta.get("metadata", {}).get(META, {}).get("grid")
    if grid is None:
        scale = tuple(meta.get("scale", (1.0, 1.0, 1.0)))
        translate = tuple(meta.get("translate", (0.0, 0.0, 0.0)))
        grid = VolumeGrid(data.shape, scale, translate)
    target = path if str(path).lower().endswith((".ome.tif", ".ome.tiff")) else str(Path(path).with_suffix("")) + ".ome.tif"
    write_ome_tiff(Volume(data, grid, meta.get("name", "volume")), target, meta.get("name"))
    return [target]


def write_dmd_frames(path: str, data, meta: dict) -> list[str]:
    """A mask layer (its 4D mask (V, U, T, S)) -> DMD frames through MLA2 (PNG: one file per frame; TIFF: a stack)."""
    from napari_vlfe.device.frames import mask_to_dmd_frames, save_frames

    info = meta.get("metadata", {}).get(META, {})
    rays = info.get("rays")
    if rays is None:
        raise ValueError("the layer is not an illumination mask (no ray geometry in its metadata)")
    # a mask layer shows the DMD image; the 4D mask it stands for is in its metadata
    mask = info.get("mask", data)
    # the layer says how its grey levels go onto the mirrors: "down" for a dose mask, whose budgets
    # rounding to nearest could break
    rounding = info.get("rounding", "nearest")
    frames, exposures_us = mask_to_dmd_frames(np.asarray(mask, dtype=np.float32), rays, rounding=rounding)
    target = Path(path)
    if target.suffix.lower() in (".tif", ".tiff"):
        import json

        from napari_vlfe.core.io.atomic import write_text_atomic
        from napari_vlfe.core.io.volume_io import write_tiff

        write_tiff(target, frames.astype(np.uint8) * 255, "QYX")
        # the stack's exposures beside it, as the PNG sequence has them: without them bit planes
        # are not grey levels
        index = target.with_name(target.stem + "_sequence.json")
        write_text_atomic(index, json.dumps({"frames": [target.name], "n_frames": int(frames.shape[0]),
                                             "shape": list(frames.shape[1:]), "rounding": rounding,
                                             "exposures_us": [int(e) for e in exposures_us]}, indent=2) + "\n")
        return [str(target), str(index)]
    return [str(p) for p in save_frames(frames, target.parent, prefix=target.stem, exposures_us=exposures_us.tolist())]
