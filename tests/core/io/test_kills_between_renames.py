"""Overwrites killed between their two renames (the old record moved aside, the new one not yet
under the name), 50 times: readers find a whole record, the next write puts it in place and
leaves nothing behind (issue 34: the OME-Zarr series and loop-session overwrites lost their
record under its name, and hidden folders piled up)."""

import os
import signal
from pathlib import Path

import numpy as np
import pytest

from napari_vlfe.core.io import atomic
from napari_vlfe.core.io.loop_records import load_loop_session, save_loop_session
from napari_vlfe.core.io.ome_zarr import read_ome_zarr, write_ome_zarr

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("loop")]
OME_ZARR_TRIALS, LOOP_TRIALS = 45, 5  # 50 in all (a loop session save takes seconds)


def _killed_at_the_last_rename(target, write) -> None:
    """Run ``write`` in a forked child that SIGKILLs itself between the two renames of ``target``'s
    swap: after the old record was moved aside, before the new one is renamed onto the name."""
    pid = os.fork()
    if pid == 0:  # the child: never returns into pytest
        try:
            import dask

            dask.config.set(scheduler="synchronous")  # no thread pool inherited across fork
            real, moved_aside = os.replace, []

            def replace(src, dst):
                if Path(src) == target:
                    moved_aside.append(dst)
                elif moved_aside and Path(dst) == target:
                    os.kill(os.getpid(), signal.SIGKILL)
                real(src, dst)

            atomic.os.replace = replace
            write()
        finally:
            os._exit(1)  # reached only if the kill did not come
    _, status = os.waitpid(pid, 0)
    assert os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL, status


def _series(value: int) -> np.ndarray:
    return np.full((3, 2, 16, 16), value, np.float32)


def test_ome_zarr_series_overwrites_killed_between_the_renames(tmp_path):
    store = tmp_path / "zstack.ome.zarr"
    write_ome_zarr(store, _series(1), (1.0, 2.0, 2.0), time_interval_s=0.5)
    for trial in range(OME_ZARR_TRIALS):
        new = trial + 2
        _killed_at_the_last_rename(store, lambda new=new: write_ome_zarr(store, _series(new), (1.0, 2.0, 2.0),
                                                                 overwrite=True))
        assert not store.exists()  # the name is empty: the moment that lost the record before
        found = read_ome_zarr(store)  # a reader finds the complete new series where it lies
        assert np.array_equal(np.asarray(found.data), _series(new)) and found.axes == ("t", "z", "y", "x")
        # a write that must not overwrite sees the record (finished into place), and refuses
        with pytest.raises(FileExistsError):
            write_ome_zarr(store, _series(0), (1.0, 2.0, 2.0))
        assert np.array_equal(np.asarray(read_ome_zarr(store).data), _series(new))
        assert sorted(p.name for p in tmp_path.iterdir()) == [store.name], trial


def test_loop_session_overwrites_killed_between_the_renames(loop_run, tmp_path):
    result = loop_run[3]
    folder = tmp_path / "session"
    save_loop_session(result, folder, description="first")
    for trial in range(LOOP_TRIALS):
        text = f"trial {trial}"
        _killed_at_the_last_rename(folder, lambda text=text: save_loop_session(result, folder, description=text))
        assert not folder.exists()
        session = load_loop_session(folder)
        assert session.index["description"] == text and len(session.records) == len(result.records)
        np.testing.assert_array_equal(np.asarray(session.array("patterns")), result.patterns)
        save_loop_session(result, folder, description=f"after {trial}")
        assert load_loop_session(folder).index["description"] == f"after {trial}"
        assert sorted(p.name for p in tmp_path.iterdir()) == ["session"], trial
