"""Random bytes and random JSON into every reader (hypothesis): never an exception outside the
documented types (ValueError and its subclasses, FileNotFoundError), never a NaN out."""

import json
import math

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from napari_vlfe.core.io.session import load_session
from napari_vlfe.core.optics.setup_io import load_setup, setup_from_dict
from napari_vlfe.core.simulation.scene import load_scene, scene_from_dict
from napari_vlfe.device.protocol import parse_splash

DOCUMENTED = (ValueError, FileNotFoundError)
FUZZ = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])

json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-10**6, 10**6) | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=8),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=20)


def _finite(setup) -> bool:
    for side in setup.sides():
        numbers = [side.wavelength_nm, side.objective.magnification, side.objective.numerical_aperture,
                   side.microlens_array.pitch_um, side.device.pixel_pitch_um]
        if not all(math.isfinite(v) for v in numbers):
            return False
    return True


@FUZZ
@given(st.binary(max_size=300))
def test_random_bytes_as_setup_scene_and_session(tmp_path, blob):
    (tmp_path / "f.json").write_bytes(blob)
    for reader in (load_setup, load_scene):
        try:
            result = reader(tmp_path / "f.json")
        except DOCUMENTED:
            continue
        assert result is not None
    (tmp_path / "s").mkdir(exist_ok=True)
    (tmp_path / "s" / "session.json").write_bytes(blob)
    try:
        load_session(tmp_path / "s")
    except DOCUMENTED:
        pass


@FUZZ
@given(json_values)
def test_random_json_as_setup_and_scene(value):
    try:
        setup = setup_from_dict(value)
    except DOCUMENTED:
        pass
    else:
        assert _finite(setup)
    try:
        scene_from_dict(value)
    except DOCUMENTED:
        pass


@FUZZ
@given(st.dictionaries(st.sampled_from(["format", "version", "generation", "labels", "grid", "masks", "setup"]),
                       json_values, max_size=7))
def test_random_session_indexes(tmp_path, index):
    (tmp_path / "s").mkdir(exist_ok=True)
    (tmp_path / "s" / "session.json").write_text(json.dumps(index | {"format": "napari-vlfe/session"}))
    try:
        session = load_session(tmp_path / "s")
    except DOCUMENTED:
        return
    if session.labels is not None:
        assert session.labels.max() <= 2


@FUZZ
@given(st.binary(max_size=400), st.integers(1, 20), st.integers(1, 10))
def test_random_pattern_images(blob, width, height):
    header = (b"Spld" + width.to_bytes(2, "little") + height.to_bytes(2, "little")
              + len(blob).to_bytes(4, "little") + b"\xff" * 8 + bytes(4) + bytes([0, 2, 1]) + bytes(21))
    for candidate in (blob, header + blob):
        try:
            image = parse_splash(candidate)
        except ValueError:
            continue
        assert image.shape == (height, width, 3) and image.dtype == np.uint8
