"""The wheel a user installs works on its own: built from this tree, installed into a fresh virtual
environment, it runs the demo from outside the checkout with its own sample data."""

import zipfile
from pathlib import Path

import pytest

pytestmark = pytest.mark.xdist_group("wheel")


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


@pytest.mark.slow
def test_wheel_in_a_fresh_venv_runs_the_demo(wheel_demo):
    """The demo, run once for the whole suite by the ``wheel_demo`` fixture: the wheel installed in a
    fresh environment (never the checkout's src/), ``python -m napari_vlfe demo`` from outside it."""
    out, where, fresh_site = wheel_demo
    assert Path(where).is_relative_to(fresh_site), where
    assert (out / "report.md").stat().st_size > 1000
    assert (out / "guv_zstack.ome.tif").stat().st_size > 10_000
