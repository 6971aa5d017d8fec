"""Python's full garbage collection, run while the workspace is idle rather than inside a click.

CPython collects its oldest generation when the objects moved into it since the last full
collection exceed a quarter of those that collection kept (``long_lived_pending >
long_lived_total / 4`` in CPython's ``gcmodule.c``), inside whatever allocates then. With napari,
the steps' layers and the numerics loaded, a full collection walks about half a million objects and
takes 0.2-0.5 s here; falling inside a step's layer additions, it added itself to that step's
stall (GUV's SART mask went to 1.96x napari's floor of adding one layer). Run at a step's start
instead, it competed with the step's worker for the two cores (1.6-1.8x the floor).

So when a step's worker has ended, the workspace looks again :data:`IDLE_MS` later: when no step
runs or shows its result, no mouse button is held and the pointer has not moved since (the user
is not dragging a slider or turning the volume), and the oldest generation has grown by
:data:`DUE_GROWTH` of what the last full collection kept (half way to Python's own trigger), it
arms, and runs that collection when the event loop next has nothing to do and waits (Qt's
``aboutToBlock``): in a turn of its own, never inside a ``processEvents`` called by a step or by
napari. Otherwise it looks again later, up to :data:`GIVE_UP_S` after the step, and then leaves
the collection to Python. Nothing is changed in the interpreter's
collector itself (no thresholds, no freezing): other plugins in the same process see Python's
usual behaviour, with one collection brought forward.
"""

from __future__ import annotations

import gc
import time
from collections.abc import Callable

#: the share of the oldest generation's last kept objects by which it must have grown for a
#: collection at idle (Python's own trigger is 1/4)
DUE_GROWTH = 0.125
#: the quiet time after a step (and between looks) before a collection may run (ms): the step's
#: layers are drawn by then, and the user is reading the result (no button held, the pointer still)
IDLE_MS = 1500
#: the delay from a count of the oldest generation (10-60 ms) to the collection, and from the collection
#: to the count of what it kept (ms): the window handles its events in between
BASELINE_MS = 50
#: how long after a step the collector keeps looking for a quiet moment (s)
GIVE_UP_S = 30.0


def _full_collections() -> int:
    """Full collections this process has run (automatic and explicit ones alike)."""
    return int(gc.get_stats()[2]["collections"])


def oldest_generation_size() -> int:
    """Objects in Python's oldest generation now (about 12 ms for half a million)."""
    return len(gc.get_objects(generation=2))


class IdleCollector:
    """Brings a due full collection forward to a moment when the workspace is idle.

    ``busy`` says whether any of the workspace's workers runs. :meth:`step_ended` is called
    after each worker ends; :meth:`collected` after a collection run elsewhere (the warm-up's)."""

    def __init__(self, busy: Callable[[], bool]):
        self._busy = busy
        self._kept: int | None = None  # the oldest generation after the last full collection seen
        self._seen = -1  # full collections counted when _kept was taken
        self._deadline = 0.0
        self._pointer = None
        self._looking = False
        #: (seconds it took, when it ended) of each collection run here, newest last
        self.runs: list[tuple[float, float]] = []

    def collected(self) -> None:
        """Note the oldest generation's size now, just after a full collection."""
        self._kept = oldest_generation_size()
        self._seen = _full_collections()

    def due(self) -> bool:
        """Whether the oldest generation has grown enough since the last full collection.

        A collection run by someone else since the last look (napari runs one at each layer
        removal) resets the baseline to the size now: the growth is then counted from here."""
        if self._kept is None or _full_collections() != self._seen:
            self.collected()
            return False
        n = oldest_generation_size()
        return n - self._kept >= DUE_GROWTH * max(self._kept, 1)

    def step_ended(self) -> None:
        """A worker ended: look for a quiet moment from :data:`IDLE_MS` on."""
        self._deadline = time.monotonic() + GIVE_UP_S
        if not self._looking:
            self._looking = True
            self._pointer = _pointer()
            self._later()

    def _later(self) -> None:
        from qtpy.QtCore import QTimer

        QTimer.singleShot(IDLE_MS, self._look)

    def _quiet(self) -> bool:
        """No worker runs or shows its result, no mouse button is held, the pointer is where it was."""
        pointer = _pointer()
        quiet = not self._busy() and pointer == self._pointer and not _buttons_held()
        self._pointer = pointer
        return quiet

    def _look(self) -> None:
        # a timer can fire inside a nested processEvents (a step adding its layers, napari making
        # a progress bar at a click): here the collector only decides (the count of the oldest
        # generation, 10-60 ms, in a turn apart from the collection) and then arms; the collection
        # waits for the event loop to have nothing left to do and block (aboutToBlock comes from a
        # loop that waits, never from processEvents)
        if not self._quiet():
            self._again()
        elif self.due():
            from qtpy.QtCore import QTimer

            QTimer.singleShot(BASELINE_MS, self._arm)  # the count's own stall apart from the collection's
        else:
            self._looking = False

    def _arm(self) -> None:
        from qtpy.QtCore import QAbstractEventDispatcher

        QAbstractEventDispatcher.instance().aboutToBlock.connect(self._idle)

    def _again(self) -> None:
        if time.monotonic() < self._deadline:
            self._later()
        else:
            self._looking = False

    def _idle(self) -> None:
        from qtpy.QtCore import QAbstractEventDispatcher, QTimer

        QAbstractEventDispatcher.instance().aboutToBlock.disconnect(self._idle)
        if not self._quiet():
            self._again()
            return
        self._looking = False
        start = time.perf_counter()
        gc.collect()
        end = time.perf_counter()
        self.runs.append((end - start, end))
        # the new baseline in a later turn: the window repaints first
        QTimer.singleShot(BASELINE_MS, self.collected)


def _pointer():
    from qtpy.QtGui import QCursor

    position = QCursor.pos()
    return position.x(), position.y()


def _buttons_held() -> bool:
    from qtpy.QtCore import Qt
    from qtpy.QtWidgets import QApplication

    return QApplication.mouseButtons() != Qt.MouseButton.NoButton
