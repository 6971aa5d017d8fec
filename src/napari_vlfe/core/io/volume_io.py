"""Writing and reading volumes as OME-TIFF with physical sizes (um), atomically."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from napari_vlfe.core.grid import Volume, VolumeGrid
from napari_vlfe.core.io.atomic import atomic_path

__all__ = ["write_tiff", "write_ome_tiff", "read_ome_tiff"]


def write_tiff(path: str | os.PathLike, data, axes: str | None = None) -> Path:
    """A plain (non-OME) TIFF of any array, written atomically; ``axes`` (e.g. "ZYX") is stored."""
    import tifffile

    metadata = {"axes": axes} if axes else None
    with atomic_path(path) as tmp:
        tifffile.imwrite(tmp, np.asarray(data), metadata=metadata, photometric="minisblack")
    return Path(path)


def write_ome_tiff(volume: Volume, path: str | os.PathLike, name: str | None = None) -> Path:
    """Write a (Z, Y, X) volume as OME-TIFF with ``PhysicalSize{X,Y,Z}`` in um and the grid origin."""
    import tifffile

    data = np.asarray(volume.data)
    if data.ndim != 3:
        raise ValueError(f"volume must be 3D (Z, Y, X), got shape {data.shape}")
    if data.dtype == np.float64:
        data = data.astype(np.float32)
    dz, dy, dx = volume.grid.spacing_um
    z0, y0, x0 = volume.grid.origin_um
    metadata = {
        "axes": "ZYX",
        "PhysicalSizeX": dx, "PhysicalSizeXUnit": "µm",
        "PhysicalSizeY": dy, "PhysicalSizeYUnit": "µm",
        "PhysicalSizeZ": dz, "PhysicalSizeZUnit": "µm",
        "Name": name or volume.kind,
        "Plane": {"PositionZ": [float(z0 + k * dz) for k in range(data.shape[0])],
                  "PositionZUnit": ["µm"] * data.shape[0],
                  "PositionY": [float(y0)] * data.shape[0], "PositionYUnit": ["µm"] * data.shape[0],
                  "PositionX": [float(x0)] * data.shape[0], "PositionXUnit": ["µm"] * data.shape[0]},
    }
    with atomic_path(path) as tmp:
        # tifffile chooses OME from the suffix; the temporary name keeps ".tif"
        tifffile.imwrite(tmp, data, ome=True, metadata=metadata, photometric="minisblack")
    return Path(path)


def read_ome_tiff(path: str | os.PathLike) -> Volume:
    """Read a volume written by :func:`write_ome_tiff` (spacing and origin from the OME metadata)."""
    import tifffile

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"volume file not found: {path}")
    try:
        with tifffile.TiffFile(path) as tif:
            data = tif.asarray()
            ome = tif.ome_metadata
    except MemoryError:
        raise  # too large for this machine, not corrupt
    except Exception as exc:
        raise ValueError(f"{path.name}: cannot read OME-TIFF (truncated or corrupt?): {exc}") from exc
    if data.ndim != 3:
        raise ValueError(f"{path.name}: expected a (Z, Y, X) volume, got shape {data.shape}")
    if not ome:
        raise ValueError(f"{path.name}: no OME metadata; physical sizes unknown")
    from xml.etree import ElementTree

    root = ElementTree.fromstring(ome)
    pixels = next(el for el in root.iter() if el.tag.endswith("Pixels"))
    spacing = tuple(float(pixels.get(f"PhysicalSize{a}", 1.0)) for a in "ZYX")
    planes = [el for el in pixels if el.tag.endswith("Plane")]
    origin = (0.0, 0.0, 0.0)
    if planes:
        origin = tuple(float(planes[0].get(f"Position{a}", 0.0)) for a in "ZYX")
    return Volume(data, VolumeGrid(data.shape, spacing, origin), kind=root.find(".//{*}Image").get("Name", "volume"))
