"""A working session in one folder: set-up, lenslet calibration, z-stack, E/N/O labels and masks.

Atomic as a set: a save writes every file into a fresh generation folder
(``.generations/<id>/``, staged and swapped in whole by :func:`~napari_vlfe.core.io.atomic.staged_folder`),
then makes it current by replacing ``session.json`` (the pointer) in one atomic rename. A save killed at any moment leaves the previous session whole: either the old
pointer and the old generation, or the new pointer and the complete new generation. Generations
no pointer names (the previous one, or one a killed save left behind) and stray temporary files
are removed by the next save. Loading validates every file against the index and names the file
and the field of any problem; pickles are never loaded.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from napari_vlfe.core.grid import VolumeGrid
from napari_vlfe.core.imaging.calibration import LensletGrid, load_lenslet_grid, save_lenslet_grid
from napari_vlfe.core.io.atomic import staged_folder, write_text_atomic
from napari_vlfe.core.labels import check_labels
from napari_vlfe.core.optics.rays import RayBundle
from napari_vlfe.core.optics.sampling import OpticalSetup
from napari_vlfe.core.optics.setup_io import load_setup, save_setup

__all__ = ["Session", "SessionError", "save_session", "load_session", "is_session"]

FORMAT = "napari-vlfe/session"
VERSION = 2  # 1: files beside session.json (still read); 2: files in the generation session.json names
GENERATIONS = ".generations"
ROUNDINGS = ("nearest", "down")  # a mask's grey levels on the mirrors (device.frames.mask_to_dmd_frames)


class SessionError(ValueError):
    """A session folder or one of its files is invalid; the message names the file and the field."""


@dataclass
class Session:
    """What a session folder holds: the set-up, the lenslet calibration, the E/N/O labels and the
    z-stack they were drawn on (both on ``grid``), and masks by name (each with its rays)."""

    setup: OpticalSetup | None = None
    lenslet_grid: LensletGrid | None = None
    labels: np.ndarray | None = None
    grid: VolumeGrid | None = None
    masks: dict = field(default_factory=dict)  # name -> (mask (V, U, T, S), RayBundle)
    zstack: np.ndarray | None = None  # the volume the labels were drawn on, on ``grid``
    #: the name of the sample the work came from (its layers are named after it: "z-stack [GUV]")
    source: str | None = None
    #: the raw light-field frame (2D, camera pixels), calibrated by ``lenslet_grid``
    raw: np.ndarray | None = None
    #: how each mask's grey levels are quantised on the mirrors ("down" keeps a dose mask's budgets);
    #: a mask not named here is rounded to the nearest level
    mask_rounding: dict = field(default_factory=dict)


def is_session(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a session folder (a folder with ``session.json``)."""
    path = Path(path)
    return path.is_dir() and (path / "session.json").is_file()


def _on_grid(volume, grid: VolumeGrid | None, no_grid: str, subject: str) -> np.ndarray:
    """``volume`` as an array on ``grid`` (the labels and the z-stack share the session's grid);
    ``no_grid`` is the message without a grid, ``subject`` starts the one of a wrong shape."""
    volume = np.asarray(volume)
    if grid is None:
        raise SessionError(f"{no_grid} (Session.grid)")
    if volume.shape != grid.shape:
        raise SessionError(f"{subject} shape {volume.shape}; the volume grid is {grid.shape}")
    return volume


def _checked_labels(labels, grid: VolumeGrid | None) -> np.ndarray:
    labels = _on_grid(labels, grid, "labels need the volume grid they were drawn on", "labels have")
    try:
        return check_labels(labels, grid)
    except ValueError as exc:
        raise SessionError(str(exc)) from exc


def _checked_zstack(zstack, grid: VolumeGrid | None) -> np.ndarray:
    zstack = _on_grid(zstack, grid, "a z-stack needs its volume grid", "the z-stack has")
    if not np.issubdtype(zstack.dtype, np.number) or not np.all(np.isfinite(zstack)):
        raise SessionError("the z-stack must be finite numbers")
    return zstack.astype(np.float32)


def _checked_mask(name: str, mask, rays) -> np.ndarray:
    if not isinstance(rays, RayBundle):
        raise SessionError(f"mask {name!r}: its rays must be a RayBundle, got {type(rays).__name__}")
    mask = np.asarray(mask)
    if mask.shape != rays.shape:
        raise SessionError(f"mask {name!r} has shape {mask.shape}; its rays are {rays.shape} (V, U, T, S)")
    if not np.issubdtype(mask.dtype, np.number) or not np.all(np.isfinite(mask)):
        raise SessionError(f"mask {name!r} must be finite numbers")
    if mask.size and (mask.min() < 0 or mask.max() > 1):
        raise SessionError(f"mask {name!r} must lie in [0, 1], got [{mask.min():g}, {mask.max():g}]")
    return mask.astype(np.float32)


def _checked_raw(raw) -> np.ndarray:
    raw = np.asarray(raw)
    if raw.ndim != 2 or not np.issubdtype(raw.dtype, np.number) or not np.all(np.isfinite(raw)):
        raise SessionError(f"the raw frame must be a 2D array of finite numbers, got shape {raw.shape}, {raw.dtype}")
    return raw


def _stem(name: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in name)[:80] or "mask"


def _clean(folder: Path, keep: str | None) -> None:
    """Remove generations no pointer names and temporary files of interrupted writes."""
    generations = folder / GENERATIONS
    if generations.is_dir():
        for child in generations.iterdir():
            if child.name != keep:
                shutil.rmtree(child, ignore_errors=True)
    for stale in folder.glob(".session-*.json"):
        stale.unlink(missing_ok=True)


def _current_generation(folder: Path) -> str | None:
    try:
        index = json.loads((folder / "session.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return index.get("generation") if isinstance(index, dict) else None


def save_session(session: Session, folder: str | os.PathLike) -> Path:
    """Write a session into ``folder`` as one atomic set (see the module docstring); returns the
    path of ``session.json``. Everything is validated before the first file is written."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise SessionError(f"{folder} exists and is not a folder")
    labels = None if session.labels is None else _checked_labels(session.labels, session.grid)
    zstack = None if session.zstack is None else _checked_zstack(session.zstack, session.grid)
    masks = {str(name): (_checked_mask(str(name), mask, rays), rays) for name, (mask, rays) in session.masks.items()}
    raw = None if session.raw is None else _checked_raw(session.raw)
    if session.source is not None and not isinstance(session.source, str):
        raise SessionError(f"Session.source must be a name (str), got {type(session.source).__name__}")
    rounding = {str(name): value for name, value in session.mask_rounding.items()}
    for name, value in rounding.items():
        if name not in masks or value not in ROUNDINGS:
            raise SessionError(f"Session.mask_rounding[{name!r}] must name a mask and be one of {ROUNDINGS}, "
                               f"got {value!r}")
    stems = [_stem(name) for name in masks]
    if len(set(stems)) != len(stems):
        raise SessionError(f"mask names {sorted(masks)} give the same file name twice; rename one")
    folder.mkdir(parents=True, exist_ok=True)
    _clean(folder, keep=_current_generation(folder))  # what an interrupted save left behind
    generation = uuid.uuid4().hex
    index: dict = {"format": FORMAT, "version": VERSION, "generation": generation, "masks": {}}
    # the generation is one staged folder (the project's one folder scheme); the pointer, written
    # after it is whole and on disk, makes it current
    with staged_folder(folder / GENERATIONS / generation) as target:
        if session.setup is not None:
            save_setup(session.setup, target / "setup.json")
            index["setup"] = "setup.json"
        if session.lenslet_grid is not None:
            save_lenslet_grid(session.lenslet_grid, target / "lenslet_grid.json")
            index["lenslet_grid"] = "lenslet_grid.json"
        for key, volume in (("labels", labels), ("zstack", zstack)):
            if volume is not None:
                np.save(target / f"{key}.npy", volume)
                index[key] = f"{key}.npy"
                g = session.grid
                index["grid"] = {"shape": list(g.shape), "spacing_um": list(g.spacing_um),
                                 "origin_um": list(g.origin_um)}
        if raw is not None:
            np.save(target / "raw.npy", raw)
            index["raw"] = "raw.npy"
        if session.source is not None:
            index["source"] = session.source
        for (name, (mask, rays)), stem in zip(masks.items(), stems):
            np.save(target / f"mask_{stem}.npy", mask)
            save_setup(OpticalSetup(rays.side), target / f"mask_{stem}_side.json")
            index["masks"][name] = {"file": f"mask_{stem}.npy", "side": f"mask_{stem}_side.json",
                                    "rays": [rays.n_directions, rays.n_t, rays.n_s],
                                    "rounding": rounding.get(name, "nearest")}
    pointer = write_text_atomic(folder / "session.json", json.dumps(index, indent=2, allow_nan=False) + "\n")
    _clean(folder, keep=generation)
    return pointer


def _field(index: dict, key: str, kind: type, source: Path):
    value = index.get(key)
    if not isinstance(value, kind):
        raise SessionError(f"{source}: field {key!r} must be {kind.__name__}, got {type(value).__name__}")
    return value


def _load_array(path: Path) -> np.ndarray:
    try:
        return np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise SessionError(f"{path}: file missing") from None
    except ValueError as exc:  # truncated, corrupt, or a pickled object array
        raise SessionError(f"{path}: not a readable numpy array ({exc})") from None
    except OSError as exc:
        raise SessionError(f"{path}: cannot be read ({exc})") from None


def load_session(folder: str | os.PathLike) -> Session:
    """Read a session folder; every file is checked against the index (shapes, classes, rays)."""
    folder = Path(folder)
    pointer = folder / "session.json"
    try:
        index = json.loads(pointer.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileNotFoundError(f"no session.json in {folder}") from None
    except UnicodeDecodeError:
        raise SessionError(f"{pointer}: not UTF-8 text") from None
    except json.JSONDecodeError as exc:
        raise SessionError(f"{pointer} is not valid JSON: {exc.msg}") from None
    if not isinstance(index, dict) or index.get("format") != FORMAT:
        got = index.get("format") if isinstance(index, dict) else type(index).__name__
        raise SessionError(f"{pointer}: expected a {FORMAT!r} session, got {got!r}")
    version = index.get("version")
    if version == 1:
        base = folder
    elif version == VERSION:
        generation = _field(index, "generation", str, pointer)
        if not generation.isalnum():
            raise SessionError(f"{pointer}: field 'generation' must be a folder name, got {generation!r}")
        base = folder / GENERATIONS / generation
        if not base.is_dir():
            raise SessionError(f"{pointer}: its generation folder {base} is missing")
    else:
        raise SessionError(f"{pointer}: field 'version' must be 1 or {VERSION}, got {version!r}")

    def member(key: str, entry: dict = index) -> Path:
        name = _field(entry, key, str, pointer)
        path = base / name
        if Path(name).name != name:
            raise SessionError(f"{pointer}: field {key!r} must be a file name in the session, got {name!r}")
        return path

    session = Session()
    if "setup" in index:
        session.setup = load_setup(member("setup"))
    if "lenslet_grid" in index:
        session.lenslet_grid = load_lenslet_grid(member("lenslet_grid"))
    if "labels" in index or "zstack" in index:
        g = _field(index, "grid", dict, pointer)
        try:
            grid = VolumeGrid(tuple(g["shape"]), tuple(g["spacing_um"]), tuple(g["origin_um"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise SessionError(f"{pointer}: field 'grid' is invalid ({exc})") from None
        for key, check in (("labels", _checked_labels), ("zstack", _checked_zstack)):
            if key in index:
                path = member(key)
                try:
                    setattr(session, key, check(_load_array(path), grid))
                except SessionError as exc:
                    raise SessionError(f"{path}: {exc}") from None
        session.grid = grid
    if "raw" in index:
        path = member("raw")
        try:
            session.raw = _checked_raw(_load_array(path))
        except SessionError as exc:
            raise SessionError(f"{path}: {exc}") from None
    if "source" in index:
        session.source = _field(index, "source", str, pointer)
    masks = index.get("masks", {})
    if not isinstance(masks, dict):
        raise SessionError(f"{pointer}: field 'masks' must be an object")
    for name, entry in masks.items():
        if not isinstance(entry, dict):
            raise SessionError(f"{pointer}: mask {name!r} must be an object")
        side = load_setup(member("side", entry)).imaging
        shape = entry.get("rays")
        if (not isinstance(shape, list) or len(shape) != 3
                or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in shape)):
            raise SessionError(f"{pointer}: mask {name!r} field 'rays' must be three positive integers, got {shape!r}")
        rays = RayBundle(side, *shape)
        path = member("file", entry)
        try:
            session.masks[name] = (_checked_mask(name, _load_array(path), rays), rays)
        except SessionError as exc:
            raise SessionError(f"{path}: {exc}") from None
        rounding = entry.get("rounding", "nearest")  # version 1 and early 2: rounded to the nearest level
        if rounding not in ROUNDINGS:
            raise SessionError(f"{pointer}: mask {name!r} field 'rounding' must be one of {ROUNDINGS}, got {rounding!r}")
        if rounding != "nearest":
            session.mask_rounding[name] = rounding
    return session
