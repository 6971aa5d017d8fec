"""The core, the device protocol and the npe2 modules import no GUI; the package starts light."""

import json
import pkgutil
import subprocess
import sys

import napari_vlfe.core

GUI = ("qtpy", "PyQt5", "PyQt6", "PySide2", "PySide6", "magicgui", "vispy", "napari")


def _run(code: str) -> dict:
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr
    return json.loads(result.stdout.strip().splitlines()[-1])


def _loaded(prefixes) -> str:
    wanted = tuple(prefixes)
    return f"import sys, json; print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in {wanted!r})))"


def test_every_core_module_imports_no_gui():
    modules = [m.name for m in pkgutil.walk_packages(napari_vlfe.core.__path__, "napari_vlfe.core.")]
    assert len(modules) > 25  # the walk found the subpackages, not only the top
    code = "; ".join(f"import {m}" for m in modules + ["napari_vlfe.device.protocol", "napari_vlfe.device.driver",
                                                         "napari_vlfe.device.virtual", "napari_vlfe.device.frames"])
    assert _run(code + "; " + _loaded(GUI)) == []


def test_npe2_reader_writer_and_sample_data_run_without_gui(tmp_path):
    """Not only imported: a session is written, found by the reader and read, a sample is built and a
    mask layer written as DMD frames, all in a fresh interpreter with no GUI module loaded."""
    code = f"""
import numpy as np
from napari_vlfe import _reader, _sample_data, _writer
from napari_vlfe.core.grid import VolumeGrid
from napari_vlfe.core.io.session import Session, save_session
from napari_vlfe.core.optics.presets import paper_60x_setup
from napari_vlfe.core.optics.rays import RayBundle
setup = paper_60x_setup()
grid = VolumeGrid((3, 4, 5), (1.0, 1.0, 1.0))
labels = np.zeros(grid.shape, np.uint8); labels[1, 2, 2] = 1
rays = RayBundle(setup.illumination, 4, 3, 3)
mask = np.zeros(rays.shape, np.float32); mask[0, 0, 1, 1] = 1
save_session(Session(setup=setup, grid=grid, labels=labels, masks={{"S2": (mask, rays)}}), r"{tmp_path}/session")
layers = _reader.get_reader(r"{tmp_path}/session")(r"{tmp_path}/session")
assert [kind for _, _, kind in layers] == ["labels", "image"]
assert layers[0][1]["colormap"][1] == "#ff3030"
_sample_data.microsphere_lightfield(); _sample_data.microsphere_ground_truth()
_writer.write_dmd_frames(r"{tmp_path}/frames.png", layers[1][0], layers[1][1])
""" + _loaded(GUI)
    assert _run(code) == []


def test_package_core_and_cli_import_without_heavy_modules():
    # start-up: the kernels' modules (numba, scipy, dask) load when a step needs them, not on import;
    # the time this saves is measured in benchmarks/startup.py
    code = "import napari_vlfe, napari_vlfe.core, napari_vlfe.cli, napari_vlfe.core.optics; " + _loaded(
        ("numba", "llvmlite", "scipy", "dask", "skimage", "tifffile", "h5py", "matplotlib") + GUI)
    assert _run(code) == []
