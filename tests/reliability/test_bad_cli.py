"""The command line: every OS and input error is one line naming the path or field, exit status 2,
no traceback (run as a user runs it, in a subprocess)."""

import json
import subprocess
import sys

import pytest

from napari_vlfe import sample_data_dir

from .conftest import edited


def _run(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "napari_vlfe", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, timeout=300)


def _scene(tmp_path, scene_dict, path=None, value=None, name="scene.json"):
    data = scene_dict if path is None else edited(scene_dict, path, value)
    source = tmp_path / name
    source.write_text(json.dumps(data))
    return source


def _assert_one_line(result, *needles):
    assert result.returncode == 2, result.stdout + result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, result.stderr
    assert "Traceback" not in result.stderr and lines[0].startswith("napari-vlfe ")
    for needle in needles:
        assert needle in lines[0], lines[0]


def test_simulate_missing_scene(tmp_path):
    _assert_one_line(_run("simulate", tmp_path / "none.json", "--out", tmp_path / "o", "--quiet"), "none.json")


def test_simulate_scene_is_a_folder(tmp_path):
    _assert_one_line(_run("simulate", tmp_path, "--out", tmp_path / "o", "--quiet"), "is a folder")


def test_simulate_out_is_a_file(tmp_path, scene_dict):
    (tmp_path / "file").write_text("x")
    _assert_one_line(_run("simulate", _scene(tmp_path, scene_dict), "--out", tmp_path / "file", "--quiet"),
                     "exists and is not a folder")


def test_simulate_out_cannot_be_made(tmp_path, scene_dict):
    # /proc refuses new folders even to root
    _assert_one_line(_run("simulate", _scene(tmp_path, scene_dict), "--out", "/proc/napari-vlfe-out", "--quiet"),
                     "/proc/napari-vlfe-out")


def test_simulate_bad_json(tmp_path):
    (tmp_path / "scene.json").write_text("{ not json")
    _assert_one_line(_run("simulate", tmp_path / "scene.json", "--out", tmp_path / "o", "--quiet"), "not valid JSON")


def test_simulate_grid_as_a_list(tmp_path, scene_dict):
    _assert_one_line(_run("simulate", _scene(tmp_path, scene_dict, "grid", [1, 2, 3]), "--out", tmp_path / "o",
                          "--quiet"), "'grid'")


def test_simulate_overflowing_number(tmp_path, scene_dict):
    source = tmp_path / "scene.json"
    text = json.dumps(scene_dict).replace('"width_px": 1024', '"width_px": 1e400', 1)
    source.write_text(text)
    _assert_one_line(_run("simulate", source, "--out", tmp_path / "o", "--quiet"), "width_px")


def test_simulate_nan_extinction_exits_2_and_writes_no_json(tmp_path, scene_dict):
    source = _scene(tmp_path, scene_dict, "effects",
                    [{"name": "scattering", "params": {"extinction_per_um": float("nan")}}])
    _assert_one_line(_run("simulate", source, "--out", tmp_path / "o", "--quiet"), "extinction_per_um")
    assert not list((tmp_path).glob("o/*_metrics.json"))


def test_simulate_unknown_effect_as_a_string(tmp_path, scene_dict):
    _assert_one_line(_run("simulate", _scene(tmp_path, scene_dict, "effects", "attenuation"), "--out",
                          tmp_path / "o", "--quiet"), "'effects' must be a list")


def test_a_scene_name_cannot_write_outside_out(tmp_path, scene_dict):
    small = edited(scene_dict, "name", "../escaped")
    small["objects"] = small["objects"][:2]
    source = _scene(tmp_path, small)
    out = tmp_path / "deep" / "out"
    result = _run("simulate", source, "--out", out, "--quiet")
    assert result.returncode == 0, result.stderr
    assert (out / "escaped_metrics.json").is_file()
    assert not list((tmp_path / "deep").glob("escaped*")) and not list(tmp_path.glob("escaped*"))
    metrics = json.loads((out / "escaped_metrics.json").read_text())  # strict JSON: no NaN token
    assert metrics["contrast"] is None or isinstance(metrics["contrast"], float)


def test_info_on_a_folder_and_a_missing_file(tmp_path):
    _assert_one_line(_run("info", tmp_path), "is a folder")
    _assert_one_line(_run("info", tmp_path / "none.json"), "none.json")


def test_info_on_a_bad_setup_names_every_field(tmp_path, setup_dict):
    source = tmp_path / "setup.json"
    source.write_text(json.dumps(edited(edited(setup_dict, "imaging.device.width_px", "wide"),
                                        "imaging.objective.numerical_aperture", "high")))
    _assert_one_line(_run("info", source), "width_px", "numerical_aperture")


def test_info_with_tubelens_zero(tmp_path):
    metadata = json.loads((sample_data_dir() / "guv" / "metadata.txt").read_text())
    metadata["calibrate"]["tubelens_focal_length"] = 0
    (tmp_path / "metadata.txt").write_text(json.dumps(metadata))
    _assert_one_line(_run("info", tmp_path / "metadata.txt"), "tube_lens_focal_length")


def test_demo_out_is_a_file(tmp_path):
    (tmp_path / "file").write_text("x")
    _assert_one_line(_run("demo", "--out", tmp_path / "file", "--quiet"), "exists and is not a folder")


@pytest.mark.parametrize("args", [("simulate",), ("frobnicate",), ("info",)])
def test_usage_errors_exit_2(args):
    result = _run(*args)
    assert result.returncode == 2 and "Traceback" not in result.stderr and "usage:" in result.stderr
