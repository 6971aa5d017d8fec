"""npe2 reader: a raw light-field frame (TIFF/PNG) with its optics metadata beside it, a saved session
folder, or a z-stack / time series napari-vlfe wrote as OME-Zarr (opened lazily, as a multiscale image).

Returns the raw frame as an Image layer scaled to sample space (sensor pixel pitch / M, in um);
the set-up, and the white and dark frames when found, travel in the layer's metadata so that the
calibration widget can pick them up. Files without light-field metadata beside them are left to
other readers (``None``).

What the manifest claims: napari chooses readers by file name alone and asks the user whenever
two match, so the plugin claims no ``*.tif`` or ``*.png`` (a plain TIFF opens with napari's own
reader, no question). A raw frame is opened through the metadata beside it (``setup.json``,
napari-LF's ``metadata.txt``, an ``.lfc``: the frames in that folder) or through the workspace's
file field (step 1); a session through its ``session.json`` or its folder. Folders (a session, the project's OME-Zarr) are claimed as folders: npe2 offers
a folder to every reader that accepts folders, whatever its name.
"""

from __future__ import annotations

from pathlib import Path

from napari_vlfe.core.imaging.raw_io import RAW_SUFFIXES


def _has_metadata(path: Path) -> bool:
    folder = path.parent
    return (folder / "setup.json").is_file() or (folder / "metadata.txt").is_file() or any(folder.glob("*.lfc"))


_METADATA_NAMES = ("setup.json", "metadata.txt")
_CALIBRATION_HINTS = ("dark", "radiometry", "white", "flat")


def _frames_beside(metadata: Path) -> list[Path]:
    """The raw light-field frames in a metadata file's folder (calibration frames left out)."""
    return sorted(p for p in metadata.parent.iterdir()
                  if p.is_file() and p.suffix.lower() in RAW_SUFFIXES
                  and not any(hint in p.name.lower() for hint in _CALIBRATION_HINTS))


def get_reader(path):
    if isinstance(path, list):
        if len(path) != 1:
            return None
        path = path[0]
    path = Path(path)
    from napari_vlfe.core.io.session import is_session

    if is_session(path):
        return read_session
    if path.name == "session.json" and is_session(path.parent):
        return read_session
    if path.is_file() and (path.name.lower() in _METADATA_NAMES or path.suffix.lower() == ".lfc"):
        return read_frames_beside if _frames_beside(path) else None
    from napari_vlfe.core.io.ome_zarr import is_ome_zarr

    if is_ome_zarr(path) and _written_here(path):
        return read_volume_zarr
    if path.suffix.lower() not in RAW_SUFFIXES or not path.is_file() or not _has_metadata(path):
        return None
    lowered = path.name.lower()
    if any(hint in lowered for hint in _CALIBRATION_HINTS):
        return None  # calibration frames are opened with their light field, not alone
    return read_raw_lightfield


def read_frames_beside(path):
    """Every raw light-field frame beside a metadata file, each with its set-up and calibration frames."""
    if isinstance(path, list):
        path = path[0]
    layers = []
    for frame in _frames_beside(Path(path)):
        layers.extend(read_raw_lightfield(str(frame)))
    return layers


def read_raw_lightfield(path):
    from napari_vlfe._layers import raw_layer
    from napari_vlfe.core.imaging.pipeline import open_raw_lightfield

    if isinstance(path, list):
        path = path[0]
    sample = open_raw_lightfield(path)
    return [raw_layer(sample.raw, sample.setup, Path(path).stem, white=sample.white, dark=sample.dark,
                      path=str(sample.source))]


def read_session(path):
    from napari_vlfe._layers import session_layers

    if isinstance(path, list):
        path = path[0]
    path = Path(path)
    return session_layers(path.parent if path.name == "session.json" else path)


def _written_here(path: Path) -> bool:
    """OME-Zarr stores napari-vlfe wrote (they carry its attributes); others are left to their readers."""
    from napari_vlfe.core.io.ome_zarr import _attributes

    return "napari_vlfe" in _attributes(path)


def read_volume_zarr(path):
    """The store's pyramid as one lazy multiscale Image layer, scaled in its units (um, s)."""
    from napari_vlfe.core.io.ome_zarr import read_ome_zarr

    if isinstance(path, list):
        path = path[0]
    volume = read_ome_zarr(path)
    # the NGFF translation (where any NGFF reader puts the volume); stores written before it held
    # the origin have it only in napari-vlfe's attributes
    translate = volume.translation if volume.translation is not None and any(volume.translation) else None
    origin = volume.attributes.get("origin_um")
    if translate is None and origin is not None and len(origin) == 3:
        translate = ((0.0,) if len(volume.axes) == 4 else ()) + tuple(float(v) for v in origin)
    kwargs = {"name": Path(path).name.split(".")[0], "scale": volume.scale, "axis_labels": volume.axes,
              "units": tuple(u or "pixel" for u in volume.units), "multiscale": len(volume.levels) > 1,
              "metadata": {"napari_vlfe": {"ome_zarr": str(path), **volume.attributes}}}
    if translate is not None:
        kwargs["translate"] = translate
    data = volume.levels if len(volume.levels) > 1 else volume.levels[0]
    return [(data, kwargs, "image")]
