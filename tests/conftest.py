import os
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def pytest_ignore_collect(collection_path, config):
    """With ``-m "... and not gui"`` the widget tests are not even imported (their modules import
    Qt, magicgui and napari's window: seconds on a busy machine, for tests that would be deselected)."""
    clauses = [c.strip() for c in (config.getoption("markexpr") or "").split(" and ")]
    if "not gui" in clauses and collection_path.name == "widgets" and collection_path.parent == Path(__file__).parent:
        return True
    return None


def pytest_collection_modifyitems(config, items):
    """The slow tests first (stable otherwise): with two test processes the long ones start early
    and the many short ones fill in around them, instead of one long test ending the run alone."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


@pytest.fixture(autouse=True, scope="session")
def _one_numba_thread():
    """Numba's parallel threads collapse on a loaded 2-core machine; tests run on one."""
    import numba

    numba.set_num_threads(1)
    yield


@pytest.fixture(scope="session")
def guv_dir():
    from napari_vlfe import sample_data_dir

    return sample_data_dir() / "guv"


@pytest.fixture
def paper_40x_side():
    """The paper's Fig. 4 illumination side: 40x/0.95 NA dry, m = 125 um, 470 nm, p = 13.7 um DMD."""
    from napari_vlfe.core.optics.sampling import MicrolensArray, Objective, OpticalSide, PixelDevice

    def make(pitch_um=125.0):
        return OpticalSide(
            objective=Objective(40, 0.95, 1.0),
            microlens_array=MicrolensArray(pitch_um, pitch_um * 40 / (2 * 0.95)),
            device=PixelDevice(13.7, 1024, 768, "dmd"),
            wavelength_nm=470,
            name="illumination",
        )

    return make


@pytest.fixture(scope="session")
def small_side():
    """A small imaging side for synthetic tests: 40x/0.95 dry, 125 um lenslets, 7.4 um pixels."""
    from napari_vlfe.core.optics.sampling import MicrolensArray, Objective, OpticalSide, PixelDevice

    return OpticalSide(Objective(40, 0.95, 1.0), MicrolensArray(125, 2631), PixelDevice(7.4, 2048, 2048), 470)


@pytest.fixture(scope="session")
def guv_frames(guv_dir):
    from napari_vlfe.core.imaging.raw_io import read_raw_image

    return {
        "raw": read_raw_image(guv_dir / "Lightfield_GUVExperim1.tif"),
        "white": read_raw_image(guv_dir / "Radiometry_GUVExperim1.tif"),
        "dark": read_raw_image(guv_dir / "DarkFrame_GUVExperim1.tif"),
    }


@pytest.fixture(scope="session")
def guv_lightfield(guv_dir, guv_frames):
    from napari_vlfe.core.imaging.calibration import calibrate_lenslet_grid
    from napari_vlfe.core.imaging.lightfield import decode_lightfield
    from napari_vlfe.core.imaging.raw_io import correct_raw
    from napari_vlfe.core.optics.setup_io import load_setup

    side = load_setup(guv_dir / "setup.json").imaging
    grid = calibrate_lenslet_grid(guv_frames["white"], side.lenslet_pitch_px, dark=guv_frames["dark"])
    corrected = correct_raw(guv_frames["raw"], guv_frames["dark"], guv_frames["white"])
    return decode_lightfield(corrected, grid, side)


# -- the closed loop against Micro-Manager devices (pymmcore-plus UniMMCore) ----------------------
# One simulated microscope at the GUV recording's scale (28 x 28 lenslets of 15 x 15 pixels, the
# paper's 60x DMD path), its calibration through the devices and one ten-iteration loop, shared by
# the device, loop, record and CLI tests (the calibration takes ~10 s, the loop ~20 s).
LOOP_MISALIGNMENT = dict(shift_um=(1.2, -0.8), scale=1.01, blur_lenslets=0.5, noise=0.01)
LOOP_DRIFT_UM_PER_FRAME = (0.0, 0.3, -0.2)


@pytest.fixture(scope="session")
def guv_setup(guv_dir):
    from napari_vlfe.core.optics.setup_io import load_setup

    return load_setup(guv_dir / "setup.json")


@pytest.fixture(scope="session")
def loop_world(guv_setup):
    import logging

    from napari_vlfe.core.illumination.structured_light import Misalignment
    from napari_vlfe.core.simulation.microscope import drifting_vesicles

    logging.getLogger("pymmcore-plus").setLevel(logging.CRITICAL)  # "no Micro-Manager installation": none needed
    return drifting_vesicles(guv_setup.imaging, guv_setup.illumination, dmd_shape=(1080, 1920),
                             misalignment=Misalignment(**LOOP_MISALIGNMENT), drift_um_per_frame=LOOP_DRIFT_UM_PER_FRAME)


@pytest.fixture(scope="session")
def loop_calibration(loop_world, guv_setup):
    """(lenslet grid, white frame, DeviceCalibration) measured through a UniMMCore's SLM and camera."""
    from napari_vlfe.core.closed_loop import calibrate_through_devices
    from napari_vlfe.core.imaging.calibration import calibrate_lenslet_grid
    from napari_vlfe.device.mm import CAMERA_LABEL, simulated_core

    core, _, _ = simulated_core(loop_world)
    white = loop_world.white()
    grid = calibrate_lenslet_grid(white, guv_setup.imaging.lenslet_pitch_px)
    core.setProperty(CAMERA_LABEL, "sample", "mirror")
    calibration = calibrate_through_devices(core, guv_setup.imaging, guv_setup.illumination, grid, white=white)
    core.unloadAllDevices()
    return grid, white, calibration


@pytest.fixture(scope="session")
def loop_run(loop_world, loop_calibration, guv_setup):
    """Ten iterations of the loop (strategy S1) on a fresh core: (core, slm, camera, LoopResult)."""
    from napari_vlfe.core.closed_loop import LoopSetup, run_closed_loop
    from napari_vlfe.device.mm import simulated_core

    grid, white, calibration = loop_calibration
    core, slm, camera = simulated_core(loop_world)
    setup = LoopSetup(guv_setup.imaging, guv_setup.illumination, grid, calibration.calibration, white=white,
                      strategy="S1")
    return core, slm, camera, run_closed_loop(core, setup, 10)


# -- the wheel, and the demo run once for the whole suite, from the wheel ---------------------------

@pytest.fixture(scope="session")
def wheel(tmp_path_factory) -> Path:
    """The wheel a user installs, built from this tree."""
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(out),
                    str(ROOT)], check=True, capture_output=True, text=True)
    (path,) = out.glob("napari_vlfe-*.whl")
    return path


@pytest.fixture(scope="session")
def wheel_demo(wheel, tmp_path_factory):
    """``python -m napari_vlfe demo`` of the wheel in a fresh virtual environment, from a folder
    outside the checkout: (output folder, where napari_vlfe was imported from, where it found its
    sample data, the environment's site-packages). The CLI's and the packaging tests both read this
    one run."""
    base = tmp_path_factory.mktemp("fresh")
    env_dir = base / "venv"
    venv.EnvBuilder(with_pip=False).create(env_dir)
    python = env_dir / "bin" / "python"
    fresh_site = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                                check=True, capture_output=True, text=True).stdout.strip()
    # the wheel goes into the fresh environment's own site-packages; its dependencies (numpy, numba,
    # ...) come from this test environment's site-packages through a .pth path, which Python adds
    # after the fresh site-packages and without running the editable-install hooks it holds, so the
    # checkout's src/ can never be what gets imported
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", fresh_site, str(wheel)],
                   check=True, capture_output=True, text=True)
    Path(fresh_site, "test-deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "NAPARI_VLFE_SAMPLE_DATA")}
    where, samples = subprocess.run(
        [str(python), "-c", "import napari_vlfe; print(napari_vlfe.__file__); print(napari_vlfe.sample_data_dir())"],
        cwd=base, env=env, check=True, capture_output=True, text=True).stdout.split()
    out = base / "demo"
    run = subprocess.run([str(python), "-m", "napari_vlfe", "demo", "--quiet", "--out", str(out)], cwd=base,
                         env=env, capture_output=True, text=True)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-4000:]
    return out, where, samples, fresh_site


# -- one dask.distributed cluster for the tests that only need "a real cluster" --------------------

@pytest.fixture(scope="session")
def dask_cluster():
    """Two worker processes of one thread each, started once for the session (a worker process
    costs seconds to start); tests that need memory limits or other settings start their own."""
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        yield cluster


@pytest.fixture
def dask_client(dask_cluster):
    """A client of the session cluster, its own for each test (closed after, releasing its data)."""
    import distributed

    with distributed.Client(dask_cluster) as client:
        yield client
