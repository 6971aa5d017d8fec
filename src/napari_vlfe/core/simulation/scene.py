"""What a simulation is asked to do: a scene (grid, E/N/O spheres or drawn labels, both optical sides,
the mask) and the optical effects it declares, with their JSON file format.

The effects a scene can declare and their parameters are listed in :data:`EFFECTS`; what each one
models is described in :mod:`napari_vlfe.core.simulation.engine`.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from napari_vlfe.core.grid import VolumeGrid, sphere_coverage
from napari_vlfe.core.illumination.raycast import STRATEGIES
from napari_vlfe.core.io.atomic import write_text_atomic
from napari_vlfe.core.labels import CLASS_CODES
from napari_vlfe.core.optics.rays import RayBundle
from napari_vlfe.core.optics.sampling import OpticalSide

__all__ = ["EFFECTS", "PARAMETER_RANGES", "Sphere", "Effect", "Scene", "scene_labels", "scene_from_dict",
           "scene_to_dict", "load_scene", "save_scene"]

#: effect name -> the parameters it takes, with defaults
EFFECTS = {
    "geometric": {},
    "attenuation": {},
    "diffraction": {"directions_per_pixel": 3},
    "wave_optics": {"directions_per_pixel": 2},
    "scattering": {"extinction_per_um": 0.01, "blur_um_per_um": 0.1},
    "misalignment": {"shift_um": [0.0, 0.0], "scale": 1.0},
    "camera_noise": {"photons_per_unit": 100.0, "read_noise": 2.0},
}


@dataclass(frozen=True)
class Sphere:
    """A labelled sphere of a scene: its centre (z, y, x) and radius in um, its class "E", "N" or "O"."""

    centre_um: tuple[float, float, float]  # (z, y, x)
    radius_um: float
    cls: str = "E"
    transmission: float = 1.0

    def __post_init__(self):
        if (not isinstance(self.centre_um, (tuple, list)) or len(self.centre_um) != 3
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                           for v in self.centre_um)):
            raise ValueError(f"sphere centre_um must be three finite numbers (z, y, x), got {self.centre_um!r}")
        if isinstance(self.radius_um, bool) or not isinstance(self.radius_um, (int, float)) or not (
                self.radius_um > 0 and math.isfinite(self.radius_um)):
            raise ValueError(f"sphere radius_um must be positive, got {self.radius_um!r}")
        if self.cls not in CLASS_CODES:
            raise ValueError(f"sphere cls must be one of {sorted(CLASS_CODES)}, got {self.cls!r}")
        if isinstance(self.transmission, bool) or not isinstance(self.transmission, (int, float)) or not (
                0.0 <= self.transmission <= 1.0):
            raise ValueError(f"sphere transmission must be in [0, 1], got {self.transmission!r}")


#: the range each effect parameter must lie in (beyond being finite)
PARAMETER_RANGES = {
    ("scattering", "extinction_per_um"): (0.0, 10.0),  # 1/um; 10/um extinguishes everything within 0.5 um
    ("scattering", "blur_um_per_um"): (0.0, 10.0),  # um of blur per um of depth
    ("diffraction", "directions_per_pixel"): (1, 16),  # sub-rays per axis over a pixel's cell of directions
    ("wave_optics", "directions_per_pixel"): (1, 8),  # incoherent points per axis across a pixel
    ("misalignment", "scale"): (0.5, 2.0),
    ("misalignment", "shift_um"): (-1e4, 1e4),
    ("camera_noise", "photons_per_unit"): (1e-6, 1e9),
    ("camera_noise", "read_noise"): (0.0, 1e6),
}


def _check_parameter(effect: str, key: str, value, default) -> None:
    """Finite numbers of the default's form (a number, or a list of two), within their range."""
    where = f"effect {effect!r} parameter {key!r}"
    values = value if isinstance(default, list) else [value]
    if isinstance(default, list) and (not isinstance(value, (list, tuple)) or len(value) != len(default)):
        raise ValueError(f"{where} must be a list of {len(default)} numbers, got {value!r}")
    low, high = PARAMETER_RANGES.get((effect, key), (-math.inf, math.inf))
    for v in values:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"{where} must be a finite number, got {v!r}")
        if not low <= v <= high:
            raise ValueError(f"{where} must lie in [{low:g}, {high:g}], got {v!r}")


@dataclass(frozen=True)
class Effect:
    """An optical effect a scene declares (one of :data:`EFFECTS`) and its parameters; the simulator
    does the work of the declared effects alone."""

    name: str
    params: dict = field(default_factory=dict)

    def __post_init__(self):
        if not isinstance(self.name, str) or self.name not in EFFECTS:
            raise ValueError(f"unknown effect {self.name!r}; the simulator knows {sorted(EFFECTS)}")
        if not isinstance(self.params, dict):
            raise ValueError(f"effect {self.name!r}: params must be an object of parameter values, got "
                             f"{type(self.params).__name__}")
        unknown = set(self.params) - set(EFFECTS[self.name])
        if unknown:
            takes = sorted(EFFECTS[self.name]) or "no parameters"
            raise ValueError(f"effect {self.name!r} does not take {sorted(unknown)}; it takes {takes}")
        for key, value in self.params.items():
            _check_parameter(self.name, key, value, EFFECTS[self.name][key])

    def get(self, key):
        return self.params.get(key, EFFECTS[self.name][key])


@dataclass
class Scene:
    """What to simulate. ``mask`` is a strategy name (S1/S2/S3, ray cast on the scene's labels) or an
    array (V, U, T, S) on the illumination side's rays."""

    grid: VolumeGrid
    objects: list
    imaging: OpticalSide
    illumination: OpticalSide
    mask: object = "S2"
    effects: list = field(default_factory=list)
    name: str = "scene"
    labels: np.ndarray | None = None  # a drawn E/N/O volume instead of spheres
    label_transmission: float = 1.0  # transmission of E and N voxels of ``labels``

    def __post_init__(self):
        self.effects = [e if isinstance(e, Effect) else Effect(e) if isinstance(e, str) else Effect(**e)
                        for e in self.effects]
        names = [e.name for e in self.effects]
        if len(set(names)) != len(names):
            raise ValueError(f"an effect is listed twice: {names}")
        if min(self.grid.shape) < 1:
            raise ValueError(f"the scene's volume is empty: grid shape {self.grid.shape}")
        if isinstance(self.mask, str):
            if self.mask not in STRATEGIES:
                raise ValueError(f"mask must be one of {STRATEGIES} or an array, got {self.mask!r}")
        else:
            mask = np.asarray(self.mask)
            if not np.issubdtype(mask.dtype, np.number) or not np.all(np.isfinite(mask)):
                bad = int(np.size(mask) - np.count_nonzero(np.isfinite(mask))) if np.issubdtype(mask.dtype, np.number) else -1
                raise ValueError("the scene's mask must be finite numbers in [0, 1]"
                                 + (f"; {bad} rays are NaN or inf" if bad > 0 else f", got dtype {mask.dtype}"))
            if mask.size and (mask.min() < 0 or mask.max() > 1):
                raise ValueError(f"the scene's mask must lie in [0, 1], got [{mask.min():g}, {mask.max():g}]")
        if not isinstance(self.name, str) or not self.name.strip():
            raise ValueError(f"scene name must be text, got {self.name!r}")

    def effect(self, name: str) -> Effect | None:
        return next((e for e in self.effects if e.name == name), None)

    def rays(self) -> RayBundle:
        return RayBundle.from_side(self.illumination)


def scene_labels(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """(labels uint8, transmission float64) voxel volumes of the scene's spheres.

    Voxels whose centre lies inside a sphere take its class and transmission (a sphere smaller
    than a voxel marks the voxel nearest its centre); where spheres overlap, the later one in the
    list wins (documented order). Spheres may cross the boundary: the part inside the grid is kept.
    """
    if scene.labels is not None:
        labels = np.asarray(scene.labels)
        if labels.shape != scene.grid.shape:
            raise ValueError(f"scene labels have shape {labels.shape}; the grid is {scene.grid.shape}")
        if not 0.0 <= scene.label_transmission <= 1.0:
            raise ValueError(f"label_transmission must be in [0, 1], got {scene.label_transmission}")
        labels = labels.astype(np.uint8)
        return labels, np.where(labels > 0, float(scene.label_transmission), 1.0)
    labels = np.zeros(scene.grid.shape, np.uint8)
    transmission = np.ones(scene.grid.shape, np.float64)
    for sphere in scene.objects:
        region, covered = sphere_coverage(scene.grid, sphere.centre_um, sphere.radius_um, mark_nearest=True)
        inside = covered > 0
        labels[region][inside] = CLASS_CODES[sphere.cls]
        transmission[region][inside] = sphere.transmission
    return labels, transmission



def scene_to_dict(scene: Scene) -> dict:
    """A scene as the JSON object of a ``napari-vlfe/scene`` file (a mask named by its strategy)."""
    from napari_vlfe.core.optics.setup_io import _side_to_dict

    if not isinstance(scene.mask, str):
        raise ValueError("only scenes whose mask is a strategy name can be written as JSON")
    g = scene.grid
    return {"format": "napari-vlfe/scene", "version": 1, "name": scene.name,
            "grid": {"shape": list(g.shape), "spacing_um": list(g.spacing_um), "origin_um": list(g.origin_um)},
            "objects": [{"centre_um": list(o.centre_um), "radius_um": o.radius_um, "class": o.cls,
                         "transmission": o.transmission} for o in scene.objects],
            "imaging": _side_to_dict(scene.imaging), "illumination": _side_to_dict(scene.illumination),
            "mask": scene.mask, "effects": [{"name": e.name, "params": e.params} for e in scene.effects]}


def scene_from_dict(data: dict, source: str = "<scene>") -> Scene:
    """A scene from the JSON object of a ``napari-vlfe/scene`` file; errors name ``source`` and the field."""
    from napari_vlfe.core.optics.setup_io import SetupError, _Collector, _side_from_dict

    if not isinstance(data, dict) or data.get("format") != "napari-vlfe/scene":
        raise ValueError(f"{source}: expected a 'napari-vlfe/scene' JSON object")
    c = _Collector()
    imaging = _side_from_dict(c, c.section(data, "imaging", ""), "imaging")
    illumination = _side_from_dict(c, c.section(data, "illumination", ""), "illumination")
    if c.problems:
        raise SetupError(source, c.problems)
    def need(mapping, key, kind, where):
        if not isinstance(mapping, dict) or key not in mapping:
            raise ValueError(f"{source}: missing field {where}{key!r}")
        value = mapping[key]
        if not isinstance(value, kind) or isinstance(value, bool):
            names = kind.__name__ if isinstance(kind, type) else " or ".join(k.__name__ for k in kind)
            raise ValueError(f"{source}: field {where}{key!r} must be {names}, got {type(value).__name__} {value!r}")
        return value

    g = need(data, "grid", dict, "")
    try:
        grid = VolumeGrid(tuple(need(g, "shape", list, "grid.")), tuple(need(g, "spacing_um", list, "grid.")),
                          tuple(g.get("origin_um", (0, 0, 0))))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{source}: field 'grid': {exc}") from None
    objects = []
    for k, o in enumerate(data.get("objects", []) if isinstance(data.get("objects", []), list) else [None]):
        where = f"objects[{k}]."
        if not isinstance(o, dict):
            raise ValueError(f"{source}: field 'objects' must be a list of objects, item {k} is {type(o).__name__}")
        centre, radius = need(o, "centre_um", list, where), need(o, "radius_um", (int, float), where)
        try:
            objects.append(Sphere(tuple(centre), radius, o.get("class", "E"), o.get("transmission", 1.0)))
        except ValueError as exc:
            raise ValueError(f"{source}: {where[:-1]}: {exc}") from None
    raw_effects = data.get("effects", [])
    if not isinstance(raw_effects, list):
        raise ValueError(f"{source}: field 'effects' must be a list of effect names or objects, got "
                         f"{type(raw_effects).__name__} {raw_effects!r}")
    effects = []
    for k, e in enumerate(raw_effects):
        try:
            effects.append(Effect(need(e, "name", str, f"effects[{k}]."), e.get("params", {}))
                           if isinstance(e, dict) else Effect(e))
        except ValueError as exc:
            raise ValueError(f"{source}: effects[{k}]: {exc}") from None
    try:
        return Scene(grid, objects, imaging, illumination, data.get("mask", "S2"), effects, data.get("name", "scene"))
    except ValueError as exc:
        raise ValueError(f"{source}: {exc}") from None


def safe_stem(name: str) -> str:
    """A file stem from a scene name: letters, digits, '-', '_' and '.' only, no separators or '..',
    never absolute, so outputs stay in the folder they are written to."""
    stem = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in str(name)).strip("._")
    while ".." in stem:
        stem = stem.replace("..", ".")
    return stem[:100] or "scene"


def load_scene(path: str | os.PathLike) -> Scene:
    """Read a ``napari-vlfe/scene`` JSON file (every field checked)."""
    from napari_vlfe.core.optics.setup_io import read_json

    return scene_from_dict(read_json(path, "scene"), str(path))


def save_scene(scene: Scene, path: str | os.PathLike) -> Path:
    """Write a scene as a ``napari-vlfe/scene`` JSON file, atomically."""
    return write_text_atomic(path, json.dumps(scene_to_dict(scene), indent=2, allow_nan=False) + "\n")
