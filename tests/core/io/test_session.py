"""Sessions: atomic as a set under SIGKILL, validated on save and on load."""

import json
import multiprocessing
import os
import random
import signal
import time

import numpy as np
import pytest

from napari_vlfe.core.grid import VolumeGrid
from napari_vlfe.core.io.session import Session, SessionError, load_session, save_session
from napari_vlfe.core.optics.presets import paper_60x_setup
from napari_vlfe.core.optics.rays import RayBundle


def _session(value: float, n_masks: int = 3) -> Session:
    """A session whose every part carries ``value``, so a mix of two sessions cannot go unseen."""
    setup = paper_60x_setup()
    grid = VolumeGrid((30, 40, 50), (1.0, 1.0, 1.0))
    labels = np.zeros(grid.shape, np.uint8)
    labels[: int(value * 10)] = 1
    rays = RayBundle(setup.illumination, 16, 30, 40)
    masks = {f"mask {k}": (np.full(rays.shape, value, np.float32), rays) for k in range(n_masks)}
    zstack = np.full(grid.shape, value, np.float32)
    return Session(setup=setup, grid=grid, labels=labels, masks=masks, zstack=zstack)


def _which(session: Session) -> set:
    """The 'value' of each part of a loaded session."""
    values = {float(np.count_nonzero(session.labels[:, 0, 0])) / 10}
    values |= {float(mask.flat[0]) for mask, _ in session.masks.values()}
    values |= {float(session.zstack.flat[0])}
    values |= {len(session.masks) / 10 + 0.5}  # old and new differ in the number of masks too
    return values


OLD, NEW = 0.25, 0.75


def _save_new(folder, started, took=None):
    session = _session(NEW, 4)
    started.set()
    start = time.perf_counter()
    save_session(session, folder)
    if took is not None:
        took.value = time.perf_counter() - start
    os._exit(0)


@pytest.mark.slow
def test_a_save_killed_at_any_moment_leaves_the_old_or_the_new_session_whole(tmp_path):
    old_parts = {0.2, OLD, 0.8}  # labels count 2 planes -> 0.2; masks 0.25; 3 masks -> 0.8
    new_parts = {0.7, NEW, 0.9}
    folder = tmp_path / "session"
    save_session(_session(OLD, 3), folder)
    assert _which(load_session(folder)) == old_parts
    context = multiprocessing.get_context("fork")
    # how long a save takes in a forked child (the kills are spread over that, and a little past it)
    took = context.Value("d", 0.0)
    durations = []
    for _ in range(3):
        child = context.Process(target=_save_new, args=(tmp_path / "timing", context.Event(), took))
        child.start()
        child.join()
        durations.append(took.value)
    duration = sorted(durations)[1]
    rng = random.Random(0)
    outcomes = {"old": 0, "new": 0}
    for trial in range(60):
        save_session(_session(OLD, 3), folder)  # start each trial from the whole old session
        started = context.Event()
        child = context.Process(target=_save_new, args=(folder, started))
        child.start()
        started.wait(10)
        time.sleep(rng.uniform(0.0, 1.3 * duration))
        os.kill(child.pid, signal.SIGKILL)
        child.join()
        parts = _which(load_session(folder))
        assert parts in (old_parts, new_parts), (trial, parts)
        outcomes["old" if parts == old_parts else "new"] += 1
    print("kill outcomes", outcomes)
    assert outcomes["old"] >= 5 and outcomes["new"] >= 5, outcomes  # the kills fell inside and after saves
    # the next save removes what killed saves left behind
    save_session(_session(OLD, 3), folder)
    assert len(list((folder / ".generations").iterdir())) == 1
    assert not list(folder.glob(".session-*"))


def test_round_trip_and_old_sessions_still_load(tmp_path):
    session = _session(OLD)
    save_session(session, tmp_path / "s")
    again = load_session(tmp_path / "s")
    assert np.array_equal(again.labels, session.labels) and again.grid == session.grid
    assert again.setup == session.setup and set(again.masks) == set(session.masks)
    assert np.array_equal(again.zstack, session.zstack) and again.zstack.dtype == np.float32
    # a version-1 session (files beside session.json) is read as before
    v1 = tmp_path / "v1"
    v1.mkdir()
    generation = json.loads((tmp_path / "s" / "session.json").read_text())["generation"]
    for path in (tmp_path / "s" / ".generations" / generation).iterdir():
        (v1 / path.name).write_bytes(path.read_bytes())
    index = json.loads((tmp_path / "s" / "session.json").read_text())
    index.pop("generation")
    index["version"] = 1
    (v1 / "session.json").write_text(json.dumps(index))
    assert np.array_equal(load_session(v1).labels, session.labels)


@pytest.mark.parametrize("change, match", [
    (lambda s: setattr(s, "labels", np.zeros((2, 2, 2), np.uint8)), "labels have shape"),
    (lambda s: setattr(s, "labels", np.full(s.grid.shape, 3, np.int16)), r"found \[3\].*never wrapped"),
    (lambda s: setattr(s, "labels", np.full(s.grid.shape, -1, np.int16)), r"found \[-1\]"),
    (lambda s: setattr(s, "labels", np.full(s.grid.shape, 258, np.int32)), r"found \[258\]"),
    (lambda s: setattr(s, "labels", np.zeros(s.grid.shape, np.float32)), "dtype"),
    (lambda s: setattr(s, "grid", None), "volume grid"),
    (lambda s: setattr(s, "zstack", np.zeros((2, 2, 2), np.float32)), "z-stack has shape"),
    (lambda s: setattr(s, "zstack", np.full(s.grid.shape, np.inf, np.float32)), "z-stack must be finite"),
    (lambda s: s.masks.update(bad=(np.zeros((2, 2, 2, 2), np.float32), next(iter(s.masks.values()))[1])), "mask 'bad' has shape"),
    (lambda s: s.masks.update(bad=(np.full(next(iter(s.masks.values()))[0].shape, np.nan, np.float32),
                                   next(iter(s.masks.values()))[1])), "finite"),
    (lambda s: s.masks.update(bad=(np.full(next(iter(s.masks.values()))[0].shape, 2.0, np.float32),
                                   next(iter(s.masks.values()))[1])), r"\[0, 1\]"),
    (lambda s: s.masks.update(bad=(np.zeros(3), "not rays")), "RayBundle"),
    (lambda s: setattr(s, "raw", np.zeros((2, 2, 2))), "raw frame must be a 2D"),
    (lambda s: setattr(s, "raw", np.full((4, 4), np.nan)), "raw frame must be a 2D array of finite"),
    (lambda s: s.mask_rounding.update({"mask 0": "up"}), r"mask_rounding\['mask 0'\]"),
    (lambda s: s.mask_rounding.update({"no such mask": "down"}), "must name a mask"),
    (lambda s: setattr(s, "source", 3), "Session.source must be a name"),
])
def test_save_validates_before_writing(tmp_path, change, match):
    session = _session(OLD, 1)
    change(session)
    with pytest.raises(SessionError, match=match):
        save_session(session, tmp_path / "s")
    assert not (tmp_path / "s").exists()  # nothing was written


def _saved(tmp_path):
    save_session(_session(OLD, 1), tmp_path / "s")
    index = json.loads((tmp_path / "s" / "session.json").read_text())
    return tmp_path / "s", index, tmp_path / "s" / ".generations" / index["generation"]


@pytest.mark.parametrize("damage, match", [
    (lambda f, i, g: (g / "labels.npy").write_bytes((g / "labels.npy").read_bytes()[:100]), r"labels\.npy: not a readable"),
    (lambda f, i, g: (g / "labels.npy").unlink(), r"labels\.npy: file missing"),
    (lambda f, i, g: np.save(g / "labels.npy", np.zeros((3, 3, 3), np.uint8)), r"labels\.npy: labels have shape"),
    (lambda f, i, g: np.save(g / "labels.npy", np.full((30, 40, 50), 7, np.uint8)), r"labels\.npy: .*found \[7\]"),
    (lambda f, i, g: np.save(g / "labels.npy", np.array([{"a": 1}], dtype=object)), r"labels\.npy: not a readable"),
    (lambda f, i, g: np.save(g / "zstack.npy", np.zeros((3, 3, 3), np.float32)), r"zstack\.npy: the z-stack has shape"),
    (lambda f, i, g: (g / "zstack.npy").unlink(), r"zstack\.npy: file missing"),
    (lambda f, i, g: np.save(g / "mask_mask_0.npy", np.zeros((1, 2, 3, 4), np.float32)), r"mask_mask_0\.npy: mask 'mask 0' has shape"),
    (lambda f, i, g: (f / "session.json").write_text(json.dumps({k: v for k, v in i.items() if k != "grid"})), "field 'grid'"),
    (lambda f, i, g: (f / "session.json").write_text(json.dumps(i | {"generation": "../x"})), "folder name"),
    (lambda f, i, g: (f / "session.json").write_text(json.dumps(i | {"generation": "abc"})), "generation folder"),
    (lambda f, i, g: (f / "session.json").write_text(json.dumps(i | {"labels": "../labels.npy"})), "file name in the session"),
    (lambda f, i, g: (f / "session.json").write_text(json.dumps(i | {"version": 9})), "version"),
    (lambda f, i, g: (f / "session.json").write_text(json.dumps(i | {"format": "other"})), "expected a"),
    (lambda f, i, g: (f / "session.json").write_text("{not json"), "not valid JSON"),
    (lambda f, i, g: (f / "session.json").write_bytes(b"\xff\xfe\x00"), "not UTF-8"),
    (lambda f, i, g: (f / "session.json").write_text(json.dumps(i | {"masks": []})), "'masks' must be an object"),
    (lambda f, i, g: (f / "session.json").write_text(json.dumps(
        i | {"masks": {"mask 0": i["masks"]["mask 0"] | {"rays": [16, -30, 40]}}})), "three positive integers"),
])
def test_load_names_the_file_and_the_field(tmp_path, damage, match):
    folder, index, generation = _saved(tmp_path)
    damage(folder, index, generation)
    with pytest.raises(SessionError, match=match):
        load_session(folder)


def test_save_over_a_file_is_refused(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(SessionError, match="not a folder"):
        save_session(_session(OLD, 1), tmp_path / "file")


def test_the_source_name_raw_frame_and_rounding_come_back(tmp_path):
    """A reopened session keeps the name of its sample, its raw frame and how each mask is rounded
    on the mirrors (a dose mask's "down" keeps its budgets); a mask saved without a rounding (and
    every mask of an older session) reads as rounded to the nearest level."""
    session = _session(OLD, 2)
    session.source = "Lightfield_GUVExperim1"
    session.raw = np.arange(12, dtype=np.uint16).reshape(3, 4)
    session.mask_rounding = {"mask 1": "down"}
    save_session(session, tmp_path / "s")
    index = json.loads((tmp_path / "s" / "session.json").read_text())
    assert index["source"] == "Lightfield_GUVExperim1"
    assert {name: entry["rounding"] for name, entry in index["masks"].items()} == {"mask 0": "nearest",
                                                                                 "mask 1": "down"}
    loaded = load_session(tmp_path / "s")
    assert loaded.source == "Lightfield_GUVExperim1" and loaded.mask_rounding == {"mask 1": "down"}
    assert loaded.raw.dtype == np.uint16 and np.array_equal(loaded.raw, session.raw)
    for entry in index["masks"].values():
        del entry["rounding"]
    (tmp_path / "s" / "session.json").write_text(json.dumps(index))
    assert load_session(tmp_path / "s").mask_rounding == {}
