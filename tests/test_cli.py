import subprocess
import sys
from pathlib import Path

import pytest

from napari_vlfe.cli import main


def test_info_prints_both_sides(capsys, guv_dir):
    assert main(["info", str(guv_dir / "setup.json")]) == 0
    out = capsys.readouterr().out
    assert "imaging" in out and "illumination" in out
    assert "S " in out and "F " in out


@pytest.mark.parametrize("name", ["setup.json", "metadata.txt"])
def test_info_imports_only_what_it_prints(guv_dir, name):
    """``info`` reads a set-up and prints a table: no numba kernels, no scipy, no dask (issue 35: it
    loaded the whole imaging pipeline for a helper it did not use), in a fresh interpreter."""
    code = ("import sys\nfrom napari_vlfe.cli import main\n"
            f"assert main(['info', {str(guv_dir / name)!r}]) == 0\n"
            "print(sorted(m for m in ('numba', 'scipy', 'dask', 'napari', 'qtpy') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout
    assert out.strip().splitlines()[-1] == "[]"


def test_info_bad_file_exits_2(capsys, tmp_path):
    path = tmp_path / "bad.json"
    path.write_text("{}")
    assert main(["info", str(path)]) == 2
    assert "imaging: missing section" in capsys.readouterr().err


def test_module_entry_point(guv_dir):
    result = subprocess.run([sys.executable, "-m", "napari_vlfe", "info", str(guv_dir / "metadata.txt")],
                            capture_output=True, text=True, check=True)
    assert "imaging" in result.stdout


@pytest.mark.slow
@pytest.mark.xdist_group("wheel")  # the one demo run: the worker that holds the wheel fixtures
def test_demo_writes_outputs(wheel_demo):
    """``napari-vlfe demo`` (run once for the suite, from the installed wheel: ``wheel_demo``)."""
    tmp_path, *_ = wheel_demo
    assert (tmp_path / "report.md").is_file()
    assert (tmp_path / "raw_nominal_grid.png").stat().st_size > 10_000
    for name in ("guv_calibration.png", "guv_zstack.ome.tif", "guv_lenslet_grid.json", "microspheres_zstack.ome.tif",
                 "mask_S1.tif", "mask_S2.tif", "mask_S3.tif", "mask_SART50.tif", "mask_accuracy_time.md",
                 "microspheres_labels.tif", "mask_S2_through_T.tif", "dmd/binary_001.png", "dmd/sequence_image0.splash",
                 "dmd/sart_bitplane_sequence.json", "simulated_illumination_S2.ome.tif", "simulated_rerecording_S2.tif",
                 "guv_perspective_views.png", "microspheres_montage.png", "guv_zstack_wave.ome.tif",
                 "guv_modes_montage.png", "guv_series.ome.zarr/zarr.json", "closed_loop/session.nwb",
                 "closed_loop/session/loop.json", "closed_loop/calibration_T/calibration.json"):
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


def test_reconstruct_your_own_data_with_napari_lf_metadata(tmp_path, guv_dir):
    """`napari-vlfe reconstruct RAW`: white and dark frames and the reconstruction napari-LF's
    metadata.txt names (GUV: 15 slices 1 um apart around z = 0, supersampling 3) are the defaults;
    OME-TIFF with physical sizes and a report."""
    import tifffile

    out = tmp_path / "rec"
    assert main(["reconstruct", str(guv_dir / "Lightfield_GUVExperim1.tif"), "--out", str(out), "--quiet",
                 "--iterations", "3"]) == 0
    report = (out / "report.md").read_text()
    assert "Radiometry_GUVExperim1.tif" in report and "DarkFrame_GUVExperim1.tif" in report
    with tifffile.TiffFile(out / "zstack.ome.tif") as tif:
        stack = tif.asarray()
        ome = tif.ome_metadata
    # the default (rays) mode works on the lenslet grid: metadata's supersampling is said to be unused
    assert stack.shape[0] == 15 and "z from -7.00 to 7.00 um" in report and "supersampling 1" in report
    assert "The metadata's supersampling 3 is not used: the rays mode" in report
    d = 100 / 60  # lenslet pitch in the sample, um
    import re

    size_x = float(re.search(r'PhysicalSizeX="([0-9.eE+-]+)"', ome).group(1))
    size_z = float(re.search(r'PhysicalSizeZ="([0-9.eE+-]+)"', ome).group(1))
    assert size_x == pytest.approx(d, rel=1e-6) and size_z == pytest.approx(1.0)
    for name in ("focal_stack.ome.tif", "lenslet_grid.json", "calibration.png", "zstack_montage.png"):
        assert (out / name).stat().st_size > 300


@pytest.mark.slow
def test_reconstruct_the_distorted_sea_urchin(tmp_path):
    from pathlib import Path

    raw = Path(__file__).resolve().parent / "data" / "napari-lf-seaurchin" / "light_field.tif"
    out = tmp_path / "urchin"
    assert main(["reconstruct", str(raw), "--out", str(out), "--quiet", "--iterations", "1", "--depths=-5:5:5",
                 "--supersample", "1"]) == 0
    report = (out / "report.md").read_text()
    assert "117 x 118 lenslets" in report and "99 %: 0.2" in report


def test_reconstruct_in_wave_mode(tmp_path, guv_dir):
    """`--mode wave`: the light field deconvolved with the wave-optics PSF; z-stack with physical
    sizes, no focal stack (this mode makes none), the mode named in the report."""
    import numpy as np
    import tifffile

    out = tmp_path / "wave"
    assert main(["reconstruct", str(guv_dir / "Lightfield_GUVExperim1.tif"), "--mode", "wave", "--out", str(out),
                 "--quiet", "--iterations", "2", "--depths=-2:2:1"]) == 0
    report = (out / "report.md").read_text()
    assert "wave mode" in report and "Broxton" in report and "psf" in report
    with tifffile.TiffFile(out / "zstack.ome.tif") as tif:
        stack = tif.asarray()
    # metadata.txt's supersampling 3 over 28 x 28 lenslets, the depths given
    assert stack.shape == (5, 84, 84)
    assert not (out / "focal_stack.ome.tif").exists()
    assert "`focal_stack.ome.tif`" not in report and "no anti-aliasing" in report  # the default
    smoothed = tmp_path / "smoothed"
    assert main(["reconstruct", str(guv_dir / "Lightfield_GUVExperim1.tif"), "--mode", "wave", "--out", str(smoothed),
                 "--quiet", "--iterations", "2", "--depths=-2:2:1", "--antialias"]) == 0
    assert "depth-dependent anti-aliasing every iteration" in (smoothed / "report.md").read_text()
    with tifffile.TiffFile(smoothed / "zstack.ome.tif") as tif:
        antialiased = tif.asarray()
    assert antialiased.shape == stack.shape and antialiased.min() >= 0
    assert not np.allclose(antialiased, stack, rtol=1e-3)  # the flag reaches the deconvolution
    assert main(["reconstruct", str(guv_dir / "Lightfield_GUVExperim1.tif"), "--mode", "wave", "--out",
                 str(tmp_path / "both"), "--antialias", "--no-antialias"]) == 2


@pytest.mark.cluster
@pytest.mark.slow
def test_fast_mode_out_of_core_on_the_guv_sample(tmp_path, guv_dir):
    """With `--workers 2` the default mode is the fast one (the rays mode runs in memory) on napari-LF's
    GUV frame, whose metadata asks for supersampling 3: the chunked fast mode refocuses one voxel per
    lenslet, says so in the report and equals the in-memory fast reconstruction at supersampling 1
    within 1e-5 of the maximum."""
    import numpy as np
    import tifffile

    from napari_vlfe.core.io.ome_zarr import read_ome_zarr

    raw = guv_dir / "Lightfield_GUVExperim1.tif"
    common = ["--quiet", "--iterations", "4"]
    assert main(["reconstruct", str(raw), "--out", str(tmp_path / "whole"), "--supersample", "1", "--mode", "fast",
                 *common]) == 0
    out = tmp_path / "workers"
    assert main(["reconstruct", str(raw), "--out", str(out), "--workers", "2", *common]) == 0
    report = (out / "report.md").read_text()
    assert "supersampling 3 is not used" in report and "deconvolved in blocks of planes" in report
    with tifffile.TiffFile(tmp_path / "whole" / "zstack.ome.tif") as tif:
        whole = tif.asarray()
    stored = np.asarray(read_ome_zarr(out / "zstack.ome.zarr").data)
    np.testing.assert_allclose(stored, whole, rtol=0, atol=1e-5 * whole.max())
    assert "fast mode" in report
    # the user's own choice is refused, not overridden
    assert main(["reconstruct", str(raw), "--out", str(out), "--workers", "2", "--supersample", "2", *common]) == 2
    assert main(["reconstruct", str(raw), "--out", str(out), "--workers", "2", "--mode", "rays", *common]) == 2


@pytest.mark.cluster
@pytest.mark.slow
def test_memory_limited_workers_finish_with_dasks_defaults(tmp_path, guv_dir, capsys, monkeypatch):
    """Issue 35: with dask's own memory settings (spill at 70 % of the limit, pause at 80 %) a worker
    whose limit is a few times its working set pauses at rest and the run never ends. The CLI's
    workers neither spill nor pause, so at the smallest limit it accepts the run finishes, equal to
    the in-memory fast reconstruction; a limit below a worker at rest is refused at once, naming the
    minimum; workers killed by a limit the work outgrows end in one line, not a traceback."""
    import dask
    import distributed  # noqa: F401  (its config defaults load with it)
    import numpy as np
    import tifffile

    import napari_vlfe.core.cluster as cluster
    from napari_vlfe.core.io.ome_zarr import read_ome_zarr

    assert dask.config.get("distributed.worker.memory.pause") == 0.8  # dask's defaults, untouched here
    assert dask.config.get("distributed.worker.memory.spill") == 0.7
    raw = guv_dir / "Lightfield_GUVExperim1.tif"
    common = ["--quiet", "--iterations", "4", "--mode", "fast", "--supersample", "1"]
    assert main(["reconstruct", str(raw), "--out", str(tmp_path / "whole"), *common]) == 0
    capsys.readouterr()
    assert main(["reconstruct", str(raw), "--out", str(tmp_path / "low"), "--workers", "2", "--memory-limit", "150MiB",
                 *common]) == 2
    err = capsys.readouterr().err
    assert "MiB at rest" in err and "give at least" in err and len(err.strip().splitlines()) == 1
    minimum = float(err.split("give at least ")[1].split(" MiB")[0])
    limit = f"{int(np.ceil(minimum)) + 1}MiB"
    out = tmp_path / "limited"
    assert main(["reconstruct", str(raw), "--out", str(out), "--workers", "2", "--memory-limit", limit, *common]) == 0
    with tifffile.TiffFile(tmp_path / "whole" / "zstack.ome.tif") as tif:
        whole = tif.asarray()
    stored = np.asarray(read_ome_zarr(out / "zstack.ome.zarr").data)
    np.testing.assert_allclose(stored, whole, rtol=0, atol=1e-5 * whole.max())
    # past the check (a worker's rest taken as 50 MiB), a limit the workers' kernels alone outgrow kills them
    monkeypatch.setattr(cluster, "worker_rest_mib", lambda: 50.0)
    capsys.readouterr()
    assert main(["reconstruct", str(raw), "--out", str(tmp_path / "killed"), "--workers", "2", "--memory-limit",
                 "175MiB", *common]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "killed for passing their memory limit of 175.00 MiB" in err[-1]


@pytest.mark.cluster
@pytest.mark.slow
def test_reconstruct_out_of_core_on_local_workers(tmp_path, guv_dir):
    """`--workers 2 --tiles 10`: one frame in bands and tiles on two worker processes, written to
    OME-Zarr in tiles, equal to the in-memory `reconstruct` of the same frame within 1e-5 of the max."""
    import numpy as np
    import tifffile

    from napari_vlfe.core.io.ome_zarr import read_ome_zarr

    raw = guv_dir / "Lightfield_GUVExperim1.tif"
    common = ["--mode", "wave", "--quiet", "--iterations", "3", "--depths=-2:2:2", "--supersample", "2"]
    assert main(["reconstruct", str(raw), "--out", str(tmp_path / "whole"), *common]) == 0
    out = tmp_path / "tiles"
    assert main(["reconstruct", str(raw), "--out", str(out), "--workers", "2", "--tiles", "10", *common]) == 0
    report = (out / "report.md").read_text()
    assert "out of core" in report and "2 worker processes" in report and "10 x 10" in report
    stored = read_ome_zarr(out / "zstack.ome.zarr")
    assert stored.data.chunks[1][0] < stored.data.shape[1]
    with tifffile.TiffFile(tmp_path / "whole" / "zstack.ome.tif") as tif:
        whole = tif.asarray()
    np.testing.assert_allclose(np.asarray(stored.data), whole, rtol=0, atol=1e-5 * whole.max())
    assert main(["reconstruct", str(raw), "--out", str(out), "--workers", "2", "--scheduler", "tcp://x:1"]) == 2
    assert main(["reconstruct", str(raw), "--out", str(out), "--workers", "0"]) == 2


def test_reconstruct_says_what_it_looked_for(tmp_path, guv_dir, capsys):
    import shutil

    folder = tmp_path / "data"
    folder.mkdir()
    shutil.copy(guv_dir / "Lightfield_GUVExperim1.tif", folder / "Lightfield_GUVExperim1.tif")
    shutil.copy(guv_dir / "metadata.txt", folder / "metadata.txt")
    assert main(["reconstruct", str(folder / "Lightfield_GUVExperim1.tif"), "--out", str(tmp_path / "o"),
                 "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "no white frame" in err and "Radiometry_GUVExperim1.tif" in err and "radiometry" in err and "--white" in err


def test_frames_found_by_metadata_names_whatever_their_extension(tmp_path, guv_dir):
    """The dark frame metadata.txt names as .tif, stored as .png: found; a folder holding only the
    frames and napari-LF's metadata reconstructs with metadata's depths."""
    import shutil

    import imageio.v3 as iio
    import numpy as np
    import tifffile

    from napari_vlfe.core.imaging.pipeline import open_raw_lightfield

    folder = tmp_path / "data"
    folder.mkdir()
    for name in ("Lightfield_GUVExperim1.tif", "Radiometry_GUVExperim1.tif", "metadata.txt"):
        shutil.copy(guv_dir / name, folder / name)
    dark = tifffile.imread(guv_dir / "DarkFrame_GUVExperim1.tif")
    iio.imwrite(folder / "DarkFrame_GUVExperim1.png", dark)
    sample = open_raw_lightfield(folder / "Lightfield_GUVExperim1.tif")
    assert sample.dark_path.name == "DarkFrame_GUVExperim1.png" and np.array_equal(sample.dark, dark)
    assert sample.white_path.name == "Radiometry_GUVExperim1.tif"
    assert np.allclose(sample.depths_um, np.arange(-7, 8)) and sample.supersample == 3


def test_info_finds_the_raw_frame_beside_napari_lf_metadata(capsys):
    """The sea urchin's metadata.txt with its 2048 x 2048 frame beside it: the real field of view
    (2048 px x 7.4 um / 20 = 757.8 um), not one lenslet's."""
    from pathlib import Path

    metadata = Path(__file__).resolve().parent / "data" / "napari-lf-seaurchin" / "metadata.txt"
    assert main(["info", str(metadata)]) == 0
    out = capsys.readouterr().out
    assert "2048 x 2048 px" in out and "757.8 x 757.8 um" in out


def test_reconstruct_a_time_series_from_a_folder_and_a_stack(tmp_path, guv_dir):
    """A folder of frames (white and dark beside them) and a multi-page TIFF: one calibration,
    every frame, one (T, Z, Y, X) OME-Zarr store with physical sizes and the time between frames."""
    import shutil

    import numpy as np
    import tifffile

    from napari_vlfe.core.io.ome_zarr import read_ome_zarr

    folder = tmp_path / "series"
    folder.mkdir()
    for name in ("Radiometry_GUVExperim1.tif", "DarkFrame_GUVExperim1.tif", "metadata.txt", "setup.json"):
        shutil.copy(guv_dir / name, folder / name)
    raw = tifffile.imread(guv_dir / "Lightfield_GUVExperim1.tif")
    frames = np.stack([np.roll(raw, 15 * k, axis=1) for k in range(3)])
    for k, frame in enumerate(frames):
        tifffile.imwrite(folder / f"frame_{k:03d}.tif", frame)
    out = tmp_path / "out"
    assert main(["reconstruct", str(folder), "--out", str(out), "--quiet", "--iterations", "2",
                 "--depths=-1:1:1", "--interval", "0.1"]) == 0
    written = read_ome_zarr(out / "zstack.ome.zarr")
    assert written.data.shape[:2] == (3, 3) and written.scale[0] == pytest.approx(0.1)
    assert "series of 3 frames" in (out / "report.md").read_text()
    stack = tmp_path / "stack" / "frames.tif"
    stack.parent.mkdir()
    for name in ("Radiometry_GUVExperim1.tif", "DarkFrame_GUVExperim1.tif", "setup.json"):
        shutil.copy(guv_dir / name, stack.parent / name)
    tifffile.imwrite(stack, frames, photometric="minisblack")
    assert main(["reconstruct", str(stack), "--mode", "wave", "--out", str(tmp_path / "w"), "--quiet",
                 "--iterations", "1", "--depths=-1:1:1"]) == 0
    assert read_ome_zarr(tmp_path / "w" / "zstack.ome.zarr").data.shape == (3, 3, 84, 84)
    # written frame by frame (N series of one page): once read as its first frame, exit 0
    with tifffile.TiffWriter(stack) as writer:
        for frame in frames:
            writer.write(frame)
    assert main(["reconstruct", str(stack), "--out", str(tmp_path / "p"), "--quiet", "--iterations", "1",
                 "--depths=-1:1:1"]) == 0
    assert read_ome_zarr(tmp_path / "p" / "zstack.ome.zarr").data.shape[:2] == (3, 3)
    assert "series of 3 frames" in (tmp_path / "p" / "report.md").read_text()


@pytest.mark.slow
def test_cli_calibrates_and_runs_the_closed_loop_on_the_simulated_pair(tmp_path, capsys):
    from pynwb import NWBHDF5IO

    from napari_vlfe.cli import main

    assert main(["calibrate-devices", "--out", str(tmp_path / "T"), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "45 patterns" in printed and "truth:" in printed
    assert main(["closed-loop", "--calibration", str(tmp_path / "T"), "--iterations", "2", "--out",
                 str(tmp_path / "loop"), "--quiet"]) == 0
    assert "measured E/N" in capsys.readouterr().out
    with NWBHDF5IO(str(tmp_path / "loop" / "session.nwb"), "r") as io:
        assert len(io.read().intervals["photostimulation"]) == 2
    # a real-hardware run needs its set-up, white frame and calibration, and says which is missing
    assert main(["closed-loop", "--config", str(tmp_path / "none.cfg")]) == 2
    assert "--setup" in capsys.readouterr().err


@pytest.fixture(scope="module")
def labelled_session(tmp_path_factory):
    """A session folder with E/N/O labels on a small grid and the paper's 60x set-up: E spheres deep,
    N spheres in front of them, as a user saves it from napari."""
    import numpy as np

    from napari_vlfe.core.grid import VolumeGrid
    from napari_vlfe.core.io.session import Session, save_session
    from napari_vlfe.core.optics.presets import paper_60x_setup

    setup = paper_60x_setup()
    grid = VolumeGrid.centred(np.linspace(-12, 12, 9), 24, 24, 2.5, 2.5)
    labels = np.zeros(grid.shape, np.uint8)
    labels[6, 8:12, 8:12] = 1
    labels[2, 8:12, 8:12] = 2
    labels[6, 14:17, 14:17] = 1
    folder = tmp_path_factory.mktemp("session") / "targets"
    save_session(Session(setup=setup, grid=grid, labels=labels), folder)
    return folder, labels, grid


def test_mask_from_a_session_puts_no_light_on_n(labelled_session, tmp_path, capsys):
    """``napari-vlfe mask``: S2 lights no ray through N (the paper's definition), so the predicted light
    read back by tifffile from the OME-TIFF is 0 on every N voxel, with the grid's physical sizes, and
    the DMD frame read back as a PNG by imageio has its mirrors on."""
    import json

    import imageio.v3 as iio
    import numpy as np
    import tifffile

    folder, labels, grid = labelled_session
    assert main(["mask", str(folder), "--strategy", "S2", "--out", str(tmp_path), "--quiet"]) == 0
    assert "S2 mask: contrast E/N inf" in capsys.readouterr().out
    with tifffile.TiffFile(tmp_path / "illumination_S2.ome.tif") as tif:
        light = tif.asarray()
        pixels = tif.ome_metadata
    assert light.shape == labels.shape
    assert np.all(light[labels == 2] == 0) and light[labels == 1].max() > 0 and np.all(light[labels == 0] == 0)
    assert f'PhysicalSizeZ="{grid.spacing_um[0]}"' in pixels and f'PhysicalSizeX="{grid.spacing_um[2]}"' in pixels
    mask = tifffile.imread(tmp_path / "mask_S2.tif")
    assert mask.shape == (22, 22, 35, 46) and set(np.unique(mask)) <= {0.0, 1.0}
    record = json.loads((tmp_path / "mask_S2.json").read_text())
    assert record["contrast"] is None and record["n_leakage_zero"] and record["dmd_frames"] == 1
    assert record["illumination_side"] == "the session's set-up"
    frame = iio.imread(tmp_path / "dmd_S2" / "frame_000.png")
    assert frame.shape == (768, 1024) and 0 < np.count_nonzero(frame) < frame.size


def test_mask_from_an_ome_tiff_with_a_dose_and_a_comparison(labelled_session, tmp_path, guv_dir):
    import json

    import numpy as np

    from napari_vlfe.core.grid import Volume
    from napari_vlfe.core.io.volume_io import write_ome_tiff

    _, labels, grid = labelled_session
    source = write_ome_tiff(Volume(labels, grid, "labels"), tmp_path / "labels.ome.tif")
    out = tmp_path / "out"
    assert main(["mask", str(source), "--setup", str(guv_dir / "setup.json"), "--strategy", "dose", "--dose", "0.1",
                 "--budget", "0.02", "--compare", "--out", str(out), "--quiet"]) == 0
    record = json.loads((out / "mask_dose.json").read_text())
    assert record["dose"]["budgets_met"] and record["dmd_rounding"] == "down"
    assert record["dmd_frames"] == 6 and record["dose"]["targets"]  # grey levels: six bit planes
    assert [c["strategy"] for c in record["compare"]] == ["S1", "S2", "S3", "SART 1", "SART 10", "SART 50"]
    assert np.isfinite([c["time_s"] for c in record["compare"]]).all()


def test_mask_refuses_objects_and_a_missing_file(labelled_session, tmp_path, capsys):
    import numpy as np

    from napari_vlfe.core.grid import Volume
    from napari_vlfe.core.io.volume_io import write_ome_tiff

    _, labels, grid = labelled_session
    objects = write_ome_tiff(Volume((labels * 3).astype(np.uint8), grid, "objects"), tmp_path / "objects.ome.tif")
    assert main(["mask", str(objects), "--out", str(tmp_path / "o")]) == 2
    assert "labels must be 0 (O), 1 (E) or 2 (N)" in capsys.readouterr().err
    assert main(["mask", str(tmp_path / "missing.ome.tif"), "--out", str(tmp_path / "o")]) == 2
    assert "labels not found" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.cluster
def test_reconstruct_on_a_scheduler_and_workers_started_apart_with_relative_paths(tmp_path, guv_dir):
    """A `dask scheduler` and two `dask worker` processes started on their own, in a folder of their
    own; the CLI runs from a third folder with a relative series folder and a relative --out. Every
    path is made absolute before the tasks are built, so every chunk reaches the store (before,
    the workers wrote the chunks into their own folder and the CLI reported success)."""
    import json
    import os
    import shutil
    import subprocess
    import sys
    import time

    import numpy as np
    import tifffile

    from napari_vlfe.core.io.ome_zarr import read_ome_zarr

    dask_cli = Path(sys.executable).with_name("dask")
    workers_dir, cli_dir = tmp_path / "workers", tmp_path / "cli"
    workers_dir.mkdir()
    series = cli_dir / "series"
    series.mkdir(parents=True)
    for name in ("Radiometry_GUVExperim1.tif", "DarkFrame_GUVExperim1.tif", "metadata.txt", "setup.json"):
        shutil.copy(guv_dir / name, series / name)
    raw = tifffile.imread(guv_dir / "Lightfield_GUVExperim1.tif")
    for k in range(3):
        tifffile.imwrite(series / f"frame_{k:03d}.tif", np.roll(raw, 15 * k, axis=1))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
    scheduler_file = tmp_path / "scheduler.json"
    scheduler = subprocess.Popen([str(dask_cli), "scheduler", "--scheduler-file", str(scheduler_file), "--port", "0",
                                  "--dashboard-address", ":0", "--no-dashboard"], cwd=workers_dir, env=env,
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    worker = None
    try:
        deadline = time.monotonic() + 60
        while not scheduler_file.is_file() and time.monotonic() < deadline:
            time.sleep(0.2)
        address = json.loads(scheduler_file.read_text())["address"]
        worker = subprocess.Popen([str(dask_cli), "worker", address, "--nworkers", "2", "--nthreads", "1",
                                   "--no-dashboard", "--local-directory", str(workers_dir)], cwd=workers_dir, env=env,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        args = ["reconstruct", "series", "--scheduler", address, "--quiet", "--iterations", "2", "--depths=-1:1:1"]
        run = subprocess.run([sys.executable, "-m", "napari_vlfe", *args, "--out", "rel/out"],
                             cwd=cli_dir, env=env, capture_output=True, text=True, timeout=600)
        # the count that catches it: paths left relative (as before the fix), the workers write
        # into their own folder, and the CLI says so in one line, exit 2
        unfixed = ("import os, sys, types; import napari_vlfe.core.io.ome_zarr as oz; "
                   "oz.os = types.SimpleNamespace(path=types.SimpleNamespace(abspath=lambda p: p)); "
                   "from napari_vlfe.cli import main; sys.exit(main(sys.argv[1:]))")
        lost = subprocess.run([sys.executable, "-c", unfixed, *args, "--out", "rel/lost"], cwd=cli_dir, env=env,
                              capture_output=True, text=True, timeout=600)
    finally:
        for process in (worker, scheduler):
            if process is not None:
                process.terminate()
                process.wait(timeout=60)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-3000:]
    store = cli_dir / "rel" / "out" / "zstack.ome.zarr"
    written = read_ome_zarr(store)  # refuses a store with a chunk missing
    assert written.data.shape[:2] == (3, 3) and np.isfinite(np.asarray(written.data)).all()
    assert np.asarray(written.data).max() > 0
    assert not list(workers_dir.rglob("zstack.ome.zarr"))  # nothing written into the workers' folder
    lines = [line for line in lost.stderr.splitlines() if line.strip()]
    assert lost.returncode == 2 and len(lines) == 1 and "chunks of ['s0'] did not reach the store" in lines[0], lost.stderr
    assert not (cli_dir / "rel" / "lost" / "zstack.ome.zarr").exists()


def test_threads_option_bounds_the_reconstruction(tmp_path, guv_dir, monkeypatch):
    """``--threads 1``: the core call runs with one numba and FFT thread and one BLAS thread."""
    import numba
    from threadpoolctl import threadpool_info

    import napari_vlfe.core.imaging.pipeline as pipeline
    from napari_vlfe.core.threads import current_threads

    seen = {}
    original = pipeline.reconstruct

    def recording(*args, **kwargs):
        seen["numba"], seen["threads"] = numba.get_num_threads(), current_threads()
        seen["blas"] = {p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"}
        return original(*args, **kwargs)

    monkeypatch.setattr(pipeline, "reconstruct", recording)
    out = tmp_path / "one_thread"
    assert main(["reconstruct", str(guv_dir / "Lightfield_GUVExperim1.tif"), "--out", str(out), "--quiet",
                 "--depths=-2:2:2", "--iterations", "2", "--threads", "1"]) == 0
    assert seen == {"numba": 1, "threads": 1, "blas": {1}}
    assert (out / "zstack.ome.tif").is_file()


def test_threads_option_refuses_nonsense(tmp_path, guv_dir, capsys, monkeypatch):
    assert main(["reconstruct", str(guv_dir / "Lightfield_GUVExperim1.tif"), "--out", str(tmp_path / "a"),
                 "--threads", "0"]) == 2
    assert "--threads: expected a whole number >= 1" in capsys.readouterr().err
    monkeypatch.setenv("NAPARI_VLFE_THREADS", "lots")
    assert main(["reconstruct", str(guv_dir / "Lightfield_GUVExperim1.tif"), "--out", str(tmp_path / "b"),
                 "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "NAPARI_VLFE_THREADS must be a positive whole number" in err and len(err.strip().splitlines()) == 1
