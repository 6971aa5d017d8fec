"""Volumes and time series of volumes as OME-Zarr (NGFF 0.5, through the ``ome-zarr`` package).

A z-stack is written as axes (z, y, x), a series as (t, z, y, x), with each axis's unit (micrometer,
second) and its physical scale in every level's ``coordinateTransformations``, and a pyramid that
halves y and x (never z) per level, so a viewer opens the series lazily at the resolution it shows.
Dask arrays are written block by block (the graph computes into the store; nothing is assembled in
one process). The store is written beside its final name and renamed into place once complete:
readers never see half a store. The writer records each level's shape and the chunks zarr left
out as empty (all fill value); the reader refuses a store whose shape was edited or whose written
chunks are gone, which zarr alone would read as zeros.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from napari_vlfe.core.io.atomic import current_folder, recover_folder, staged_folder

__all__ = ["write_ome_zarr", "read_ome_zarr", "read_ome_zarr_labels", "OmeZarrVolume", "is_ome_zarr"]

SPATIAL_UNIT = "micrometer"
TIME_UNIT = "second"


@dataclass
class OmeZarrVolume:
    """What :func:`read_ome_zarr` returns: the pyramid (full resolution first, lazy dask arrays),
    the axes, each axis's scale at full resolution and unit, and the store's napari-vlfe metadata."""

    levels: list
    axes: tuple[str, ...]
    scale: tuple[float, ...]
    units: tuple[str | None, ...]
    attributes: dict
    translation: tuple[float, ...] | None = None  # level 0's NGFF translation: where voxel 0's centre lies
    labels: tuple[str, ...] = ()  # the NGFF label images in the store's labels group

    @property
    def data(self):
        return self.levels[0]


def _pyramid_factors(shape_yx, levels: int, smallest: int = 64) -> list[int]:
    """Factors 2, 4, ... while the coarsest level keeps at least ``smallest`` pixels a side."""
    factors, factor = [], 2
    while len(factors) < levels and min(shape_yx) // factor >= smallest:
        factors.append(factor)
        factor *= 2
    return factors


def write_ome_zarr(path, data, spacing_um, *, time_interval_s: float | None = None, chunks=None,
                   pyramid_levels: int = 3, name: str = "z-stack", attributes: dict | None = None,
                   overwrite: bool = False, origin_um=None, labels: dict | None = None) -> Path:
    """Write a (Z, Y, X) volume or a (T, Z, Y, X) series as an OME-Zarr store.

    Parameters
    ----------
    path : path-like
        The store (a folder, conventionally ``*.ome.zarr``).
    data : ndarray or dask array, (Z, Y, X) or (T, Z, Y, X)
        A dask array is computed block by block into the store (on the current dask scheduler, a
        ``distributed.Client`` if one is active).
    spacing_um : (dz, dy, dx)
        Voxel size in micrometres.
    time_interval_s : float, optional
        Time between frames (series only); 1 s when not known.
    chunks : tuple, optional
        Chunk shape of the full-resolution level; default one frame's whole volume per chunk.
    pyramid_levels : int
        Extra levels, each halving y and x, as long as the coarsest keeps at least 64 px a side
        (a smaller volume has one level).
    attributes : dict, optional
        JSON-serialisable metadata kept under the store's ``napari_vlfe`` attribute.
    overwrite : bool
        Replace an existing store (else an existing path is an error).
    origin_um : (z0, y0, x0), optional
        Where the centre of voxel (0, 0, 0) lies, um: every level's NGFF ``translation``, so any
        NGFF reader places the volume where napari-vlfe's layers lie (default 0).
    labels : dict, optional
        NGFF label images of the same shape, ``{name: (array, colours)}`` with ``colours`` a
        ``{value: (r, g, b, a)}`` dict (0-255) and optional class names under ``"names"``: written
        under the store's ``labels`` group with ``image-label`` metadata (nearest-neighbour pyramid).

    Returns
    -------
    Path
        The store.
    """
    import dask.array as da
    import zarr
    from ome_zarr.writer import write_image

    # absolute before any task is built: a dask worker elsewhere resolves a relative path against its
    # own folder, and its chunks would land there
    path = Path(os.path.abspath(path))
    ndim = len(data.shape)
    if ndim not in (3, 4):
        raise ValueError(f"data must be (Z, Y, X) or (T, Z, Y, X), got shape {tuple(data.shape)}")
    spacing = tuple(float(v) for v in spacing_um)
    if len(spacing) != 3 or not all(np.isfinite(v) and v > 0 for v in spacing):
        raise ValueError(f"spacing_um must be three positive numbers (dz, dy, dx), got {spacing_um!r}")
    recover_folder(path)  # an earlier write killed between its renames is finished (or undone) first
    if path.exists() and not path.is_dir():
        raise FileExistsError(f"{path} is a file, not an OME-Zarr store: not replacing it")
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")
    axes = "tzyx" if ndim == 4 else "zyx"
    scale = {"z": spacing[0], "y": spacing[1], "x": spacing[2]}
    units = {"z": SPATIAL_UNIT, "y": SPATIAL_UNIT, "x": SPATIAL_UNIT}
    if ndim == 4:
        interval = 1.0 if time_interval_s is None else float(time_interval_s)
        if not (np.isfinite(interval) and interval > 0):
            raise ValueError(f"time_interval_s must be a positive number of seconds, got {time_interval_s!r}")
        scale["t"] = interval
        units["t"] = TIME_UNIT
    origin = (0.0, 0.0, 0.0) if origin_um is None else tuple(float(v) for v in origin_um)
    if len(origin) != 3 or not all(np.isfinite(v) for v in origin):
        raise ValueError(f"origin_um must be three finite numbers (z0, y0, x0) in um, got {origin_um!r}")
    if chunks is None:
        chunks = ((1,) if ndim == 4 else ()) + tuple(int(n) for n in data.shape[-3:])
    array = data if isinstance(data, da.Array) else da.from_array(np.asarray(data), chunks=chunks)
    array = array.rechunk(chunks)
    factors = _pyramid_factors(data.shape[-2:], int(pyramid_levels))
    # each level's chunks: level 0's, cut to the level's own (halved) y and x
    # every chunk written, an all-zero one too: a chunk file missing after the write then means the
    # write did not reach this store (a worker writing elsewhere), never "zarr left it out"
    level_chunks = [{"chunks": tuple(chunks[:-2]) + tuple(max(1, min(c, -(-n // f))) for c, n in
                                                          zip(chunks[-2:], data.shape[-2:])),
                     "config": {"write_empty_chunks": True}}
                    for f in [1] + factors]
    with staged_folder(path) as staging:
        group = zarr.open_group(str(staging), mode="w")
        write_image(array, group, scale_factors=tuple(factors), axes=axes, scale=scale, axes_units=units,
                    name=name, storage_options=level_chunks)
        for label_name, (label_data, colours) in (labels or {}).items():
            _write_label_image(group, str(label_name), label_data, colours, array.shape, chunks, factors, axes,
                               scale, units, level_chunks)
        # what was written, so that a reader can tell a chunk lost later from one zarr left out
        # because it held only the fill value (an all-zero frame), and an edited shape from ours
        written = _written_chunks(staging)
        missing = {level: len(r["empty_chunks"]) for level, r in written.items() if r["empty_chunks"]}
        if missing:
            total = sum(len(list(_chunk_files(staging, lv, meta))) for lv, meta in _levels(staging) if lv in missing)
            raise ValueError(f"{path}: {sum(missing.values())} of {total} chunks of {sorted(missing)} did not reach the "
                             "store: the workers that wrote them see another file system (give a path on one "
                             "they share)")
        group.attrs["napari_vlfe"] = {**dict(attributes or {}), WRITTEN_KEY: written}
        # last: the metadata files are edited in place, after zarr wrote its own attributes
        _translate(staging, ((0.0,) if ndim == 4 else ()) + origin)
    return path


def _write_label_image(group, name, data, colours, shape, chunks, factors, axes, scale, units, level_chunks):
    import dask.array as da
    from ome_zarr.scale import Methods
    from ome_zarr.writer import write_labels

    labels = data if isinstance(data, da.Array) else da.from_array(np.asarray(data), chunks=chunks)
    if tuple(labels.shape) != tuple(shape):
        raise ValueError(f"labels {name!r} have shape {tuple(labels.shape)}; the image is {tuple(shape)}")
    if not np.issubdtype(labels.dtype, np.integer):
        raise ValueError(f"labels {name!r} must be integers, got {labels.dtype}")
    colours = dict(colours)
    names = colours.pop("names", {})
    metadata = {"colors": [{"label-value": int(v), "rgba": [int(c) for c in rgba]} for v, rgba in colours.items()]}
    if names:
        metadata["properties"] = [{"label-value": int(v), "class": str(n)} for v, n in names.items()]
    write_labels(labels.rechunk(chunks), group, name=name, scaler=None, scale_factors=tuple(factors),
                 method=Methods.NEAREST, axes=axes, scale=scale, axes_units=units, storage_options=level_chunks,
                 label_metadata=metadata)


def _multiscale_groups(store: Path) -> list[Path]:
    """The image group and each NGFF label image group in it."""
    groups = [store]
    listing = store / "labels" / "zarr.json"
    if listing.is_file():
        names = json.loads(listing.read_text()).get("attributes", {}).get("ome", {}).get("labels", [])
        groups += [store / "labels" / n for n in names]
    return groups


def _translate(store: Path, origin: tuple[float, ...]) -> None:
    """Add ``origin`` to every level's NGFF translation (ome-zarr writes the levels' own half-voxel
    shifts from a zero origin), in the image and its label images."""
    for group in _multiscale_groups(store):
        meta_path = group / "zarr.json"
        meta = json.loads(meta_path.read_text())
        for multiscale in meta["attributes"]["ome"]["multiscales"]:
            for dataset in multiscale["datasets"]:
                transforms = dataset["coordinateTransformations"]
                shift = next((t for t in transforms if t.get("type") == "translation"), None)
                if shift is None:
                    shift = {"type": "translation", "translation": [0.0] * len(origin)}
                    transforms.append(shift)
                shift["translation"] = [float(a) + float(b) for a, b in zip(shift["translation"], origin)]
        meta_path.write_text(json.dumps(meta, indent=2))


#: the store attribute (under ``napari_vlfe``) recording each level's shape and its empty chunks
WRITTEN_KEY = "written"


def _levels(store: Path) -> list[tuple[str, dict]]:
    """(path, array metadata) of each level of a zarr 3 OME-Zarr image written here, its label
    images' levels included (paths relative to the store)."""

    def read(file: Path) -> dict:
        try:
            return json.loads(file.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(f"{file}: cannot read the store's metadata (corrupt or missing?): {exc}") from None

    levels = []
    for group in _multiscale_groups(store):
        meta = read(group / "zarr.json")
        multiscales = meta.get("attributes", {}).get("ome", {}).get("multiscales", [])
        prefix = group.relative_to(store).as_posix()
        for path in (d["path"] for m in multiscales for d in m.get("datasets", [])):
            level = path if prefix == "." else f"{prefix}/{path}"
            levels.append((level, read(store / level / "zarr.json")))
    return levels


def _chunk_files(store: Path, level: str, meta: dict):
    """Each chunk's grid index and the file zarr keeps it in (default key encoding, "/")."""
    import itertools

    shape = meta["shape"]
    chunk = meta["chunk_grid"]["configuration"]["chunk_shape"]
    counts = [-(-n // c) for n, c in zip(shape, chunk)]
    for index in itertools.product(*(range(n) for n in counts)):
        yield index, store / level / "c" / Path(*(str(i) for i in index))


def _written_chunks(store: Path) -> dict:
    record = {}
    for level, meta in _levels(store):
        encoding = meta.get("chunk_key_encoding", {})
        if encoding.get("name") != "default" or encoding.get("configuration", {}).get("separator", "/") != "/":
            continue  # not zarr's default layout: nothing recorded, nothing checked
        empty = [list(index) for index, file in _chunk_files(store, level, meta) if not file.is_file()]
        record[level] = {"shape": list(meta["shape"]), "empty_chunks": empty}
    return record


def _check_written(store: Path, attributes: dict) -> None:
    """Refuse a store whose arrays are not what its writer recorded: a shape edited since, or a
    chunk the writer wrote that is gone (zarr would read it as the fill value, 0, silently)."""
    record = attributes.get(WRITTEN_KEY)
    if not isinstance(record, dict):
        return  # written by another tool or an older napari-vlfe: nothing to check against
    levels = dict(_levels(store))
    for level, expected in record.items():
        meta = levels.get(level)
        if meta is None:
            raise ValueError(f"{store}: level {level!r} is missing (the writer wrote it)")
        if list(meta["shape"]) != list(expected["shape"]):
            raise ValueError(f"{store}: level {level!r} has shape {meta['shape']}, but {expected['shape']} was "
                             "written; the store was changed since (frames beyond the written ones would read as 0)")
        empty = {tuple(index) for index in expected["empty_chunks"]}
        for index, file in _chunk_files(store, level, meta):
            if index not in empty and not file.is_file():
                where = f" (frame {index[0]})" if len(index) == 4 else ""
                raise ValueError(f"{store}: chunk {'/'.join(map(str, index))} of level {level!r}{where} is missing; "
                                 "the writer wrote it, so the store is damaged (it would read as 0)")


def is_ome_zarr(path) -> bool:
    """True for a folder holding an OME-Zarr image (``multiscales`` in its zarr attributes)."""
    attributes = _attributes(current_folder(path))
    # NGFF 0.5 keeps the image metadata under "ome", 0.4 at the top
    return "multiscales" in attributes.get("ome", {}) or "multiscales" in attributes


def _attributes(path) -> dict:
    """A zarr group's attributes from its metadata file (zarr 3 ``zarr.json`` or zarr 2 ``.zattrs``),
    without opening the store; {} where there is none or it cannot be read."""
    import json

    path = Path(path)
    for name, key in (("zarr.json", "attributes"), (".zattrs", None)):
        candidate = path / name
        if candidate.is_file():
            try:
                meta = json.loads(candidate.read_text())
            except (OSError, ValueError):
                return {}
            found = meta.get(key, {}) if key else meta
            return found if isinstance(found, dict) else {}
    return {}


def read_ome_zarr(path) -> OmeZarrVolume:
    """Open an OME-Zarr image lazily (``ome-zarr``'s reader): every pyramid level as a dask array.

    Raises
    ------
    ValueError
        When the path holds no OME-Zarr image.
    """
    from ome_zarr.io import parse_url
    from ome_zarr.reader import Multiscales, Reader

    # a store an overwrite killed between its renames is read where it lies, never moved by a reader
    path = current_folder(path)
    try:
        location = parse_url(str(path), mode="r")
        if location is None:
            raise ValueError(f"{path} is not an OME-Zarr store")
        nodes = [node for node in Reader(location)() if node.load(Multiscales) is not None]
    except json.JSONDecodeError as exc:  # a ValueError, but one that names no file
        raise ValueError(f"{path}: cannot read the OME-Zarr store (corrupt metadata: {exc})") from None
    except ValueError:
        raise
    except MemoryError:
        raise  # too large for this machine, not corrupt
    except Exception as exc:  # zarr and ome-zarr raise many types for unreadable metadata
        raise ValueError(f"{path}: cannot read the OME-Zarr store (corrupt metadata?): {exc}") from exc
    if not nodes:
        raise ValueError(f"{path} holds no OME-Zarr image (no multiscales)")
    node = nodes[0]
    meta = node.metadata
    axes = tuple(a["name"] if isinstance(a, dict) else str(a) for a in meta.get("axes", []))
    units = tuple(a.get("unit") if isinstance(a, dict) else None for a in meta.get("axes", []))
    transforms = meta.get("coordinateTransformations", [[]])[0]
    scale = next((tuple(float(v) for v in t["scale"]) for t in transforms if t.get("type") == "scale"),
                 (1.0,) * len(axes))
    translation = next((tuple(float(v) for v in t["translation"]) for t in transforms
                        if t.get("type") == "translation"), None)
    import zarr

    try:
        attributes = dict(zarr.open_group(str(path), mode="r").attrs.get("napari_vlfe", {}))
        _check_written(path, attributes)
        label_names = tuple(p.relative_to(path / "labels").as_posix() for p in _multiscale_groups(path)[1:])
    except (ValueError, MemoryError):
        raise  # ours name the store and the chunk; JSONDecodeError is one too, and says where
    except Exception as exc:  # zarr raises many types for unreadable metadata
        raise ValueError(f"{path}: cannot read the OME-Zarr store (corrupt metadata?): {exc}") from exc
    attributes.pop(WRITTEN_KEY, None)
    return OmeZarrVolume(list(node.data), axes, scale, units, attributes, translation, label_names)


def read_ome_zarr_labels(path, name: str):
    """An NGFF label image of an OME-Zarr store: (full-resolution dask array, its ``image-label``
    metadata). The store is checked as :func:`read_ome_zarr` checks it."""
    import dask.array as da
    import zarr

    volume = read_ome_zarr(path)
    if name not in volume.labels:
        raise ValueError(f"{path} has no label image {name!r} (it has {list(volume.labels) or 'none'})")
    store = current_folder(path)
    meta = json.loads((store / "labels" / name / "zarr.json").read_text())["attributes"]["ome"]
    first = str(meta["multiscales"][0]["datasets"][0]["path"])
    group = zarr.open_group(str(store / "labels" / name), mode="r")
    return da.from_zarr(group[first]), dict(meta.get("image-label", {}))
