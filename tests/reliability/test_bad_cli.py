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
    assert "Traceback" not in result.stderr and lines[0].startswith(("napari-vlfe ", "napari-vlfe:"))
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
    _assert_one_line(_run("info", tmp_path), "no frames in")  # a folder: what reconstruct would use, if any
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
    _assert_one_line(_run(*args), "--help")


GUV_RAW = sample_data_dir() / "guv" / "Lightfield_GUVExperim1.tif"

# (arguments, what the one line must say): options checked before any work, none ignored (issue 34)
OPTION_CASES = [
    (["reconstruct", "x.tif", "--tiles", "0"], "argument --tiles: expected a whole number >= 1, got 0"),
    (["reconstruct", "x.tif", "--supersample", "0"], "argument --supersample"),
    (["reconstruct", "x.tif", "--iterations", "-1"], "argument --iterations"),
    (["reconstruct", "x.tif", "--interval", "-2"], "argument --interval: expected a finite number > 0 s"),
    (["reconstruct", "x.tif", "--interval", "nan"], "argument --interval"),
    (["reconstruct", "x.tif", "--workers", "0"], "argument --workers"),
    (["reconstruct", "x.tif", "--workers", "2", "--memory-limit", "lots"], "expected a memory size such as 2GiB"),
    (["reconstruct", "x.tif", "--workers", "2", "--memory-limit", "-1"], "expected a positive memory size"),
    (["reconstruct", str(GUV_RAW), "--memory-limit", "1GiB"], "give it with --workers N"),
    (["reconstruct", str(GUV_RAW), "--depths=0:1:1e-10"], "10,000,000,000 planes; at most 10,000"),
    (["reconstruct", str(GUV_RAW), "--depths=1:0:0.5"], "stop >= start"),
    (["reconstruct", str(GUV_RAW), "--depths=a,b"], "comma list"),
    (["reconstruct", str(GUV_RAW), "--depths=0,inf"], "finite depths"),
    (["mask", "x", "--alpha", "2"], "argument --alpha: expected a finite number in [0, 1], got 2"),
    (["mask", "x", "--alpha", "nan"], "argument --alpha"),
    (["mask", "x", "--dose", "-1"], "argument --dose"),
    (["mask", "x", "--budget", "inf"], "argument --budget"),
    (["mask", "x", "--iterations", "0"], "argument --iterations"),
    (["mask", "x", "--exposure", "0"], "argument --exposure"),
    (["closed-loop", "--iterations", "0"], "argument --iterations: expected a whole number >= 1"),
    (["closed-loop", "--interval", "-1"], "argument --interval"),
    (["closed-loop", "--exposure", "0"], "argument --exposure: expected a finite number > 0 ms"),
    (["closed-loop", "--seed", "-1"], "argument --seed"),
    (["closed-loop", "--white", "w.tif"], "--white applies only with --config"),
    (["calibrate-devices", "--setup", "s.json", "--dark", "d.tif"], "--setup, --dark apply only with --config"),
    (["closed-loop", "--calibration", "no-such-folder"], "--calibration no-such-folder: no such folder"),
    (["closed-loop", "--config", "x.cfg"], "give --setup (both optical sides) and --white"),
    (["export-nwb", "session", "--laser-power-mw", "-1"], "argument --laser-power-mw"),
]


@pytest.mark.parametrize("argv, needle", OPTION_CASES, ids=[f"option-{k}" for k in range(len(OPTION_CASES))])
def test_bad_options_are_one_line_before_any_work(argv, needle, capsys, tmp_path, monkeypatch):
    from napari_vlfe.cli import main

    monkeypatch.chdir(tmp_path)
    try:
        status = main(argv)
    except SystemExit as exit_:  # argparse's usage errors
        status = exit_.code
    assert status == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and err[0].startswith("napari-vlfe") and needle in err[0], err
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # nothing written, no out folder made


def _calibration_folder(tmp_path, index=None, npz: bytes | None = None):
    from napari_vlfe.core.optics.presets import paper_60x_setup
    from napari_vlfe.core.optics.setup_io import save_setup

    folder = tmp_path / "calibration"
    folder.mkdir()
    save_setup(paper_60x_setup(), folder / "setup.json")
    text = index if isinstance(index, str) else json.dumps(
        index or {"format": "napari-vlfe/calibration-T", "imaging_rays": [1, 2], "illumination_rays": [2, 2, 2]})
    (folder / "calibration.json").write_text(text)
    if npz is not None:
        (folder / "calibration_T.npz").write_bytes(npz)
    return folder


@pytest.mark.parametrize("case", ["bad json", "bad rays", "not an npz"])
def test_a_bad_calibration_folder_is_one_line(tmp_path, case):
    if case == "bad json":
        folder, needle = _calibration_folder(tmp_path, '{"format": "napari-vlfe/calibration-T", }'), "not valid JSON"
    elif case == "bad rays":
        folder, needle = _calibration_folder(tmp_path), "imaging_rays must be [directions per axis"
    else:
        good = {"format": "napari-vlfe/calibration-T", "imaging_rays": [2, 2, 2], "illumination_rays": [2, 2, 2]}
        folder, needle = _calibration_folder(tmp_path, good, b"PK not really"), "not a sparse matrix"
    _assert_one_line(_run("closed-loop", "--calibration", folder, "--iterations", "1", "--quiet",
                          "--out", tmp_path / "out"), needle)


def test_output_folders_are_checked_before_device_work(tmp_path):
    (tmp_path / "file").write_text("x")
    for command in ("closed-loop", "calibrate-devices"):
        result = _run(command, "--out", tmp_path / "file", "--quiet")
        _assert_one_line(result, "exists and is not a folder")
        assert "patterns" not in result.stdout  # no calibration was measured first
    _assert_one_line(_run("export-nwb", tmp_path, "-o", tmp_path), "is a folder; expected the NWB file")
    _assert_one_line(_run("export-nwb", tmp_path, "-o", tmp_path / "no" / "x.nwb"), "does not exist")


def test_a_garbage_micromanager_config_is_one_line_without_pymmcore_plus_logs(tmp_path):
    """pymmcore-plus logs an ERROR (no Micro-Manager installation) before loading a config; the
    user sees only the project's line, which names the file and Micro-Manager's own complaint."""
    config = tmp_path / "bad.cfg"
    config.write_text("garbage line\n")
    setup = tmp_path / "setup.json"
    from napari_vlfe.core.optics.presets import paper_60x_setup
    from napari_vlfe.core.optics.setup_io import save_setup

    save_setup(paper_60x_setup(), setup)
    result = _run("closed-loop", "--config", config, "--setup", setup, "--white", GUV_RAW, "--quiet",
                  "--out", tmp_path / "out")
    _assert_one_line(result, "--config", "bad.cfg", "Micro-Manager could not load it")


def test_a_session_with_a_bad_loop_json_is_one_line(tmp_path):
    (tmp_path / "session").mkdir()
    (tmp_path / "session" / "loop.json").write_text('{"format": "napari-vlfe/loop-session", "version": ')
    result = _run("export-nwb", tmp_path / "session", "-o", tmp_path / "x.nwb")
    assert result.returncode == 2 and len(result.stderr.strip().splitlines()) == 1, result.stderr


def test_a_truncated_raw_frame_is_one_line_without_library_logs(tmp_path):
    """tifffile logs (through logging) what it finds wrong in a file; the CLI holds library logs and
    warnings back on an error, so the user reads one line that names the file."""
    import shutil

    import tifffile

    for name in ("setup.json", "Radiometry_GUVExperim1.tif", "DarkFrame_GUVExperim1.tif"):
        shutil.copy(sample_data_dir() / "guv" / name, tmp_path / name)
    tifffile.imwrite(tmp_path / "raw.tif", tifffile.imread(GUV_RAW))
    data = (tmp_path / "raw.tif").read_bytes()
    (tmp_path / "raw.tif").write_bytes(data[: 2 * len(data) // 3])
    _assert_one_line(_run("reconstruct", tmp_path / "raw.tif", "--out", tmp_path / "out", "--quiet",
                          "--depths=-1:1:1", "--iterations", "1"), "raw.tif", "truncated or corrupt")
