"""A folder written as one set: staged beside its target, then swapped in whole; what a killed
write leaves behind is dealt with by the next write."""

import os
import subprocess
import sys
import textwrap

import pytest

from napari_vlfe.core.io.atomic import recover_folder, staged_folder, swap_in_folder


def test_swap_in_folder_replaces_the_old_folder_whole(tmp_path):
    target, staging = tmp_path / "session", tmp_path / ".session-new"
    target.mkdir()
    (target / "old.txt").write_text("old")
    staging.mkdir()
    (staging / "new.txt").write_text("new")
    assert swap_in_folder(staging, target) == target
    assert sorted(p.name for p in target.iterdir()) == ["new.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["session"]  # nothing staged or old left beside it


def test_swap_in_folder_puts_the_old_folder_back_when_the_rename_fails(tmp_path):
    target = tmp_path / "session"
    target.mkdir()
    (target / "old.txt").write_text("old")
    with pytest.raises(FileNotFoundError):
        swap_in_folder(tmp_path / ".never-staged", target)
    assert (target / "old.txt").read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["session"]


def test_a_failed_staged_write_leaves_the_target_as_it_was(tmp_path):
    target = tmp_path / "store"
    with staged_folder(target) as staging:
        (staging / "a.txt").write_text("first")
    with pytest.raises(RuntimeError), staged_folder(target) as staging:
        (staging / "a.txt").write_text("second")
        raise RuntimeError("the writer failed half way")
    assert (target / "a.txt").read_text() == "first"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["store"]


def _kill_before_rename(target, k: int, text: str = "second"):
    """A writer process SIGKILLed by its own ``k``-th ``os.replace`` of a :func:`staged_folder`
    write over an existing ``target`` (1: staging -> ready, 2: the old target moved aside, 3: ready
    onto the target; before 3 is the worst moment: no record under the name)."""
    script = textwrap.dedent(f"""
        import os, signal
        from napari_vlfe.core.io import atomic
        real, calls = os.replace, []
        def replace(src, dst):
            calls.append(dst)
            if len(calls) == {k}:
                os.kill(os.getpid(), signal.SIGKILL)
            real(src, dst)
        atomic.os.replace = replace
        with atomic.staged_folder({str(target)!r}) as staging:
            (staging / "a.txt").write_text({text!r})
    """)
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert run.returncode == -9, run.stderr


@pytest.mark.parametrize("k, left_as", [(1, "first"), (2, "first"), (3, "second")])
def test_a_write_killed_at_each_rename_leaves_one_whole_record_that_readers_find(tmp_path, k, left_as):
    """Readers (current_folder, read-only) find a whole record wherever the kill fell: the old one
    before the write took effect, the new one once it was complete and the old one moved aside (the
    name itself then empty). The next write's recovery puts that same record under the name and
    removes every leftover; a write after the kill replaces it as usual."""
    from napari_vlfe.core.io.atomic import current_folder

    target = tmp_path / "store"
    with staged_folder(target) as staging:
        (staging / "a.txt").write_text("first")
    _kill_before_rename(target, k)
    before = sorted(p.name for p in tmp_path.iterdir())
    assert (k == 3) == (not target.exists()), before
    assert (current_folder(target) / "a.txt").read_text() == left_as
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # the reader changed nothing
    assert recover_folder(target) == target
    assert (target / "a.txt").read_text() == left_as
    assert sorted(p.name for p in tmp_path.iterdir()) == ["store"]
    _kill_before_rename(target, k, "third")
    with staged_folder(target) as staging:
        (staging / "a.txt").write_text("fourth")
    assert (target / "a.txt").read_text() == "fourth"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["store"]


def test_a_live_writers_folders_are_left_alone(tmp_path):
    """Leftovers carry their writer's process id: another process's write in progress (this test's
    parent process id stands for it) is never removed by a recovery."""
    target = tmp_path / "store"
    target.mkdir()
    live = tmp_path / f".store.staging-{os.getppid()}-abc"
    dead = tmp_path / ".store.staging-4194305-abc"
    live.mkdir()
    dead.mkdir()
    recover_folder(target)
    assert sorted(p.name for p in tmp_path.iterdir()) == [live.name, "store"]


def test_a_killed_file_writers_temporary_file_is_removed_by_the_next_write(tmp_path):
    from napari_vlfe.core.io.atomic import write_text_atomic

    script = textwrap.dedent(f"""
        import os, signal
        from napari_vlfe.core.io.atomic import atomic_path
        with atomic_path({str(tmp_path / "report.md")!r}) as tmp:
            tmp.write_text("half")
            os.kill(os.getpid(), signal.SIGKILL)
    """)
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert run.returncode == -9, run.stderr
    assert len(list(tmp_path.iterdir())) == 1 and not (tmp_path / "report.md").exists()
    write_text_atomic(tmp_path / "report.md", "whole")
    assert [p.name for p in tmp_path.iterdir()] == ["report.md"]


def test_recover_leaves_other_folders_alone(tmp_path):
    (tmp_path / ".other.old-1234").mkdir()
    (tmp_path / "store").mkdir()
    (tmp_path / ".store.old-4194399-1").mkdir()  # no such process
    recover_folder(tmp_path / "store")
    assert sorted(os.listdir(tmp_path)) == [".other.old-1234", "store"]
