"""Cooperative progress reporting and cancellation for long core steps.

A core function that loops over chunks takes ``progress=None``: a callable
``progress(done, total, message)``. The caller cancels by raising :class:`Cancelled` from inside
the callback (a napari worker does this when the user presses cancel), so the work stops at the
next chunk boundary and nothing half-written is left behind.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Optional

__all__ = ["ProgressCallback", "Cancelled", "report"]

#: ``progress(done, total, message)``, or None for no reports
ProgressCallback = Optional[Callable[[int, int, str], None]]


class Cancelled(Exception):
    """Raised through a core function when its caller asked it to stop."""


def report(progress: ProgressCallback, done: int, total: int, message: str = "") -> None:
    """Call ``progress`` if one was given (a no-op otherwise)."""
    if progress is not None:
        progress(int(done), int(total), message)
