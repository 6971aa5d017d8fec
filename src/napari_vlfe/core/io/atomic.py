"""Atomic writing: a file, or a folder of files, appears whole or not at all.

A file is written to a temporary name in its folder, then renamed onto its target (``os.replace``):
an interrupted write leaves the previous file (or none) in place, never half a file.

A folder is written as one set by :func:`staged_folder`, the one scheme every folder writer uses
(OME-Zarr stores, sessions' generations, closed-loop sessions, device calibrations): its files go
into a hidden staging folder beside the target, are flushed to disk, and the staging folder is then
renamed ``.NAME.ready-*`` (complete on disk) and then onto the target (the old target moved aside
first as ``.NAME.old-*`` and removed after). What a killed write leaves behind carries the target's
name and the writer's process id, and is dealt with by the next write of that target
(:func:`recover_folder`): a write killed between its renames is finished (its ready folder renamed
into place) or, if it had not got so far, the old record is put back; leftovers of writers that no
longer run are removed. Readers find a record that a killed write left under another name without
changing anything (:func:`current_folder`). A file's temporary name carries the writer's process
id too, and the next write of that file removes a dead writer's temporary files.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

__all__ = ["atomic_path", "write_atomic", "write_text_atomic", "staged_folder", "recover_folder", "swap_in_folder",
           "current_folder"]


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is renamed onto ``path``.

    The temporary name keeps the suffix so that writers choosing a format by extension
    (tifffile, matplotlib, PIL) still work.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    prefix = _temp_prefix(target)
    for leftover in target.parent.glob(prefix + "*"):  # a killed writer's temporary file of this target
        if leftover.is_file() and not _writer_alive(leftover.name, prefix):
            with contextlib.suppress(FileNotFoundError):
                leftover.unlink()
    fd, tmp_name = tempfile.mkstemp(prefix=f"{prefix}{os.getpid()}-", suffix=target.suffix, dir=target.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        # mkstemp makes the file private (0600); give it the permissions a plain open() would
        umask = os.umask(0)
        os.umask(umask)
        if tmp.exists():
            os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


def _temp_prefix(target: Path) -> str:
    return f".{target.name}.tmp-"


def write_atomic(path: str | os.PathLike, writer: Callable[[Path], object]) -> Path:
    """Call ``writer(tmp_path)`` and move the result onto ``path`` atomically."""
    with atomic_path(path) as tmp:
        writer(tmp)
    return Path(path)


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    return write_atomic(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def _staging_prefix(target: Path) -> str:
    return f".{target.name}.staging-"


def _ready_prefix(target: Path) -> str:
    return f".{target.name}.ready-"


def _old_prefix(target: Path) -> str:
    return f".{target.name}.old-"


def _tag() -> str:
    """``<pid>-<random>``: whose leftover it is (a live writer's are never touched) and unique."""
    return f"{os.getpid()}-{uuid.uuid4().hex[:12]}"


def _writer_alive(name: str, prefix: str) -> bool:
    """Whether the process that made the leftover ``name`` still runs (on this machine)."""
    pid_text = name[len(prefix):].split("-", 1)[0]
    if not pid_text.isdigit():
        return False  # an older scheme's leftover, or not ours: no live writer owns it
    pid = int(pid_text)
    if pid > 4_194_304:  # above Linux's largest pid_max: not a process id (an older scheme's random part)
        return False
    if pid == os.getpid():
        return False  # this process is not writing it now: it would be inside its own write
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # another user's live process
    return True


def _newest(paths: list[Path]) -> Path | None:
    return max(paths, key=lambda p: p.stat().st_mtime_ns) if paths else None


def _leftovers(target: Path, prefix: str) -> list[Path]:
    return [p for p in target.parent.glob(prefix + "*") if not _writer_alive(p.name, prefix)]


def current_folder(target: str | os.PathLike) -> Path:
    """Where ``target``'s record is, for a reader, without changing anything on disk.

    ``target`` itself when it exists. A write killed between its renames (old record moved aside,
    the new one complete but not yet renamed onto the name) leaves no ``target``: then the newest
    complete new record (``.NAME.ready-*``), else the newest old one (``.NAME.old-*``), which is what
    the next write's :func:`recover_folder` will put in place. ``target`` when there is none of these
    (the caller's own "not found" applies)."""
    target = Path(target)
    if target.exists() or not target.parent.is_dir():
        return target
    found = _newest(list(target.parent.glob(_ready_prefix(target) + "*")))
    if found is None:
        found = _newest(list(target.parent.glob(_old_prefix(target) + "*")))
    return target if found is None else found


def recover_folder(target: str | os.PathLike) -> Path:
    """Deal with what a killed :func:`staged_folder` write of ``target`` left behind. Returns ``target``.

    A write killed between its renames left no ``target``: its complete new record
    (``.NAME.ready-*``) is renamed into place, which finishes that write, or, where it had not got
    so far, the old record moved aside is put back (the newest of either). Then every leftover of a
    writer that no longer runs is removed: staging folders (half written), ready folders of a write
    that never took effect, old records. A live writer's folders are left alone."""
    target = Path(target)
    parent = target.parent
    if not parent.is_dir():
        return target
    if not target.exists():
        found = _newest(_leftovers(target, _ready_prefix(target))) or _newest(_leftovers(target, _old_prefix(target)))
        if found is not None:
            os.replace(found, target)
    for prefix in (_staging_prefix(target), _ready_prefix(target), _old_prefix(target)):
        for leftover in _leftovers(target, prefix):
            shutil.rmtree(leftover, ignore_errors=True)
    return target


def _flush_tree(folder: Path) -> None:
    """Every file under ``folder`` on disk before the rename makes the folder current."""
    for path in folder.rglob("*"):
        if path.is_file():
            with open(path, "rb") as handle:
                os.fsync(handle.fileno())


@contextlib.contextmanager
def staged_folder(target: str | os.PathLike) -> Iterator[Path]:
    """Yield an empty staging folder beside ``target``; when the block ends, its files are flushed
    to disk and it is swapped in for ``target`` whole (:func:`swap_in_folder`); when the block
    raises, the staging folder is removed and ``target`` is left as it was.

    Before staging, :func:`recover_folder` deals with what an earlier, killed write left behind (so
    one writer at a time per target: a second, concurrent writer's staging folder would count as a
    leftover).
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    recover_folder(target)
    tag = _tag()
    staging = target.parent / f"{_staging_prefix(target)}{tag}"
    staging.mkdir()
    try:
        yield staging
        _flush_tree(staging)
        # complete on disk: from here on, a kill leaves a record that recovery may put in place
        ready = target.parent / f"{_ready_prefix(target)}{tag}"
        os.replace(staging, ready)
        staging = ready
        swap_in_folder(ready, target)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


def swap_in_folder(staging: str | os.PathLike, target: str | os.PathLike) -> Path:
    """Rename the finished folder ``staging`` onto ``target`` (same parent folder); an old
    ``target`` is moved aside first (as ``.NAME.old-*``, which :func:`recover_folder` knows) and
    removed after, or put back if the rename fails."""
    staging, target = Path(staging), Path(target)
    old = None
    if target.exists():
        old = target.parent / f"{_old_prefix(target)}{_tag()}"
        os.replace(target, old)
    try:
        os.replace(staging, target)
    except BaseException:
        if old is not None:
            os.replace(old, target)
        raise
    if old is not None:
        if old.is_dir():
            shutil.rmtree(old, ignore_errors=True)
        else:
            old.unlink()  # a plain file was the target: never left aside for ever
    return target
