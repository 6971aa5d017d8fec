"""A folder written as one set: staged beside its target, then swapped in whole."""

import pytest

from napari_vlfe.core.io.atomic import swap_in_folder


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
