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


def _kill_between_the_renames(tmp_path, target):
    """A writer process SIGKILLed by its own second ``os.replace`` (the rename of the staging
    folder onto the target, after the old target was moved aside): the worst moment to die."""
    script = textwrap.dedent(f"""
        import os, signal
        from napari_vlfe.core.io import atomic
        real, calls = os.replace, []
        def replace(src, dst):
            calls.append(dst)
            if len(calls) == 2:
                os.kill(os.getpid(), signal.SIGKILL)
            real(src, dst)
        atomic.os.replace = replace
        with atomic.staged_folder({str(target)!r}) as staging:
            (staging / "a.txt").write_text("second")
    """)
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert run.returncode == -9, run.stderr


def test_killed_between_the_two_renames_the_next_write_finds_the_old_record(tmp_path):
    target = tmp_path / "store"
    with staged_folder(target) as staging:
        (staging / "a.txt").write_text("first")
    _kill_between_the_renames(tmp_path, target)
    # the record is gone from its name, whole beside it; staging and old folders both left behind
    assert not target.exists()
    names = sorted(p.name for p in tmp_path.iterdir())
    assert any(n.startswith(".store.old-") for n in names) and any(n.startswith(".store.staging-") for n in names)
    assert recover_folder(target) == target
    assert (target / "a.txt").read_text() == "first"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["store"]
    # and a write after such a kill recovers first, then replaces
    _kill_between_the_renames(tmp_path, target)
    with staged_folder(target) as staging:
        (staging / "a.txt").write_text("third")
    assert (target / "a.txt").read_text() == "third"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["store"]


def test_recover_leaves_other_folders_alone(tmp_path):
    (tmp_path / ".other.old-1234").mkdir()
    (tmp_path / "store").mkdir()
    (tmp_path / ".store.old-1").mkdir()
    recover_folder(tmp_path / "store")
    assert sorted(os.listdir(tmp_path)) == [".other.old-1234", "store"]
