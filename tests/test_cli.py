import subprocess
import sys

from napari_vlfe.cli import main


def test_info_prints_both_sides(capsys, guv_dir):
    assert main(["info", str(guv_dir / "setup.json")]) == 0
    out = capsys.readouterr().out
    assert "imaging" in out and "illumination" in out
    assert "S " in out and "F " in out


def test_info_bad_file_exits_2(capsys, tmp_path):
    path = tmp_path / "bad.json"
    path.write_text("{}")
    assert main(["info", str(path)]) == 2
    assert "imaging: missing section" in capsys.readouterr().err


def test_module_entry_point(guv_dir):
    result = subprocess.run([sys.executable, "-m", "napari_vlfe", "info", str(guv_dir / "metadata.txt")],
                            capture_output=True, text=True, check=True)
    assert "imaging" in result.stdout


def test_demo_writes_outputs(tmp_path):
    assert main(["demo", "--out", str(tmp_path), "--quiet"]) == 0
    assert (tmp_path / "report.md").is_file()
    assert (tmp_path / "raw_nominal_grid.png").stat().st_size > 10_000
    for name in ("guv_calibration.png", "guv_zstack.ome.tif", "guv_lenslet_grid.json", "microspheres_zstack.ome.tif",
                 "mask_S1.tif", "mask_S2.tif", "mask_S3.tif", "mask_SART50.tif", "mask_accuracy_time.md",
                 "microspheres_labels.tif", "mask_S2_through_T.tif", "dmd/binary_001.png", "dmd/sequence_image0.splash",
                 "dmd/sart_bitplane_sequence.json", "simulated_illumination_S2.ome.tif", "simulated_rerecording_S2.tif",
                 "guv_perspective_views.png", "microspheres_montage.png"):
        assert (tmp_path / name).stat().st_size > 300, name


def test_simulate_a_shipped_scene(tmp_path):
    import json

    from napari_vlfe import sample_data_dir

    scene = sample_data_dir() / "scenes" / "fig3_S2.json"
    assert main(["simulate", str(scene), "--out", str(tmp_path), "--quiet", "--rerecord"]) == 0
    metrics = json.loads((tmp_path / "fig3_S2_metrics.json").read_text())
    assert metrics["mean_e"] > metrics["mean_n"] >= 0 and metrics["effects"] == ["attenuation", "diffraction"]
    for name in ("fig3_S2_illumination.ome.tif", "fig3_S2_illumination.png", "fig3_S2_rerecorded_raw.tif"):
        assert (tmp_path / name).stat().st_size > 1000


def test_simulate_rejects_a_bad_scene(tmp_path, capsys):
    (tmp_path / "bad.json").write_text('{"format": "napari-vlfe/scene", "grid": {}}')
    assert main(["simulate", str(tmp_path / "bad.json"), "--out", str(tmp_path)]) == 2
    assert "error" in capsys.readouterr().err
