"""Atomic writing: a file, or a folder of files, appears whole or not at all.

A file is written to a temporary name in its folder, then renamed onto its target (``os.replace``):
an interrupted write leaves the previous file (or none) in place, never half a file.

A folder is written as one set by :func:`staged_folder`, the one scheme every folder writer uses
(OME-Zarr stores, sessions' generations, closed-loop sessions, device calibrations): its files go
into a hidden staging folder beside the target, are flushed to disk, and the staging folder is then
renamed onto the target (the old target moved aside first and removed after). What a killed write
leaves behind carries the target's name (``.NAME.staging-*``, ``.NAME.old-*``) and is dealt with by
the next write of that target: staging folders are removed, and an old target that was moved aside
but never replaced is put back first.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

__all__ = ["atomic_path", "write_atomic", "write_text_atomic", "staged_folder", "recover_folder", "swap_in_folder"]


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is renamed onto ``path``.

    The temporary name keeps the suffix so that writers choosing a format by extension
    (tifffile, matplotlib, PIL) still work.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{target.stem}-", suffix=target.suffix, dir=target.parent)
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


def _old_prefix(target: Path) -> str:
    return f".{target.name}.old-"


def recover_folder(target: str | os.PathLike) -> Path:
    """Deal with what a killed :func:`staged_folder` write of ``target`` left behind: an old target
    moved aside but never replaced is put back (the newest, if several), stray staging folders and
    old targets beside a whole target are removed. Returns ``target``."""
    target = Path(target)
    parent = target.parent
    if not parent.is_dir():
        return target
    olds = sorted(parent.glob(_old_prefix(target) + "*"), key=lambda p: p.stat().st_mtime)
    if olds and not target.exists():
        os.replace(olds.pop(), target)  # killed between the two renames: the previous record is whole
    for leftover in olds + list(parent.glob(_staging_prefix(target) + "*")):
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
    staging = target.parent / f"{_staging_prefix(target)}{uuid.uuid4().hex[:12]}"
    staging.mkdir()
    try:
        yield staging
        _flush_tree(staging)
        swap_in_folder(staging, target)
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
        old = target.parent / f"{_old_prefix(target)}{uuid.uuid4().hex[:12]}"
        os.replace(target, old)
    try:
        os.replace(staging, target)
    except BaseException:
        if old is not None:
            os.replace(old, target)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    return target
