"""Loop sessions on disk (OME-Zarr read back by ome-zarr's reader) and as NWB (read back by pynwb)."""

import json

import numpy as np
import pytest

from napari_vlfe.core.io.loop_records import export_nwb, is_loop_session, load_loop_session, save_loop_session

pytestmark = pytest.mark.xdist_group("loop")


@pytest.fixture(scope="module")
def saved(loop_run, tmp_path_factory):
    result = loop_run[3]
    folder = tmp_path_factory.mktemp("loop") / "session"
    save_loop_session(result, folder, description="ten iterations on the simulated pair")
    return result, folder


@pytest.mark.slow
def test_session_reads_back(saved):
    result, folder = saved
    assert is_loop_session(folder)
    session = load_loop_session(folder)
    assert len(session.records) == 10
    for name in ("patterns", "labels"):
        np.testing.assert_array_equal(np.asarray(session.array(name)), getattr(result, name))
    np.testing.assert_allclose(np.asarray(session.array("zstack_masked")), result.zstack_masked, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(session.array("raw_widefield")), result.raw_widefield)
    assert session.grid == result.grid
    assert session.records[3]["targeted"] == result.records[3].targeted
    from napari_vlfe.core.io.ome_zarr import read_ome_zarr

    zstacks = read_ome_zarr(folder / "zstack_widefield.ome.zarr")
    assert zstacks.axes == ("t", "z", "y", "x") and zstacks.scale[1:] == pytest.approx(result.grid.spacing_um)
    assert zstacks.units[1:] == ("micrometer",) * 3


@pytest.mark.slow
def test_saving_again_replaces_the_whole_set(saved, tmp_path):
    result, _ = saved
    folder = tmp_path / "s"
    save_loop_session(result, folder)
    first = json.loads((folder / "loop.json").read_text())["started_at"]
    save_loop_session(result, folder)
    assert json.loads((folder / "loop.json").read_text())["started_at"] != first
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s"]  # no staging or old folder left
    other = tmp_path / "not-a-session"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    with pytest.raises(ValueError, match="not overwriting"):
        save_loop_session(result, other)


def test_nwb_holds_one_stimulation_per_pattern(saved, tmp_path):
    from pynwb import NWBHDF5IO

    result, folder = saved
    path = export_nwb(folder, tmp_path / "loop.nwb", laser_power_mw=2.0)
    with NWBHDF5IO(str(path), "r") as io:
        nwb = io.read()
        table = nwb.intervals["photostimulation"].to_dataframe()
        assert len(table) == 10
        starts = np.array([r.start_s for r in result.records])
        np.testing.assert_allclose(table["start_time"], starts)
        np.testing.assert_allclose(table["stop_time"] - table["start_time"], [r.exposure_ms / 1000 for r in result.records])
        assert [list(v) for v in table["targeted"]] == [r.targeted for r in result.records]
        assert [list(v) for v in table["spared"]] == [r.spared for r in result.records]
        np.testing.assert_allclose(table["measured_contrast"], [r.measured_contrast for r in result.records])
        shown = nwb.stimulus["dmd_pattern_shown"]
        library = nwb.stimulus_template["dmd_patterns"]
        assert shown.indexed_images is library and len(shown.data) == 10
        images = [library.order_of_images[int(k)] for k in shown.data[:]]  # what was shown, in order
        for k in (0, 4, 9):
            np.testing.assert_array_equal(images[k].data[:], result.patterns[k])
        # each distinct pattern once: an image counts when no earlier one equals it
        patterns = result.patterns
        n_distinct = sum(not any(np.array_equal(patterns[j], patterns[k]) for j in range(k)) for k in range(len(patterns)))
        assert len(library.images) == n_distinct
        np.testing.assert_allclose(shown.timestamps[:], starts)
        power = nwb.stimulus["excitation_power"]
        assert power.unit == "watts" and power.data.shape == (20,)
        wide = result.info["widefield_mirrors"]
        np.testing.assert_allclose(power.data[0::2], 2e-3 * np.array([r.mirrors_on for r in result.records]) / wide)
        assert np.all(power.data[1::2] == 0)
        site = nwb.ogen_sites["light_field_excitation"]
        assert site.excitation_lambda == 470.0 and site.device.name == "DMD"
        assert nwb.acquisition["raw_masked"].data.shape == (10, *result.raw_masked.shape[1:])
    assert not list(tmp_path.glob(".loop-*"))  # written atomically


def test_export_refuses_what_is_not_a_session(tmp_path):
    with pytest.raises(ValueError, match="not a napari-vlfe loop session"):
        export_nwb(tmp_path, tmp_path / "x.nwb")


def test_cli_export_nwb(saved, tmp_path):
    from pynwb import NWBHDF5IO

    from napari_vlfe.cli import main

    _, folder = saved
    out = tmp_path / "cli.nwb"
    assert main(["export-nwb", str(folder), "-o", str(out)]) == 0
    with NWBHDF5IO(str(out), "r") as io:
        assert len(io.read().intervals["photostimulation"]) == 10


def test_export_refuses_a_session_with_a_lost_pattern_chunk(saved, tmp_path, capsys):
    """A pattern chunk lost from the session used to be written into the NWB file as an all-zero
    pattern 'as if projected': the export (and the CLI, in one line, exit 2) refuses it, writing nothing."""
    import shutil

    from napari_vlfe.cli import main

    _, folder = saved
    damaged = tmp_path / "damaged"
    shutil.copytree(folder, damaged)
    shutil.rmtree(damaged / "patterns.ome.zarr" / "s0" / "c" / "4")
    with pytest.raises(ValueError, match=r"\(frame 4\) is missing"):
        export_nwb(damaged, tmp_path / "x.nwb")
    assert not (tmp_path / "x.nwb").exists()
    assert main(["export-nwb", str(damaged), "-o", str(tmp_path / "y.nwb")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "frame 4" in err[0], err
    assert not (tmp_path / "y.nwb").exists()


def test_export_refuses_a_truncated_pattern_chunk_in_one_line(saved, tmp_path):
    """A chunk cut short (a disk that filled up): zarr's codec raised a RuntimeError traceback; now
    a ValueError that names the store."""
    import shutil

    _, folder = saved
    damaged = tmp_path / "damaged"
    shutil.copytree(folder, damaged)
    chunk = next(p for p in (damaged / "patterns.ome.zarr" / "s0" / "c").rglob("*") if p.is_file())
    chunk.write_bytes(chunk.read_bytes()[: chunk.stat().st_size // 2])
    with pytest.raises(ValueError, match="patterns.ome.zarr: a chunk cannot be decoded"):
        export_nwb(damaged, tmp_path / "x.nwb")
    assert not (tmp_path / "x.nwb").exists()


def test_nwb_passes_nwbinspector_dandi_with_the_subject_given(saved, tmp_path):
    """nwbinspector's DANDI configuration, the validator DANDI runs: no CRITICAL message once the
    Subject is given (species, sex, age, id), none of best-practice violation but the orientation
    heuristic on camera frames (T, H, W) with fewer frames than rows, which the DANDI configuration
    itself marks as not accurate; experimenter, institution and keywords present."""
    pytest.importorskip("nwbinspector")
    from nwbinspector import Importance, inspect_nwbfile, load_config

    _, folder = saved
    bare = export_nwb(folder, tmp_path / "bare.nwb")
    messages = list(inspect_nwbfile(nwbfile_path=str(bare), config=load_config("dandi")))
    assert any(m.check_function_name == "check_subject_exists" and m.importance == Importance.CRITICAL
               for m in messages)  # without a Subject, DANDI refuses it
    path = export_nwb(folder, tmp_path / "dandi.nwb",
                      subject={"subject_id": "mouse-7", "species": "Mus musculus", "sex": "F", "age": "P90D"},
                      experimenter="Doe, Jane", institution="A lab's institute", lab="Optogenetics",
                      keywords=["zebrafish"])
    messages = list(inspect_nwbfile(nwbfile_path=str(path), config=load_config("dandi")))
    serious = [m for m in messages if m.importance in (Importance.CRITICAL, Importance.BEST_PRACTICE_VIOLATION)
               and not (m.check_function_name == "check_data_orientation" and m.location.startswith("/acquisition/"))]
    assert serious == [], [(m.check_function_name, m.location, m.message) for m in serious]
    suggestions = {m.check_function_name for m in messages}
    assert not suggestions & {"check_experimenter_exists", "check_institution", "check_keywords"}


@pytest.mark.parametrize("subject, match", [
    ({"species": "Mus musculus"}, "subject_id"),
    ({"subject_id": "a/b"}, "subject_id"),
    ({"subject_id": "m", "sex": "female"}, "sex must be one of"),
    ({"subject_id": "m", "species": "mouse"}, "Latin binomial"),
    ({"subject_id": "m", "age": "90 days"}, "ISO 8601"),
    ({"subject_id": "m", "colour": "brown"}, "unknown fields"),
])
def test_export_checks_the_subject_as_dandi_does(saved, tmp_path, subject, match):
    _, folder = saved
    with pytest.raises(ValueError, match=match):
        export_nwb(folder, tmp_path / "x.nwb", subject=subject)
    assert not (tmp_path / "x.nwb").exists()
