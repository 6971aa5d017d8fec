"""Calibrate once per set-up: ``calibrate`` (a white frame or napari-LF's .lfc) -> grid JSON,
``reconstruct --calibration`` and ``--psf``; metadata's max_iter and ulens_focal_distance; ``info`` on a folder."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import tifffile

from napari_vlfe.cli import main

URCHIN = Path(__file__).resolve().parent / "data" / "napari-lf-seaurchin"


def _frame_without_white(guv_dir, folder: Path) -> Path:
    """The GUV frame with its metadata and dark frame, and no white frame beside it."""
    folder.mkdir()
    for name in ("Lightfield_GUVExperim1.tif", "DarkFrame_GUVExperim1.tif", "metadata.txt"):
        shutil.copy(guv_dir / name, folder / name)
    return folder / "Lightfield_GUVExperim1.tif"


def test_calibrate_once_then_reconstruct_without_the_white_frame(tmp_path, guv_dir, capsys):
    grid_path = tmp_path / "setup1" / "lenslet_grid.json"
    assert main(["calibrate", str(guv_dir / "Radiometry_GUVExperim1.tif"), "--dark",
                 str(guv_dir / "DarkFrame_GUVExperim1.tif"), "--out", str(grid_path)]) == 0
    said = capsys.readouterr().out
    assert "pitch 15.3" in said and f"--calibration {grid_path}" in said
    assert json.loads(grid_path.read_text())["format"] == "napari-vlfe/lenslet-grid"
    assert grid_path.with_suffix(".png").stat().st_size > 10_000
    raw = _frame_without_white(guv_dir, tmp_path / "frames")
    out = tmp_path / "rec"
    assert main(["reconstruct", str(raw), "--calibration", str(grid_path), "--out", str(out), "--quiet",
                 "--depths=-2:2:2", "--iterations", "3"]) == 0
    report = (out / "report.md").read_text()
    assert "Lenslet grid from lenslet_grid.json (calibrated before)" in report
    assert "No white frame" in report and "calibrate 0.00 s" in report
    # the same z-stack as a run that calibrates on the white frame, but for the flat-field correction:
    # the lenslet grid (and so every voxel's place) is the same one
    again = tmp_path / "rec_white"
    assert main(["reconstruct", str(guv_dir / "Lightfield_GUVExperim1.tif"), "--out", str(again), "--quiet",
                 "--depths=-2:2:2", "--iterations", "3"]) == 0
    saved, fitted = (json.loads((p / "lenslet_grid.json").read_text()) for p in (out, again))
    assert saved["origin_xy"] == pytest.approx(fitted["origin_xy"], abs=1e-9)
    a, b = (tifffile.imread(p / "zstack.ome.tif") for p in (out, again))
    assert a.shape == b.shape and np.isfinite(a).all()
    assert np.corrcoef(a.ravel(), b.ravel())[0, 1] > 0.9


def test_calibrate_from_napari_lfs_lfc_agrees_with_napari_lf(tmp_path, guv_dir, capsys):
    """From the .lfc: its optics, its dark frame, the radiometry frame it names. The fitted lattice
    agrees with napari-LF's own (the linear terms of its reverseCoefficients) to 0.2 %."""
    from napari_vlfe.core.imaging.calibration import load_lenslet_grid
    from napari_vlfe.core.imaging.raw_io import read_lfc

    lfc_path = guv_dir / "Calibration_GUVExperim1-10.lfc"
    out = tmp_path / "grid.json"
    assert main(["calibrate", str(lfc_path), "--out", str(out)]) == 0
    said = capsys.readouterr().out
    assert "napari-LF's calibration in Calibration_GUVExperim1-10.lfc" in said and "dark frame subtracted" in said
    grid, theirs = load_lenslet_grid(out), read_lfc(lfc_path)
    assert grid.pitch_x_px == pytest.approx(theirs.pitch_x_px, rel=2e-3)
    assert grid.pitch_y_px == pytest.approx(theirs.pitch_y_px, rel=2e-3)
    assert grid.rotation_deg == pytest.approx(theirs.rotation_deg, abs=0.02)


def test_calibration_option_refuses_what_does_not_fit(tmp_path, guv_dir, capsys):
    raw = guv_dir / "Lightfield_GUVExperim1.tif"
    grid_path = tmp_path / "grid.json"
    assert main(["calibrate", str(guv_dir / "Radiometry_GUVExperim1.tif"), "--out", str(grid_path)]) == 0
    capsys.readouterr()
    other = json.loads(grid_path.read_text())
    other["image_shape"] = [500, 436]
    (tmp_path / "other.json").write_text(json.dumps(other))
    for calibration, expected in ((tmp_path / "other.json", "was fitted on a 436 x 500 px frame"),
                                  (guv_dir / "Calibration_GUVExperim1-10.lfc", "napari-vlfe calibrate"),
                                  (tmp_path / "missing.json", "not found")):
        assert main(["reconstruct", str(raw), "--calibration", str(calibration), "--out", str(tmp_path / "o"),
                     "--quiet"]) == 2
        err = capsys.readouterr().err
        assert expected in err and len(err.strip().splitlines()) == 1, err
    assert main(["calibrate", str(guv_dir / "Radiometry_GUVExperim1.tif"), "--out", str(tmp_path / "g.txt")]) == 2
    assert "--out must be a .json file" in capsys.readouterr().err


def test_psf_file_is_written_once_and_read_after(tmp_path, guv_dir, capsys):
    raw = guv_dir / "Lightfield_GUVExperim1.tif"
    psf_path = tmp_path / "psf" / "guv_wave_psf.npz"
    psf_path.parent.mkdir()
    common = ["--mode", "wave", "--quiet", "--depths=-2:2:2", "--iterations", "2", "--supersample", "1",
              "--psf", str(psf_path)]
    assert main(["reconstruct", str(raw), "--out", str(tmp_path / "a"), *common]) == 0
    assert psf_path.is_file() and "Wave PSF saved to" in (tmp_path / "a" / "report.md").read_text()
    stamp = psf_path.stat().st_mtime_ns
    assert main(["reconstruct", str(raw), "--out", str(tmp_path / "b"), *common]) == 0
    assert "Wave PSF read from" in (tmp_path / "b" / "report.md").read_text()
    assert psf_path.stat().st_mtime_ns == stamp  # read, not rewritten
    a, b = (tifffile.imread(tmp_path / p / "zstack.ome.tif") for p in ("a", "b"))
    np.testing.assert_array_equal(a, b)
    capsys.readouterr()
    # the file is for its planes: other depths are refused (and the file is left as it was)
    assert main(["reconstruct", str(raw), "--out", str(tmp_path / "c"), "--mode", "wave", "--quiet", "--depths=-3:3:3",
                 "--supersample", "1", "--psf", str(psf_path)]) == 2
    assert "depths" in capsys.readouterr().err and psf_path.stat().st_mtime_ns == stamp
    assert main(["reconstruct", str(raw), "--out", str(tmp_path / "d"), "--quiet", "--psf", str(psf_path)]) == 2
    assert "give it with --mode wave" in capsys.readouterr().err


def test_saved_psf_refuses_other_optics(tmp_path, guv_dir):
    import dataclasses

    from napari_vlfe.core.imaging.wave_psf import load_lightfield_psf, save_lightfield_psf, wave_lightfield_psf
    from napari_vlfe.core.optics.setup_io import load_setup

    side = load_setup(guv_dir / "setup.json").imaging
    psf = wave_lightfield_psf(side, 15, [0.0, 1.0], 1)
    path = save_lightfield_psf(psf, tmp_path / "psf.npz")
    back = load_lightfield_psf(path, side=side, n_pixels=15, depths_um=[0.0, 1.0], supersample=1)
    np.testing.assert_array_equal(back.data, psf.data)
    assert back.side == side
    other = dataclasses.replace(side, wavelength_nm=520.0)
    with pytest.raises(ValueError, match="the optics"):
        load_lightfield_psf(path, side=other)
    with pytest.raises(ValueError, match="supersampling"):
        load_lightfield_psf(path, supersample=3)
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a readable wave PSF"):
        load_lightfield_psf(tmp_path / "bad.npz")


def test_the_same_psf_is_computed_once_per_process(guv_dir):
    from napari_vlfe.core.imaging.wave_psf import clear_psf_cache, wave_lightfield_psf
    from napari_vlfe.core.optics.setup_io import load_setup

    side = load_setup(guv_dir / "setup.json").imaging
    clear_psf_cache()
    first = wave_lightfield_psf(side, 15, [0.0, 2.0], 1)
    assert wave_lightfield_psf(side, 15, [0.0, 2.0], 1) is first
    assert not first.data.flags.writeable  # shared: nobody may change it
    assert wave_lightfield_psf(side, 15, [0.0, 3.0], 1) is not first
    assert wave_lightfield_psf(side, 15, [0.0, 2.0], 1, cache=False) is not first


def test_metadata_iterations_and_sensor_distance_are_honoured(tmp_path, capsys):
    """The sea urchin's metadata: max_iter 15, ulens_focal_distance 2433 um (focal length 2500 um)."""
    from napari_vlfe.core.optics.setup_io import load_setup, napari_lf_hints, save_setup

    assert napari_lf_hints(URCHIN / "metadata.txt")["iterations"] == 15
    setup = load_setup(URCHIN / "metadata.txt")
    assert setup.imaging.microlens_array.sensor_distance_um == 2433.0
    assert setup.imaging.microlens_array.focal_length_um == 2500.0
    assert load_setup(save_setup(setup, tmp_path / "setup.json")).imaging == setup.imaging  # kept in setup.json
    # napari-LF's max_iter counts its own (wave-optics) iterations: the wave mode runs them
    out = tmp_path / "urchin"
    assert main(["reconstruct", str(URCHIN / "light_field.tif"), "--out", str(out), "--quiet", "--depths=-5:5:5",
                 "--supersample", "1", "--mode", "wave"]) == 0
    report = (out / "report.md").read_text()
    assert "15 Richardson-Lucy iterations" in report and "metadata.txt's max_iter (--iterations" in report
    assert "Array-to-sensor distance 2433 um" in report and "the wave PSF propagates over it" in report
    # ... and the ray modes say why they run their own number
    out = tmp_path / "urchin_rays"
    assert main(["reconstruct", str(URCHIN / "light_field.tif"), "--out", str(out), "--quiet", "--depths=-5:5:5"]) == 0
    report = (out / "report.md").read_text()
    assert "30 Richardson-Lucy iterations, rays mode" in report
    assert "metadata.txt's max_iter (15) counts napari-LF's wave-optics iterations" in report
    assert "The metadata's supersampling 4 is not used" in report


def test_the_wave_psf_propagates_over_the_sensor_distance(guv_dir):
    """A point on the native plane: the lenslet's cone widens with the distance behind it, so the
    footprint's RMS radius grows with the distance, and the light it carries stays the same."""
    import dataclasses

    from napari_vlfe.core.imaging.wave_psf import wave_lightfield_psf
    from napari_vlfe.core.optics.setup_io import load_setup

    side = load_setup(guv_dir / "setup.json").imaging
    radii, totals = [], []
    for distance in (2000.0, 2250.0, 2500.0, 2750.0):
        mla = dataclasses.replace(side.microlens_array, sensor_distance_um=distance)
        image = wave_lightfield_psf(dataclasses.replace(side, microlens_array=mla), 15, [0.0], 1,
                                    cache=False).data[0, 0, 0].astype(np.float64)
        c = (image.shape[0] - 1) / 2
        y, x = np.mgrid[:image.shape[0], :image.shape[1]]
        radii.append(np.sqrt((image * ((y - c) ** 2 + (x - c) ** 2)).sum() / image.sum()))
        totals.append(image.sum())
    assert all(a < b for a, b in zip(radii, radii[1:])), radii
    assert np.ptp(totals) < 1e-4 * np.mean(totals)


def test_info_on_a_folder_says_what_reconstruct_would_use(capsys):
    assert main(["info", str(URCHIN)]) == 0
    said = capsys.readouterr().out
    assert "1 light-field frame (light_field.tif" in said
    assert "white frame: radiometry_frame.tif" in said and "dark frame: dark_frame.tif" in said
    assert "planes: 10 from -22.5 to 22.5 um (metadata.txt)" in said
    assert "wave mode: supersampling 4 (metadata.txt), 15 Richardson-Lucy iterations (metadata.txt max_iter)" in said
    assert "rays mode (the default): supersampling 1 (default), 30 Richardson-Lucy iterations (default)" in said
    assert "array-to-sensor distance: 2433 um" in said
