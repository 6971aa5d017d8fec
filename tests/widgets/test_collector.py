"""The idle collector brings a due full collection forward to a quiet moment, and only then.

Checked against the interpreter's own collector: cyclic garbage moved into the oldest generation is
freed only by a full collection (CPython's gc), so whether it is still alive says whether one ran.
"""

import gc
import threading
import time
import weakref

import pytest
from qtpy.QtWidgets import QApplication

from napari_vlfe.widgets import _collector
from napari_vlfe.widgets._collector import DUE_GROWTH, IdleCollector, oldest_generation_size

pytestmark = pytest.mark.gui

IDLE_MS = 100  # the tests' quiet time: the rule, not the user's 1.5 s


class _Node:
    pass


def _old_cycle():
    """A reference cycle that became garbage in the oldest generation: only a full collection frees it."""
    node = _Node()
    node.me = node
    holder = [node]
    gc.collect(1)  # generations 0 and 1: the surviving node moves into the oldest
    gc.collect(1)
    alive = weakref.ref(node)
    del node, holder
    gc.collect(1)  # a young collection does not walk it
    assert alive() is not None
    return alive


def _grow(share: float, kept: int) -> list:
    """Objects in the oldest generation: ``share`` of ``kept`` more than the last full collection left."""
    made = [[i] for i in range(int(share * kept) + 1000)]
    gc.collect(1)
    gc.collect(1)
    return made


@pytest.fixture
def quick(monkeypatch):
    monkeypatch.setattr(_collector, "IDLE_MS", IDLE_MS)
    monkeypatch.setattr(_collector, "BASELINE_MS", 10)


def _fresh(busy=lambda: False) -> IdleCollector:
    gc.collect()
    collector = IdleCollector(busy=busy)
    collector.collected()
    return collector


def test_a_due_collection_runs_when_the_workspace_is_quiet(qtbot, quick):
    collector = _fresh()
    kept = oldest_generation_size()
    made = _grow(1.5 * DUE_GROWTH, kept)
    alive = _old_cycle()
    assert collector.due()
    collector.step_ended()
    qtbot.waitUntil(lambda: bool(collector.runs), timeout=10_000)
    assert alive() is None  # a full collection freed it
    seconds, _ = collector.runs[-1]
    assert 0.0 < seconds < 60.0
    # the baseline is taken again after it, in a later turn: nothing more is due
    qtbot.waitUntil(lambda: not collector.due(), timeout=5_000)
    del made


def test_nothing_runs_before_it_is_due(qtbot, quick):
    collector = _fresh()
    made = _grow(0.25 * DUE_GROWTH, oldest_generation_size())
    assert not collector.due()
    collector.step_ended()
    qtbot.wait(5 * IDLE_MS)
    assert collector.runs == []
    assert not collector._looking  # it looked once, found nothing due, and stopped
    del made


def test_it_waits_while_a_worker_runs(qtbot, quick):
    busy = {"yes": True}
    collector = _fresh(busy=lambda: busy["yes"])
    made = _grow(1.5 * DUE_GROWTH, oldest_generation_size())
    collector.step_ended()
    qtbot.wait(6 * IDLE_MS)
    assert collector.runs == []  # looked again and again, never ran
    busy["yes"] = False
    qtbot.waitUntil(lambda: bool(collector.runs), timeout=10_000)
    del made


def test_never_inside_a_nested_processEvents(qtbot, quick):
    """A step adding its layers (or napari making a progress bar) hands the event loop its pending
    events with processEvents: the collection must not run inside that call, only once the loop
    itself has nothing to do and waits."""
    collector = _fresh()
    made = _grow(1.5 * DUE_GROWTH, oldest_generation_size())
    collector.step_ended()
    app = QApplication.instance()
    end = time.monotonic() + 8 * IDLE_MS / 1000
    while time.monotonic() < end:  # the timers fire in here: the collector arms, never collects
        app.processEvents()
        time.sleep(0.005)
    assert collector.runs == []
    qtbot.waitUntil(lambda: bool(collector.runs), timeout=10_000)  # a waiting loop: now it runs
    del made


def test_a_collection_elsewhere_resets_the_baseline(quick):
    collector = _fresh()
    made = _grow(1.5 * DUE_GROWTH, oldest_generation_size())
    gc.collect()  # napari's, at a layer removal
    assert not collector.due()  # counted again from here
    del made


def test_the_steps_workers_keep_it_busy(qtbot, viewer, wait_for):
    """The workspace's collector is busy from a step's click until its result is shown."""
    from napari_vlfe.widgets._common import IDLE_COLLECTOR, StepWidget

    release = threading.Event()
    seen = {}

    class Waiting(StepWidget):
        def __init__(self, viewer):
            super().__init__(viewer)
            self.finish_layout()

        def prepare(self):
            def show(result):
                seen["busy while shown"] = IDLE_COLLECTOR._busy()

            return (lambda progress: release.wait(60)), show

    step = Waiting(viewer)
    assert not IDLE_COLLECTOR._busy()
    step.run_button.native.click()
    assert IDLE_COLLECTOR._busy()
    release.set()
    wait_for(qtbot, step)
    assert seen == {"busy while shown": True}
    assert not IDLE_COLLECTOR._busy()
    assert IDLE_COLLECTOR._looking  # the step's end: it looks for a quiet moment from here
