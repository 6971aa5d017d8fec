"""Scene files: every bad field is a ValueError naming it; no NaN goes in, nothing hangs."""

import json
import math

import numpy as np
import pytest

from napari_vlfe.core.simulation.engine import simulate
from napari_vlfe.core.simulation.scene import Effect, load_scene, safe_stem, scene_from_dict

from .conftest import DELETE, edited

CASES = [
    ("grid", [61, 45, 55], "field 'grid' must be dict"),
    ("grid", DELETE, "missing field 'grid'"),
    ("grid.shape", DELETE, "missing field grid.'shape'"),
    ("grid.shape", "61 45 55", "field grid.'shape' must be list"),
    ("grid.shape", [61, 45], "field 'grid'"),
    ("grid.spacing_um", [1, 1, 0], "field 'grid'"),
    ("grid.spacing_um", [1, 1, -2], "field 'grid'"),
    ("grid.origin_um", [0, 0], "field 'grid'"),
    ("objects", "spheres", "field 'objects' must be a list of objects"),
    ("objects.0", 5, "item 0 is int"),
    ("objects.0.radius_um", -3, "objects\\[0\\].*radius_um must be positive"),
    ("objects.0.radius_um", "3", "objects\\[0\\].'radius_um' must be int or float"),
    ("objects.0.radius_um", DELETE, "missing field objects\\[0\\].'radius_um'"),
    ("objects.0.centre_um", [0, 0], "objects\\[0\\].*centre_um must be three"),
    ("objects.0.centre_um", "0,0,0", "objects\\[0\\].'centre_um' must be list"),
    ("objects.0.class", "X", "objects\\[0\\].*cls must be one of"),
    ("objects.0.transmission", 1.5, "objects\\[0\\].*transmission must be in"),
    ("objects.0.transmission", "opaque", "objects\\[0\\].*transmission must be in"),
    ("effects", "attenuation", "field 'effects' must be a list"),
    ("effects", {"name": "attenuation"}, "field 'effects' must be a list"),
    ("effects", ["gravity"], "effects\\[0\\].*unknown effect 'gravity'"),
    ("effects", [{"params": {}}], "missing field effects\\[0\\].'name'"),
    ("effects", [{"name": "scattering", "params": {"extinction_per_um": "a lot"}}], "extinction_per_um' must be a finite number"),
    ("effects", [{"name": "scattering", "params": {"blur_um_per_um": 1e4}}], "blur_um_per_um' must lie in"),
    ("effects", [{"name": "scattering", "params": {"extinction_per_um": -1}}], "extinction_per_um' must lie in"),
    ("effects", [{"name": "scattering", "params": {"depth": 1}}], "does not take \\['depth'\\]"),
    ("effects", [{"name": "scattering", "params": [0.1]}], "params must be an object"),
    ("effects", [{"name": "misalignment", "params": {"shift_um": [1]}}], "shift_um' must be a list of 2"),
    ("effects", [{"name": "misalignment", "params": {"scale": 0}}], "scale' must lie in"),
    ("effects", [{"name": "camera_noise", "params": {"photons_per_unit": 0}}], "photons_per_unit' must lie in"),
    ("effects", ["attenuation", "attenuation"], "listed twice"),
    ("mask", "S4", "mask must be one of"),
    ("name", 7, "scene name must be text"),
    ("name", "   ", "scene name must be text"),
    ("format", "napari-vlfe/setup", "expected a 'napari-vlfe/scene'"),
    ("imaging.device.width_px", 1e400, "width_px: expected a whole number"),
    ("illumination", DELETE, "illumination: missing section"),
]


@pytest.mark.parametrize("path, value, match", CASES, ids=[f"{c[0]}={c[1]!r}"[:60] for c in CASES])
def test_bad_scene_field_is_named(tmp_path, scene_dict, path, value, match):
    source = tmp_path / "scene.json"
    source.write_text(json.dumps(edited(scene_dict, path, value)))
    with pytest.raises(ValueError, match=match) as info:
        load_scene(source)
    assert str(source) in str(info.value)


def test_nan_in_scene_json_is_refused(tmp_path, scene_dict):
    # Python's json writes and reads the non-standard NaN token: it must not reach the simulator
    data = edited(scene_dict, "effects", [{"name": "scattering", "params": {"extinction_per_um": math.nan}}])
    (tmp_path / "scene.json").write_text(json.dumps(data))
    with pytest.raises(ValueError, match="extinction_per_um' must be a finite number"):
        load_scene(tmp_path / "scene.json")


def test_a_mask_with_one_nan_ray_is_refused(scene_dict):
    scene = scene_from_dict(scene_dict)
    mask = np.zeros(scene.rays().shape, np.float32)
    mask[0, 0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="1 rays are NaN or inf"):
        scene_from_dict(scene_dict).__class__(scene.grid, scene.objects, scene.imaging, scene.illumination, mask)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        scene.__class__(scene.grid, [], scene.imaging, scene.illumination, mask * 0 + 2)


def test_scattering_nan_is_refused_in_the_api_too():
    with pytest.raises(ValueError, match="finite number"):
        Effect("scattering", {"extinction_per_um": float("nan")})
    with pytest.raises(ValueError, match="finite number"):
        Effect("scattering", {"blur_um_per_um": float("inf")})


def test_a_huge_blur_is_an_error_not_a_hang(scene_dict):
    scene = scene_from_dict(edited(scene_dict, "effects", [{"name": "scattering",
                                                            "params": {"blur_um_per_um": 10.0}}]))
    scene.grid = type(scene.grid)((40, 8, 8), (50.0, 1.0, 1.0), (0, -4, -4))  # 2 mm deep, 8 um wide
    scene.objects = []
    with pytest.raises(ValueError, match="exceeds 4 times the volume's width"):
        simulate(scene)


def test_a_dmd_of_a_million_pixels_square_is_refused_before_allocating(scene_dict):
    data = edited(scene_dict, "illumination.device.width_px", 1_000_000)
    data = edited(data, "illumination.device.height_px", 1_000_000)
    with pytest.raises(ValueError, match="GiB, more than this machine's"):
        simulate(scene_from_dict(data))


@pytest.mark.parametrize("name, stem", [("../escaped", "escaped"), ("/etc/passwd", "etc_passwd"),
                                        ("a/../../b", "a_._._b"), ("..", "scene"), ("fig3 S2", "fig3_S2"),
                                        ("C:\\temp\\x", "C__temp_x")])
def test_scene_names_become_safe_stems(name, stem):
    assert safe_stem(name) == stem
    assert "/" not in safe_stem(name) and ".." not in safe_stem(name) and "\\" not in safe_stem(name)
