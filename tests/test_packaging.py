"""The wheel a user installs works on its own: built from this tree, installed into a fresh virtual
environment, it runs the demo from outside the checkout with its own sample data."""

import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.xdist_group("wheel")


def test_wheel_holds_sample_data_licence_and_manifest(wheel):
    import napari_vlfe

    names = zipfile.ZipFile(wheel).namelist()
    assert "napari_vlfe/napari.yaml" in names
    # every file of the top-level sample_data/, and nothing else, under napari_vlfe/sample_data
    shipped = {p.relative_to(ROOT).as_posix() for p in (ROOT / "sample_data").rglob("*") if p.is_file()}
    assert "sample_data/guv/Lightfield_GUVExperim1.tif" in shipped and "sample_data/scenes/fig3_S2.json" in shipped
    assert {n.removeprefix("napari_vlfe/") for n in names if n.startswith("napari_vlfe/sample_data/")} == shipped
    assert not any(n.startswith("sample_data/") for n in names)
    metadata = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith("METADATA"))).decode()
    assert "License-Expression: BSD-3-Clause" in metadata
    assert f"Version: {napari_vlfe.__version__}" in metadata
    assert any(n.endswith("licenses/LICENSE") for n in names)
    assert not any(n.startswith(("benchmarks/", "tests/")) for n in names)


@pytest.mark.slow
def test_wheel_in_a_fresh_venv_runs_the_demo(wheel_demo):
    """The demo, run once for the whole suite by the ``wheel_demo`` fixture: the wheel installed in a
    fresh environment (never the checkout's src/), ``python -m napari_vlfe demo`` from outside it."""
    out, where, samples, fresh_site = wheel_demo
    assert Path(where).is_relative_to(fresh_site), where
    # the installed package finds its own copy of the samples (never the checkout's sample_data/)
    assert Path(samples) == Path(fresh_site) / "napari_vlfe" / "sample_data", samples
    assert (Path(samples) / "guv" / "Lightfield_GUVExperim1.tif").is_file()
    assert (Path(samples) / "guv" / "CREDIT.md").is_file()
    assert sorted(p.name for p in (Path(samples) / "scenes").glob("*.json")) == sorted(
        p.name for p in (ROOT / "sample_data" / "scenes").glob("*.json"))
    assert (out / "report.md").stat().st_size > 1000
    assert (out / "guv_zstack.ome.tif").stat().st_size > 10_000


def test_checkout_keeps_samples_at_the_top_level_and_finds_them():
    """The project's layout: ``sample_data/`` beside ``src/`` and ``tests/``; the package folder holds
    none, and an editable checkout resolves the top-level folder."""
    import os

    from napari_vlfe import sample_data_dir

    assert (ROOT / "sample_data" / "guv" / "Lightfield_GUVExperim1.tif").is_file()
    assert (ROOT / "sample_data" / "guv" / "CREDIT.md").is_file()
    assert not (ROOT / "src" / "napari_vlfe" / "sample_data").exists()
    if not os.environ.get("NAPARI_VLFE_SAMPLE_DATA"):
        assert sample_data_dir() == ROOT / "sample_data"


def test_sample_folder_override_and_missing_samples(tmp_path, monkeypatch):
    from napari_vlfe import _paths

    monkeypatch.setenv("NAPARI_VLFE_SAMPLE_DATA", str(tmp_path))
    assert _paths.sample_data_dir() == tmp_path
    monkeypatch.delenv("NAPARI_VLFE_SAMPLE_DATA")
    # a package whose samples are gone, outside any checkout: the error names where it looked
    fake = tmp_path / "site" / "napari_vlfe" / "_paths.py"
    fake.parent.mkdir(parents=True)
    monkeypatch.setattr(_paths, "__file__", str(fake))
    monkeypatch.setattr(_paths.resources, "files", lambda name: fake.parent)
    with pytest.raises(FileNotFoundError, match="NAPARI_VLFE_SAMPLE_DATA"):
        _paths.sample_data_dir()
