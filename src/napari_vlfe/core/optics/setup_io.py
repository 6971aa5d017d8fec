"""Reading and writing optical set-ups.

Two formats:

* the project's own JSON (``format: "napari-vlfe/setup"``), both sides, every dimensional value
  written with its unit: ``{"value": 100, "unit": "um"}`` or the string ``"100 um"``;
* napari-LF's ``metadata.txt`` (JSON with a ``calibrate`` section), imaging side only.

Loading collects *every* missing or invalid field and raises one :class:`SetupError` naming them
all, so a user fixes a file in one pass.
"""

from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from napari_vlfe.core.io.atomic import write_text_atomic
from napari_vlfe.core.optics.sampling import MicrolensArray, Objective, OpticalSetup, OpticalSide, PixelDevice

__all__ = [
    "SetupError",
    "load_setup",
    "save_setup",
    "setup_to_dict",
    "setup_from_dict",
    "read_napari_lf_metadata",
]

FORMAT = "napari-vlfe/setup"
VERSION = 1

# Length units and their factor to um; wavelengths are converted to nm at the edge.
_LENGTH_TO_UM = {"nm": 1e-3, "um": 1.0, "µm": 1.0, "μm": 1.0, "micron": 1.0, "mm": 1e3, "cm": 1e4, "m": 1e6}


class SetupError(ValueError):
    """A set-up file is missing fields or has invalid ones; ``problems`` lists each by name."""

    def __init__(self, source: str, problems: list[str], what: str = "optical set-up"):
        self.source = source
        self.problems = list(problems)
        super().__init__(f"invalid {what} in {source}:\n  - " + "\n  - ".join(self.problems))


class _Collector:
    def __init__(self):
        self.problems: list[str] = []

    def get(self, mapping: Any, key: str, where: str, kind: str, unit: str | None = None, required=True):
        """Fetch ``mapping[key]``; ``kind`` is 'length' (returns um), 'number', 'int' or 'str'."""
        name = f"{where}.{key}"
        if not isinstance(mapping, dict):
            return None
        if key not in mapping or mapping[key] is None:
            if required:
                self.problems.append(f"{name}: missing")
            return None
        raw = mapping[key]
        try:
            if kind == "length":
                return _parse_length_um(raw, default_unit=unit)
            if kind == "number":
                if isinstance(raw, bool) or not isinstance(raw, (int, float)):
                    raise ValueError(f"expected a number, got {raw!r}")
                if not math.isfinite(raw):
                    raise ValueError(f"expected a finite number, got {raw!r}")
                return float(raw)
            if kind == "int":
                if (isinstance(raw, bool) or not isinstance(raw, (int, float)) or not math.isfinite(raw)
                        or int(raw) != raw):
                    raise ValueError(f"expected a whole number, got {raw!r}")
                return int(raw)
            if kind == "str":
                if not isinstance(raw, str):
                    raise ValueError(f"expected text, got {raw!r}")
                return raw
        except ValueError as exc:
            self.problems.append(f"{name}: {exc}")
            return None
        raise AssertionError(kind)

    def section(self, mapping: Any, key: str, where: str, required=True):
        name = f"{where}.{key}" if where else key
        if not isinstance(mapping, dict):
            return None
        value = mapping.get(key)
        if value is None:
            if required:
                self.problems.append(f"{name}: missing section")
            return None
        if not isinstance(value, dict):
            self.problems.append(f"{name}: expected an object, got {type(value).__name__}")
            return None
        return value


def _parse_length_um(raw: Any, default_unit: str | None = None) -> float:
    """A length as ``{"value": v, "unit": u}``, ``"v u"`` or a bare number with ``default_unit``."""
    if isinstance(raw, dict):
        if "value" not in raw or "unit" not in raw or set(raw) - {"value", "unit"}:
            raise ValueError(f"expected {{'value': number, 'unit': one of {sorted(_LENGTH_TO_UM)}}}, got {raw!r}")
        value, unit = raw["value"], raw["unit"]
    elif isinstance(raw, str):
        match = re.fullmatch(r"\s*([-+0-9.eE]+)\s*([A-Za-zµμ]+)\s*", raw)
        if not match:
            raise ValueError(f"expected '<number> <unit>' such as '100 um', got {raw!r}")
        value, unit = float(match.group(1)), match.group(2)
    elif isinstance(raw, (int, float)) and not isinstance(raw, bool) and default_unit is not None:
        value, unit = raw, default_unit
    else:
        raise ValueError(f"expected a length with a unit such as {{'value': 100, 'unit': 'um'}}, got {raw!r}")
    if not isinstance(unit, str) or unit not in _LENGTH_TO_UM:
        raise ValueError(f"unknown unit {unit!r}; expected one of {sorted(_LENGTH_TO_UM)}")
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"expected a finite number, got {value!r}")
    return float(value) * _LENGTH_TO_UM[unit]


def _length(value_um: float, unit: str = "um") -> dict:
    return {"value": round(value_um / _LENGTH_TO_UM[unit], 12), "unit": unit}


def _build(collector: _Collector, where: str, factory, optional=(), **kwargs):
    """Construct an optics object if all its fields were read (those named in ``optional`` may be
    None: left to the factory's default); record its own validation error."""
    if any(v is None for k, v in kwargs.items() if k not in optional):
        return None
    kwargs = {k: v for k, v in kwargs.items() if v is not None}
    try:
        return factory(**kwargs)
    except ValueError as exc:
        collector.problems.append(f"{where}: {exc}")
        return None


_KNOWN = {
    "": {"format", "version", "imaging", "illumination", "description"},
    "side": {"objective", "microlens_array", "device", "wavelength"},
    "objective": {"magnification", "numerical_aperture", "immersion_index", "tube_lens_focal_length"},
    "microlens_array": {"pitch", "focal_length", "sensor_distance"},
    "device": {"kind", "pixel_pitch", "width_px", "height_px"},
}


def _unknown_keys(c: _Collector, mapping, known: set, where: str) -> None:
    """Misspelt optional keys would be ignored silently: name them, with the nearest known key."""
    import difflib

    if not isinstance(mapping, dict):
        return
    for key in mapping:
        if key not in known:
            near = difflib.get_close_matches(str(key), sorted(known), n=1)
            hint = f" (did you mean {near[0]!r}?)" if near else f" (known: {sorted(known)})"
            c.problems.append(f"{where + '.' if where else ''}{key}: unknown key{hint}")


def _side_from_dict(c: _Collector, data: dict, where: str) -> OpticalSide | None:
    _unknown_keys(c, data, _KNOWN["side"], where)
    obj = c.section(data, "objective", where)
    mla = c.section(data, "microlens_array", where)
    dev = c.section(data, "device", where)
    w = f"{where}.objective"
    objective = None
    for section, key in ((obj, "objective"), (mla, "microlens_array"), (dev, "device")):
        _unknown_keys(c, section, _KNOWN[key], f"{where}.{key}")
    if obj is not None:
        tube = c.get(obj, "tube_lens_focal_length", w, "length", required=False)
        objective = _build(
            c,
            w,
            Objective,
            magnification=c.get(obj, "magnification", w, "number"),
            numerical_aperture=c.get(obj, "numerical_aperture", w, "number"),
            immersion_index=c.get(obj, "immersion_index", w, "number"),
            tube_lens_focal_length_mm=200.0 if tube is None else tube * 1e-3,
        )
    microlens_array = None
    if mla is not None:
        w = f"{where}.microlens_array"
        microlens_array = _build(
            c,
            w,
            MicrolensArray,
            pitch_um=c.get(mla, "pitch", w, "length"),
            focal_length_um=c.get(mla, "focal_length", w, "length"),
            sensor_distance_um=c.get(mla, "sensor_distance", w, "length", required=False),
            optional=("sensor_distance_um",),
        )
    device = None
    if dev is not None:
        w = f"{where}.device"
        device = _build(
            c,
            w,
            PixelDevice,
            pixel_pitch_um=c.get(dev, "pixel_pitch", w, "length"),
            width_px=c.get(dev, "width_px", w, "int"),
            height_px=c.get(dev, "height_px", w, "int"),
            kind=c.get(dev, "kind", w, "str", required=False) or ("camera" if where == "imaging" else "dmd"),
        )
    wavelength_um = c.get(data, "wavelength", where, "length")
    if None in (objective, microlens_array, device, wavelength_um):
        return None
    return _build(
        c,
        where,
        OpticalSide,
        objective=objective,
        microlens_array=microlens_array,
        device=device,
        wavelength_nm=round(wavelength_um * 1e3, 9),  # nm -> um -> nm without a last-bit drift
        name=where,
    )


def setup_from_dict(data: dict, source: str = "<dict>") -> OpticalSetup:
    """Build an :class:`OpticalSetup` from the project's JSON structure (see module docstring)."""
    c = _Collector()
    if not isinstance(data, dict):
        raise SetupError(source, [f"top level: expected a JSON object, got {type(data).__name__}"])
    fmt = data.get("format")
    if fmt is not None and fmt != FORMAT:
        c.problems.append(f"format: expected {FORMAT!r}, got {fmt!r}")
    version = data.get("version", VERSION)
    if version != VERSION:
        c.problems.append(f"version: expected {VERSION}, got {version!r}")
    _unknown_keys(c, {k: v for k, v in data.items() if not str(k).startswith("x_")}, _KNOWN[""], "")
    imaging_data = c.section(data, "imaging", "")
    imaging = _side_from_dict(c, imaging_data, "imaging") if imaging_data is not None else None
    illumination = None
    if data.get("illumination") is not None:
        ill = c.section(data, "illumination", "")
        if ill is not None:
            illumination = _side_from_dict(c, ill, "illumination")
    description = data.get("description", "")
    if not isinstance(description, str):
        c.problems.append("description: expected text")
    if c.problems:
        raise SetupError(source, c.problems)
    extra = {k: v for k, v in data.items() if k not in {"format", "version", "imaging", "illumination", "description"}}
    return OpticalSetup(imaging=imaging, illumination=illumination, description=description, extra=extra)


def _side_to_dict(side: OpticalSide) -> dict:
    o, m, d = side.objective, side.microlens_array, side.device
    return {
        "objective": {
            "magnification": o.magnification,
            "numerical_aperture": o.numerical_aperture,
            "immersion_index": o.immersion_index,
            "tube_lens_focal_length": _length(o.tube_lens_focal_length_mm * 1e3, "mm"),
        },
        "microlens_array": {"pitch": _length(m.pitch_um), "focal_length": _length(m.focal_length_um),
                            **({} if m.sensor_distance_um is None else {"sensor_distance": _length(m.sensor_distance_um)})},
        "device": {"kind": d.kind, "pixel_pitch": _length(d.pixel_pitch_um), "width_px": d.width_px, "height_px": d.height_px},
        "wavelength": _length(side.wavelength_nm * 1e-3, "nm"),
    }


def setup_to_dict(setup: OpticalSetup) -> dict:
    """The JSON structure of a set-up, units explicit."""
    out = {"format": FORMAT, "version": VERSION, "description": setup.description}
    out["imaging"] = _side_to_dict(setup.imaging)
    out["illumination"] = None if setup.illumination is None else _side_to_dict(setup.illumination)
    out.update(setup.extra)
    return out


def save_setup(setup: OpticalSetup, path: str | os.PathLike) -> Path:
    """Write a set-up as JSON, atomically."""
    return write_text_atomic(path, json.dumps(setup_to_dict(setup), indent=2, allow_nan=False) + "\n")


def read_json(path: str | os.PathLike, what: str = "set-up") -> Any:
    """Parse a JSON file; a missing file, non-UTF-8 text or bad JSON is an error naming the file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FileNotFoundError(f"{what} file not found: {path}") from None
    except UnicodeDecodeError as exc:
        raise SetupError(str(path), [f"not UTF-8 text: {exc}"], _described(what)) from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise SetupError(str(path), [f"not valid JSON (line {exc.lineno}, column {exc.colno}): {exc.msg}"],
                         _described(what)) from None


def _described(what: str) -> str:
    return "optical set-up" if what == "set-up" else what




def read_napari_lf_metadata(
    path: str | os.PathLike, device_shape_px: tuple[int, int] | None = None
) -> OpticalSetup:
    """Read napari-LF's ``metadata.txt`` (its ``calibrate`` section) as an imaging-only set-up.

    Parameters
    ----------
    path : path-like
        The metadata file.
    device_shape_px : (height, width), optional
        Sensor size; napari-LF does not store it, so pass the raw image's shape. Without it, the
        device is taken as a single lenslet's worth of pixels (enough for the sampling formulas).

    Notes
    -----
    napari-LF stores ``ulens_pitch``, ``pixel_size`` and ``ulens_focal_length`` in um,
    ``center_wavelength`` in nm and ``tubelens_focal_length`` in mm.
    """
    path = Path(path)
    data = read_json(path)
    c = _Collector()
    cal = c.section(data, "calibrate", "")
    if cal is None:
        raise SetupError(str(path), c.problems)
    w = "calibrate"
    pitch = c.get(cal, "ulens_pitch", w, "length", unit="um")
    pixel = c.get(cal, "pixel_size", w, "length", unit="um")
    focal = c.get(cal, "ulens_focal_length", w, "length", unit="um")
    # the array-to-sensor distance napari-LF records beside the focal length (the sea urchin's
    # 2433 um against 2500 um): the wave PSF propagates over it
    distance = c.get(cal, "ulens_focal_distance", w, "length", unit="um", required=False)
    mag = c.get(cal, "objective_magnification", w, "number")
    na = c.get(cal, "objective_na", w, "number")
    n = c.get(cal, "medium_index", w, "number")
    wavelength_nm = c.get(cal, "center_wavelength", w, "number")
    tube_mm = c.get(cal, "tubelens_focal_length", w, "number", required=False)
    if c.problems:
        raise SetupError(str(path), c.problems)
    if device_shape_px is None:
        side_px = max(1, math.ceil(pitch / pixel))
        device_shape_px = (side_px, side_px)
    objective = _build(c, "calibrate", Objective, magnification=mag, numerical_aperture=na, immersion_index=n,
                       tube_lens_focal_length_mm=200.0 if tube_mm is None else tube_mm)
    mla = _build(c, "calibrate", MicrolensArray, pitch_um=pitch, focal_length_um=focal, sensor_distance_um=distance,
                 optional=("sensor_distance_um",))
    device = _build(c, "calibrate", PixelDevice, pixel_pitch_um=pixel, width_px=device_shape_px[1],
                    height_px=device_shape_px[0], kind="camera")
    side = None
    if None not in (objective, mla, device):
        side = _build(c, "calibrate", OpticalSide, objective=objective, microlens_array=mla, device=device,
                      wavelength_nm=wavelength_nm, name="imaging")
    if c.problems:
        raise SetupError(str(path), c.problems)
    comments = data.get("main", {}).get("comments", "") if isinstance(data.get("main"), dict) else ""
    return OpticalSetup(imaging=side, illumination=None, description=str(comments))


def napari_lf_hints(path: str | os.PathLike) -> dict:
    """What napari-LF's ``metadata.txt`` says beyond the optics: the file names of the raw, white
    (radiometry) and dark frames, and the reconstruction's slices, spacing, z centre, supersampling
    and iterations (``deconvolve.max_iter``). Missing or malformed entries are left out; an
    unreadable file gives ``{}``."""
    try:
        data = read_json(Path(path))
    except (OSError, ValueError):
        return {}
    if not isinstance(data, dict) or not isinstance(data.get("calibrate"), dict):
        return {}
    cal = data["calibrate"]
    hints: dict = {}
    for key, name in (("white", "radiometry_frame_file"), ("dark", "dark_frame_file")):
        if isinstance(cal.get(name), str) and cal[name].strip():
            hints[key] = cal[name].strip()
    for section in ("deconvolve", "rectify"):
        entry = data.get(section)
        if isinstance(entry, dict) and isinstance(entry.get("input_file"), str) and entry["input_file"].strip():
            hints.setdefault("raw", entry["input_file"].strip())
    try:
        n = int(cal["num_slices"])
        spacing = float(cal["um_per_slice"])
        centre = float(cal.get("z_center", 0.0))
        if n >= 1 and spacing > 0 and math.isfinite(spacing) and math.isfinite(centre):
            hints["depths_um"] = centre + (np.arange(n) - (n - 1) / 2) * spacing
    except (KeyError, TypeError, ValueError):
        pass
    try:
        supersample = int(cal["supersample"])
        if supersample >= 1:
            hints["supersample"] = supersample
    except (KeyError, TypeError, ValueError):
        pass
    deconvolve = data.get("deconvolve")
    if isinstance(deconvolve, dict):
        value = deconvolve.get("max_iter")
        if isinstance(value, int) and not isinstance(value, bool) and value >= 1:
            hints["iterations"] = value
    return hints


def load_setup(path: str | os.PathLike, device_shape_px: tuple[int, int] | None = None) -> OpticalSetup:
    """Load a set-up from the project's JSON or from napari-LF's ``metadata.txt``.

    The format is recognised from the content: a ``calibrate`` section means napari-LF.
    """
    path = Path(path)
    data = read_json(path)
    if isinstance(data, dict) and "calibrate" in data and "imaging" not in data:
        return read_napari_lf_metadata(path, device_shape_px=device_shape_px)
    return setup_from_dict(data, source=str(path))
