"""A working session in one folder: set-up, lenslet calibration, E/N/O labels and masks.

``session.json`` indexes the files; every file is written atomically (temporary file, then
rename), ``session.json`` last, so an interrupted save leaves the previous session readable.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from napari_vlfe.core.grid import VolumeGrid
from napari_vlfe.core.imaging.calibration import LensletGrid, load_lenslet_grid, save_lenslet_grid
from napari_vlfe.core.io.atomic import atomic_path, write_text_atomic
from napari_vlfe.core.optics.rays import RayBundle
from napari_vlfe.core.optics.sampling import OpticalSetup
from napari_vlfe.core.optics.setup_io import load_setup, save_setup

__all__ = ["Session", "save_session", "load_session", "is_session"]

FORMAT = "napari-vlfe/session"


@dataclass
class Session:
    setup: OpticalSetup | None = None
    lenslet_grid: LensletGrid | None = None
    labels: np.ndarray | None = None
    grid: VolumeGrid | None = None
    masks: dict = field(default_factory=dict)  # name -> (mask (V, U, T, S), RayBundle)


def is_session(path: str | os.PathLike) -> bool:
    path = Path(path)
    return path.is_dir() and (path / "session.json").is_file()


def save_session(session: Session, folder: str | os.PathLike) -> Path:
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    index: dict = {"format": FORMAT, "version": 1, "masks": {}}
    if session.setup is not None:
        save_setup(session.setup, folder / "setup.json")
        index["setup"] = "setup.json"
    if session.lenslet_grid is not None:
        save_lenslet_grid(session.lenslet_grid, folder / "lenslet_grid.json")
        index["lenslet_grid"] = "lenslet_grid.json"
    if session.labels is not None:
        if session.grid is None or tuple(session.labels.shape) != session.grid.shape:
            raise ValueError("labels need the volume grid they were drawn on")
        with atomic_path(folder / "labels.npy") as tmp:
            np.save(tmp, np.asarray(session.labels, np.uint8))
        index["labels"] = "labels.npy"
        index["grid"] = {"shape": session.grid.shape, "spacing_um": session.grid.spacing_um,
                         "origin_um": session.grid.origin_um}
    for name, (mask, rays) in session.masks.items():
        safe = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in name)
        with atomic_path(folder / f"mask_{safe}.npy") as tmp:
            np.save(tmp, np.asarray(mask, np.float32))
        side_file = f"mask_{safe}_side.json"
        save_setup(OpticalSetup(rays.side), folder / side_file)
        index["masks"][name] = {"file": f"mask_{safe}.npy", "side": side_file,
                                "rays": [rays.n_directions, rays.n_t, rays.n_s]}
    return write_text_atomic(folder / "session.json", json.dumps(index, indent=2) + "\n")


def load_session(folder: str | os.PathLike) -> Session:
    folder = Path(folder)
    try:
        index = json.loads((folder / "session.json").read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileNotFoundError(f"no session.json in {folder}") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{folder / 'session.json'} is not valid JSON: {exc.msg}") from None
    if index.get("format") != FORMAT:
        raise ValueError(f"{folder}: expected a {FORMAT!r} session, got {index.get('format')!r}")
    session = Session()
    if "setup" in index:
        session.setup = load_setup(folder / index["setup"])
    if "lenslet_grid" in index:
        session.lenslet_grid = load_lenslet_grid(folder / index["lenslet_grid"])
    if "labels" in index:
        session.labels = np.load(folder / index["labels"], allow_pickle=False)
        g = index["grid"]
        session.grid = VolumeGrid(tuple(g["shape"]), tuple(g["spacing_um"]), tuple(g["origin_um"]))
    for name, entry in index.get("masks", {}).items():
        side = load_setup(folder / entry["side"]).imaging
        n, t, s = entry["rays"]
        rays = RayBundle(side, n, t, s)
        mask = np.load(folder / entry["file"], allow_pickle=False)
        if mask.shape != rays.shape:
            raise ValueError(f"mask {name!r} has shape {mask.shape}, its rays {rays.shape}")
        session.masks[name] = (mask, rays)
    return session
