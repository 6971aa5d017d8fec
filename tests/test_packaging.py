"""The wheel a user installs works on its own: built from this tree, installed into a fresh virtual
environment, it runs the demo from outside the checkout with its own sample data."""

import os
import subprocess
import sys
import sysconfig
import venv
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(out),
                    str(ROOT)], check=True, capture_output=True, text=True)
    (path,) = out.glob("napari_vlfe-*.whl")
    return path


def test_wheel_holds_sample_data_licence_and_manifest(wheel):
    import napari_vlfe

    names = zipfile.ZipFile(wheel).namelist()
    assert "napari_vlfe/napari.yaml" in names
    assert "napari_vlfe/sample_data/guv/Lightfield_GUVExperim1.tif" in names
    assert "napari_vlfe/sample_data/scenes/fig3_S2.json" in names
    metadata = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith("METADATA"))).decode()
    assert "License-Expression: BSD-3-Clause" in metadata
    assert f"Version: {napari_vlfe.__version__}" in metadata
    assert any(n.endswith("licenses/LICENSE") for n in names)
    assert not any(n.startswith(("benchmarks/", "tests/")) for n in names)


def test_wheel_in_a_fresh_venv_runs_the_demo(wheel, tmp_path):
    env_dir = tmp_path / "venv"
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
    where = subprocess.run([str(python), "-c", "import napari_vlfe; print(napari_vlfe.__file__)"], cwd=tmp_path,
                           env=env, check=True, capture_output=True, text=True).stdout.strip()
    assert Path(where).is_relative_to(fresh_site), where
    out = tmp_path / "demo"
    run = subprocess.run([str(python), "-m", "napari_vlfe", "demo", "--quiet", "--out", str(out)], cwd=tmp_path,
                         env=env, capture_output=True, text=True)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-4000:]
    assert (out / "report.md").stat().st_size > 1000
    assert (out / "guv_zstack.ome.tif").stat().st_size > 10_000
