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


def test_metadata_says_what_is_tested_and_what_the_extras_need(wheel):
    """The index page's facts: the Python versions the suite runs on, the paper, keywords; every
    extra with pymmcore-plus says it needs numpy 2; the description shows no image link an index
    page could not resolve."""
    import re
    import sys

    names = zipfile.ZipFile(wheel).namelist()
    metadata = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith("METADATA"))).decode()
    tested = f"{sys.version_info.major}.{sys.version_info.minor}"
    assert f"Classifier: Programming Language :: Python :: {tested}" in metadata
    assert f"Requires-Python: >={tested}" in metadata
    assert "Project-URL: Paper, https://doi.org/10.1038/srep29193" in metadata
    assert "Keywords: " in metadata and "optogenetics" in metadata
    for extra in ("micromanager", "all", "testing"):
        requires = [line for line in metadata.splitlines() if line.startswith("Requires-Dist:") and f'extra == "{extra}"' in line]
        if any("pymmcore-plus" in line for line in requires):
            assert any(line.startswith("Requires-Dist: numpy>=2") for line in requires), extra
    description = metadata.split("\n\n", 1)[1]
    assert "napari-vlfe" in description and not re.search(r"!\[[^\]]*\]\((?!https?://)", description)


@pytest.mark.slow
def test_sdist_holds_the_tests_the_samples_and_the_docs(tmp_path):
    """The source distribution can run its own tests: every test module and conftest, the test
    data, the samples (which the wheel built from it carries) and the docs the README points to."""
    import subprocess
    import sys
    import tarfile

    subprocess.run([sys.executable, "-m", "build", "--sdist", "--no-isolation", "-o", str(tmp_path), str(ROOT)],
                   check=True, capture_output=True, text=True)
    (sdist,) = tmp_path.glob("napari_vlfe-*.tar.gz")
    with tarfile.open(sdist) as archive:
        names = {name.split("/", 1)[1] for name in archive.getnames() if "/" in name}
    in_tree = {p.relative_to(ROOT).as_posix() for p in (ROOT / "tests").rglob("*")
               if p.is_file() and "__pycache__" not in p.parts and p.suffix != ".pyc"}
    assert in_tree <= names, sorted(in_tree - names)[:10]
    assert {"tests/conftest.py", "sample_data/guv/Lightfield_GUVExperim1.tif", "docs/images/workspace_guv.png",
            "setup.py", "MANIFEST.in"} <= names


@pytest.mark.slow
def test_an_extra_that_cannot_resolve_fails_at_once_naming_numpy():
    """pymmcore-plus needs numpy 2; asked for the micromanager extra beside numpy<2, pip fails in
    seconds with the conflict named (it backtracked for over 11 minutes before the extra said so)."""
    import subprocess
    import sys
    import time

    start = time.monotonic()
    run = subprocess.run([sys.executable, "-m", "pip", "install", "--dry-run", "--no-build-isolation",
                          f"{ROOT}[micromanager]", "numpy<2"], capture_output=True, text=True, timeout=120)
    seconds = time.monotonic() - start
    output = run.stdout + run.stderr
    if "conflict is caused by" not in output and "No matching distribution" in output:
        pytest.skip("no package index reachable for pip to resolve against")
    assert run.returncode != 0 and seconds < 60, (seconds, output[-1500:])
    assert 'depends on numpy>=2; extra == "micromanager"' in output, output[-1500:]
