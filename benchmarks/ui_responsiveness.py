"""``python -m benchmarks.ui_responsiveness``: how long napari's main thread stalls while the workspace's
steps run, and right after they finish, on the GUV and the microsphere samples.

A QTimer fires every 5 ms on the main thread and records when it ran; the longest gap between two
ticks during a step (from the button click until 1 s after its result is shown) is the longest
time the window could not repaint or answer a click. The steps are driven through the workspace's
buttons in a shown 1600 x 1000 window (under a virtual X display when none is set). Target: no
stall longer than 0.25 s. Writes docs/ui_responsiveness.md and docs/ui_responsiveness.png.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from benchmarks._common import DOCS, machine
from napari_vlfe._tables import format_markdown_table
from napari_vlfe.core.io.atomic import atomic_path, write_text_atomic
from napari_vlfe.widgets._collector import DUE_GROWTH, GIVE_UP_S, IDLE_MS

TARGET_S = 0.25
#: issue 33's target: no step's longest stall above this multiple of napari's own floor (napari alone
#: adding one layer of the z-stack's shape, in the same window and run)
TARGET_RATIO = 1.5
PROBE_MS = 5
AFTER_S = 1.0
#: after a step's window, the time a user takes to read its result before the next click: the
#: workspace runs a due full collection once it has been quiet for IDLE_MS after a worker
#: (IdleCollector), which falls here, outside the step's window; these pauses are a row of their own
PAUSE_S = 1.5
IDLE_ROW = "between steps (the user reading; idle collections)"
#: napari making a new viewer: the floor (beside its additions) of a step that opens a window
WINDOW_FLOOR_ROW = "napari alone: a new viewer"


class Probe:
    """Main-thread tick times of a fast QTimer; the gaps between ticks are the stalls.

    With ``trace``, a watchdog thread prints every thread's stack when the main thread has not
    ticked for 0.15 s (where a stall comes from: the main thread's own work, or a worker holding
    the GIL)."""

    def __init__(self, trace: bool = False):
        import gc
        import threading

        from qtpy.QtCore import QTimer

        self.ticks: list[float] = [time.perf_counter()]
        # the interpreter's full garbage collections (generation 2), (start, stop): automatic ones
        # come when enough objects have been made, inside whatever runs then, and take 0.2-0.4 s in a
        # process holding napari and the steps' layers; napari runs one at every layer removal
        self.collections: list[tuple[float, float]] = []
        self._collecting = 0.0

        def collected(phase, info):
            if phase == "start":
                self._collecting = time.perf_counter()
            elif info["generation"] == 2:
                self.collections.append((self._collecting, time.perf_counter()))

        self._gc_callback = collected
        gc.callbacks.append(collected)
        self.timer = QTimer()
        self.timer.setInterval(PROBE_MS)
        self.timer.timeout.connect(lambda: self.ticks.append(time.perf_counter()))
        self.timer.start()
        self.phase = ""
        self.pauses: list[tuple[float, float]] = []  # the windows between steps (PAUSE_S each)
        if trace:
            self._main = threading.main_thread().ident
            threading.Thread(target=self._watch, daemon=True).start()

    def _watch(self):
        import sys
        import traceback

        reported = None
        while True:
            time.sleep(0.02)
            last = self.ticks[-1]
            if time.perf_counter() - last > 0.15 and reported != last:
                reported = last
                lines = [f"--- stall in {self.phase!r}"]
                for ident, frame in sys._current_frames().items():
                    stack = traceback.extract_stack(frame)[-int(os.environ.get("VLFE_TRACE_DEPTH", 7)):]
                    where = " < ".join(f"{Path(f.filename).name}:{f.lineno} {f.name}" for f in reversed(stack))
                    lines.append(f"  {'MAIN' if ident == self._main else ident}: {where}")
                print("\n".join(lines), flush=True)

    def stop(self) -> None:
        import gc

        self.timer.stop()
        if self._gc_callback in gc.callbacks:
            gc.callbacks.remove(self._gc_callback)

    def collections_in(self, start: float, stop: float) -> list[float]:
        """How long each full collection that began and ended in [start, stop] took (s)."""
        return [end - begin for begin, end in self.collections if start <= begin and end <= stop]

    def longest_gap(self, start: float, stop: float, less_collections: bool = False) -> float:
        """The longest gap between ticks in [start, stop]; with ``less_collections``, each gap less
        the full garbage collections inside it."""
        times = np.array([start] + [t for t in self.ticks if start <= t <= stop] + [stop])
        gaps = np.diff(times)
        if less_collections:
            for begin, end in self.collections:
                overlap = np.minimum(times[1:], end) - np.maximum(times[:-1], begin)
                gaps = gaps - np.clip(overlap, 0.0, None)
        return float(gaps.max())


def _run_until(condition, timeout_s: float = 600.0) -> None:
    """Run the Qt event loop (not a sleeping wait, which would itself stall) until ``condition()``,
    then AFTER_S more: the layers a step adds are drawn in that second."""
    from qtpy.QtCore import QEventLoop, QTimer

    loop = QEventLoop()
    deadline = time.perf_counter() + timeout_s
    checker = QTimer()
    checker.setInterval(10)

    def check():
        if condition() or time.perf_counter() > deadline:
            checker.stop()
            QTimer.singleShot(int(AFTER_S * 1000), loop.quit)

    checker.timeout.connect(check)
    checker.start()
    loop.exec()


def _pause(probe) -> None:
    """Run the event loop PAUSE_S after a step's window, as a user reads its result; the window is
    kept on the probe (its stalls are the row :data:`IDLE_ROW`)."""
    from qtpy.QtCore import QEventLoop, QTimer

    start = time.perf_counter()
    loop = QEventLoop()
    QTimer.singleShot(int(PAUSE_S * 1000), loop.quit)
    loop.exec()
    probe.pauses.append((start, time.perf_counter()))


def _phase(probe, rows, sample, name, action, step=None, viewer=None, until=None):
    probe.phase = f"{sample}: {name}"
    before = {id(layer) for layer in viewer.layers} if viewer is not None else set()
    start = time.perf_counter()
    action()
    if step is not None:
        _run_until(lambda: not step.cancel_button.enabled)
    else:
        _run_until(until or (lambda: True))
    stop = time.perf_counter()
    gap = probe.longest_gap(start, stop)
    less_gc = probe.longest_gap(start, stop, less_collections=True)
    status = "" if step is None else step.status.value
    if step is not None and not status.endswith("done"):
        raise RuntimeError(f"{sample} {name}: {status}")
    added = sum(id(layer) not in before for layer in viewer.layers) if viewer is not None else 0
    rows.append({"sample": sample, "step": name, "seconds": stop - start - AFTER_S, "stall": gap, "added": added,
                 "less_gc": less_gc, "collections": probe.collections_in(start, stop)})
    _pause(probe)


def _cancel_latency(probe, rows, sample, step, viewer, wait_s: float = 1.0) -> None:
    """Click a step's Run, then its Cancel after ``wait_s``: the time from Cancel to the step idle
    (the worker stopped at its next report) and the longest stall over the whole run."""
    from qtpy.QtCore import QEventLoop, QTimer

    probe.phase = f"{sample}: cancel"
    iterations = step.n_iter.value
    step.n_iter.value = 1000  # a run that lasts past the click (the sample's usual one can end first)
    start = time.perf_counter()
    step.run_button.native.click()
    loop = QEventLoop()
    QTimer.singleShot(int(wait_s * 1000), loop.quit)
    loop.exec()
    clicked = time.perf_counter()
    step.cancel_button.native.click()
    _run_until(lambda: not step.cancel_button.enabled)
    stop = time.perf_counter()
    step.n_iter.value = iterations
    if step.status.value != "cancelled":
        raise RuntimeError(f"{sample} cancel: {step.status.value}")
    rows.append({"sample": sample, "step": "2 cancel after 1 s", "seconds": stop - clicked - AFTER_S,
                 "stall": probe.longest_gap(start, stop), "added": 0,
                 "less_gc": probe.longest_gap(start, stop, less_collections=True),
                 "collections": probe.collections_in(start, stop)})
    _pause(probe)


_HIDDEN: list = []  # the loop's viewers, hidden until the process ends


def _close_hidden(window) -> None:
    """Close a second viewer hidden first (closing a shown one holding 4D image + labels segfaults
    Mesa's llvmpipe here, with napari alone too)."""
    window.window._qt_window.hide()
    _run_until(lambda: True)
    window.close()


def _drive(sample: str, rows: list, trace: bool = False, loop: bool = False) -> None:
    import napari

    from napari_vlfe._paths import sample_data_dir
    from napari_vlfe.widgets._workspace import open_workspace

    first = len(rows)
    viewer = napari.Viewer(show=True)
    viewer.window._qt_window.resize(1600, 1000)
    _run_until(lambda: True)  # the window drawn
    probe = Probe(trace)

    def phase(name, action, step=None, until=None):
        _phase(probe, rows, sample, name, action, step, viewer, until)

    opened = []
    # opening the dock pays napari's first-use costs of the layer kinds (Workspace.warm_up)
    phase("open the workspace", lambda: opened.append(open_workspace(viewer)),
          until=lambda: bool(opened) and opened[0].warmed_up)
    workspace = opened[0]
    steps = workspace.steps
    calibration = workspace.show_step("calibration")
    if sample == "GUV":
        calibration.raw_file.value = sample_data_dir() / "guv" / "Lightfield_GUVExperim1.tif"
        phase("open the raw frame", calibration.open_button.native.click)
    else:
        phase("open the sample", lambda: viewer.open_sample("napari-vlfe", "microspheres"))
    for key, name in (("calibration", "1 calibrate and decode"), ("reconstruction", "2 focal stack + RL"),
                      ("annotation", "3 auto-seed objects")):
        step = workspace.show_step(key)
        phase(name, step.run_button.native.click, step)
    annotation = steps["annotation"]
    objects = annotation.objects_layer.value
    n_objects = int(np.asarray(objects.data).max())

    def classify():
        annotation.assign(1, "E")
        if n_objects > 1:
            annotation.assign(2, "N")

    phase("3 assign E / N", classify)
    mask = workspace.show_step("mask")
    for strategy in ("S2", "SART"):
        mask.strategy.value = strategy
        phase(f"4 mask {strategy}", mask.run_button.native.click, mask)
    mask.strategy.value = "S2"
    mask.compare.value = True
    phase("4 mask S2 + compare strategies", mask.run_button.native.click, mask)
    mask.compare.value = False
    simulation = workspace.show_step("simulation")
    phase("5 simulate (re-record)", simulation.run_button.native.click, simulation)
    device = workspace.show_step("device")
    phase("6 connect (simulated DMD)", device.connect_button.native.click)
    phase("6 upload the mask", device.run_button.native.click, device)
    device.disconnect()
    reconstruction = workspace.show_step("reconstruction")
    _cancel_latency(probe, rows, sample, reconstruction, viewer)
    import tempfile

    with tempfile.TemporaryDirectory() as folder:
        session = workspace.show_step("session")
        session.folder.value = Path(folder) / "session"
        phase("save session", session.run_button.native.click, session)
        phase("open session", session.open_button.native.click, session)
        if loop:
            dock = workspace.show_step("loop")
            phase("7 calibrate T", dock.calibrate_button.native.click, dock)
            rows[-1]["opens_window"] = True  # the loop's own viewer, made once T is measured
            dock.iterations.value = 3
            phase("7 run the loop (3 iterations)", dock.run_button.native.click, dock)
            dock.session_folder.value = Path(folder) / "loop"
            phase("7 save session + NWB", dock.save_button.native.click, dock)
            if dock.loop_viewer is not None:
                # hidden, not closed: closing a second viewer that holds 4D image + labels aborts
                # Mesa's llvmpipe here now and then (GLError in a mesh's draw during the teardown)
                dock.loop_viewer.window._qt_window.hide()
                _HIDDEN.append(dock.loop_viewer)
    if sample != "GUV":
        # its ground truth, a sample of its own, opened as a user compares it with their z-stack
        phase("open the ground truth", lambda: viewer.open_sample("napari-vlfe", "microspheres_truth"))
    # napari's own cost of a new layer in this window, nothing of napari-vlfe around it: the floor
    # under every step that adds one
    volume = workspace.steps["annotation"].volume_layer.value
    shape = volume.data.shape
    # in the z-stack's world (scale, origin, um): a layer without units would raise napari's
    # "Inconsistent units" toast, a cost no step of the workspace pays
    world = {"scale": volume.scale, "translate": volume.translate, "units": volume.units,
             "axis_labels": volume.axis_labels}
    rng = np.random.default_rng(0)
    phase("napari alone: add_image", lambda: viewer.add_image(
        rng.random(shape, np.float32), contrast_limits=(0, 1), name="floor image", **world))
    phase("napari alone: add_labels", lambda: viewer.add_labels(
        np.zeros(shape, np.uint8), name="floor labels", **world))
    # and removing one: napari collects the whole process's garbage at every removal
    phase("napari alone: remove a layer", lambda: viewer.layers.remove("floor labels"))
    if loop:
        # the loop's layers open a viewer of their own: napari's cost of a new window, for comparison
        windows = []
        phase(WINDOW_FLOOR_ROW, lambda: windows.append(napari.Viewer(title="floor viewer")))
        _close_hidden(windows[0])
    probe.stop()
    # the pauses between steps, as one row: their longest stall and the collections inside them
    rows.append({"sample": sample, "step": IDLE_ROW, "seconds": sum(b - a for a, b in probe.pauses), "added": 0,
                 "stall": max(probe.longest_gap(a, b) for a, b in probe.pauses),
                 "less_gc": max(probe.longest_gap(a, b, less_collections=True) for a, b in probe.pauses),
                 "collections": [c for a, b in probe.pauses for c in probe.collections_in(a, b)]})
    import gc

    tracked = len(gc.get_objects())  # what a full collection walks, at the end of the run
    # napari's floor in this run: the slower of its two additions (every ratio is against it)
    floor = max(r["stall"] for r in rows[first:] if r["step"].startswith("napari alone: add_"))
    floor_less_gc = max(r["less_gc"] for r in rows[first:] if r["step"].startswith("napari alone: add_"))
    # a step that opens a napari window is held against napari's own new window too (the slower)
    window = [r for r in rows[first:] if r["step"] == WINDOW_FLOOR_ROW]
    for r in rows[first:]:
        opens = r.get("opens_window", False) and bool(window)
        own = max(floor, window[0]["stall"]) if opens else floor
        own_less_gc = max(floor_less_gc, window[0]["less_gc"]) if opens else floor_less_gc
        r["ratio"] = r["stall"] / own
        r["ratio_less_gc"] = r["less_gc"] / own_less_gc
        r["collection_ratios"] = [seconds / floor for seconds in r["collections"]]
        r["tracked_objects"] = tracked
    viewer.close()


def _plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    samples = list(dict.fromkeys(r["sample"] for r in rows))
    right = 1.1 * max(max(r["worst"] for r in rows), TARGET_S)
    fig, axes = plt.subplots(1, len(samples), figsize=(5.5 * len(samples), 4.2), layout="constrained", sharex=True)
    for ax, sample in zip(np.atleast_1d(axes), samples):
        mine = [r for r in rows if r["sample"] == sample]
        ax.barh([r["step"] for r in mine], [r["stall"] for r in mine], color="tab:blue", label="median")
        ax.scatter([r["worst"] for r in mine], [r["step"] for r in mine], color="black", marker="|", s=80,
                   label="worst run", zorder=3)
        ax.axvline(TARGET_S, color="tab:red", linestyle="--", label=f"target {TARGET_S} s")
        ax.invert_yaxis()
        ax.set_xlim(0, right)
        ax.set_xlabel("longest main-thread stall (s)")
        ax.set_title(sample)
    handles, labels = np.atleast_1d(axes)[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncols=3, fontsize=8)
    with atomic_path(path) as target:
        fig.savefig(target, dpi=110, format="png")
    plt.close(fig)


def _summarise(rows: list[dict]) -> list[dict]:
    """One row per (sample, step) over the runs: median duration, median and worst longest stall."""
    import statistics

    summary = {}
    for r in rows:
        summary.setdefault((r["sample"], r["step"]), []).append(r)
    out = []
    for (sample, step), runs in summary.items():
        stalls = [r["stall"] for r in runs]
        ratios = [r["ratio"] for r in runs]
        out.append({"sample": sample, "step": step, "runs": len(runs), "added": max(r["added"] for r in runs),
                    "seconds": statistics.median(r["seconds"] for r in runs),
                    "stall": statistics.median(stalls), "worst": max(stalls),
                    "ratio": statistics.median(ratios), "worst_ratio": max(ratios),
                    "less_gc": statistics.median(r["less_gc"] for r in runs),
                    "ratio_less_gc": statistics.median(r["ratio_less_gc"] for r in runs)})
    return out


def _drive_in_a_fresh_process(sample: str, trace: bool) -> list[dict]:
    """One sample's run in a new interpreter, as a user starts napari and opens the dock: every full
    collection then walks that session's objects alone. (In one process, each run kept the viewers
    of the runs before it, the loop's hidden ones included, and every later collection walked them
    too.)"""
    import json
    import subprocess
    import sys
    import tempfile

    with tempfile.TemporaryDirectory() as folder:
        out = Path(folder) / "rows.json"
        command = [sys.executable, "-m", "benchmarks.ui_responsiveness", "--one", sample, "--rows", str(out)]
        if trace:
            command.append("--trace")
        subprocess.run(command, check=True, cwd=Path(__file__).resolve().parents[1], env=dict(os.environ))
        return json.loads(out.read_text())


def _one(sample: str, rows_path: str, trace: bool) -> None:
    """The child of :func:`_drive_in_a_fresh_process`: drive one sample, write its rows as JSON."""
    import json

    rows: list[dict] = []
    _drive(sample, rows, trace, loop=sample == "GUV")  # the loop's devices: one world
    Path(rows_path).write_text(json.dumps(rows))


def main(trace: bool = False, runs: int = 3) -> None:
    display = None
    if not os.environ.get("DISPLAY"):
        from pyvirtualdisplay import Display

        display = Display(visible=False, size=(1600, 1000), color_depth=24)
        display.start()
    try:
        rows: list[dict] = []
        for _ in range(runs):  # several runs: the machine is shared and a single run is noisy
            for sample in ("GUV", "microspheres"):
                rows += _drive_in_a_fresh_process(sample, trace)
    finally:
        if display is not None:
            display.stop()
    summary = _summarise(rows)
    table = [[r["sample"], r["step"], str(r["added"]), f"{r['seconds']:.2f}", f"{r['stall']:.3f}", f"{r['worst']:.3f}",
              f"{r['ratio']:.2f}x", f"{r['worst_ratio']:.2f}x",
              "met" if r["worst_ratio"] <= TARGET_RATIO else "median only" if r["ratio"] <= TARGET_RATIO else "not met",
              f"{r['less_gc']:.3f}", f"{r['ratio_less_gc']:.2f}x"]
             for r in summary]
    steps = [r for r in summary if not r["step"].startswith(("napari alone", "open the workspace", IDLE_ROW))]
    every = [r for r in summary if not r["step"].startswith(("napari alone", IDLE_ROW))]
    ratio_met = sum(r["worst_ratio"] <= TARGET_RATIO for r in every)
    ratio_median = sum(r["ratio"] <= TARGET_RATIO for r in every)
    over = [f"{r['sample']} {r['step']} ({r['ratio']:.2f}x; {r['ratio_less_gc']:.2f}x less full collections)"
            for r in every if r["ratio"] > TARGET_RATIO]
    ratio_less_gc = sum(r["ratio_less_gc"] <= TARGET_RATIO for r in every)
    # every full collection the probe saw inside a step (napari's own rows included), against its run's floor
    collected = [(seconds, ratio) for r in rows if r["step"] != IDLE_ROW
                 for seconds, ratio in zip(r["collections"], r["collection_ratios"])]
    tracked = [r["tracked_objects"] for r in rows]  # one count per run, on each of its rows
    objects_text = f"{min(tracked):,}-{max(tracked):,} objects at the end of a run"
    collection_text = ""
    if collected:
        seconds = sorted(c[0] for c in collected)
        ratios = sorted(c[1] for c in collected)
        over_target = sum(ratio > TARGET_RATIO for ratio in ratios)
        collection_text = (
            f" In these runs the probe saw {len(collected)} full collections inside the steps (napari's own rows "
            f"included): each took {np.median(seconds):.3f} s by their median ({seconds[0]:.3f}-{seconds[-1]:.3f} s), "
            f"{np.median(ratios):.2f}x the floor of its run ({ratios[0]:.2f}-{ratios[-1]:.2f}x)")
        if over_target == len(ratios):
            collection_text += (
                f", each alone longer than {TARGET_RATIO}x the floor: a step inside which Python runs one misses "
                "the target by the collection itself, wherever it falls.")
        else:
            collection_text += f"; {over_target} of them alone took longer than {TARGET_RATIO}x the floor."

    idle_runs = [r for r in rows if r["step"] == IDLE_ROW]
    idle_seconds = sorted(c for r in idle_runs for c in r["collections"])
    idle_ratios = sorted(c for r in idle_runs for c in r["collection_ratios"])
    idle_rows = {r["sample"]: r for r in summary if r["step"] == IDLE_ROW}
    per_sample = {s: sum(len(r["collections"]) for r in idle_runs if r["sample"] == s) for s in idle_rows}
    idle_text = (f"In these runs the workspace ran {len(idle_seconds)} full collections between steps ("
                 + ", ".join(f"{s} {n}" for s, n in per_sample.items())
                 + f" in {len(idle_runs) // max(1, len(idle_rows))} runs each)")
    if idle_seconds:
        idle_text += (f", each {np.median(idle_seconds):.3f} s by their median ({idle_seconds[0]:.3f}-"
                      f"{idle_seconds[-1]:.3f} s), {np.median(idle_ratios):.2f}x the floor of its run "
                      f"({idle_ratios[0]:.2f}-{idle_ratios[-1]:.2f}x)")
    idle_text += ("; the row \"" + IDLE_ROW + "\" gives the longest stall of those pauses (median over the runs: "
                  + ", ".join(f"{s} {r['stall']:.3f} s, {r['ratio']:.2f}x" for s, r in idle_rows.items())
                  + "). It is not a step and is not counted among them.")
    removals = {r["sample"]: r for r in summary if r["step"] == "napari alone: remove a layer"}
    removal_text = ", ".join(f"{s} {r['stall']:.3f} s ({r['ratio']:.2f}x)" for s, r in removals.items())
    cancels = [r for r in summary if r["step"].startswith("2 cancel")]
    cancel_text = ", ".join(f"{r['sample']} {r['seconds']:.2f} s" for r in cancels)
    floors = {r["sample"]: r for r in summary if r["step"] == "napari alone: add_labels"}
    images = {r["sample"]: r for r in summary if r["step"] == "napari alone: add_image"}
    worst = max(r["worst"] for r in steps)
    n_met = sum(r["worst"] <= TARGET_S for r in steps)
    n_median = sum(r["stall"] <= TARGET_S for r in steps)
    adding = [r for r in steps if r["added"] > 0]
    within_floor = sum(r["stall"] <= max(floors[r["sample"]]["stall"], images[r["sample"]]["stall"]) for r in adding)
    floor_text = ", ".join(f"{s}: image {images[s]['stall']:.3f} s ({images[s]['less_gc']:.3f} s less full collections), "
                           f"labels {floors[s]['stall']:.3f} s ({floors[s]['less_gc']:.3f} s)" for s in floors)
    _plot(summary, DOCS / "ui_responsiveness.png")
    text = f"""# UI responsiveness

Generated by `python -m benchmarks.ui_responsiveness` on {machine()}, napari in a shown 1600 x 1000
window (Xvfb, Mesa llvmpipe). A QTimer on the main thread ticks every {PROBE_MS} ms; a step's
*longest stall* is the longest gap between ticks from its button click until {AFTER_S:g} s after its
result is shown (the layers it adds are drawn then); the driver then waits {PAUSE_S:g} s more, as a user
reads the result, before the next click. "Duration" is click to result. {runs} runs of
each sample, each in a fresh process (a fresh napari, the dock opened, as a user starts), every
step once per run in the order a user works, driven through the workspace's buttons; the table
gives the median over the runs and the worst.

**Against napari's floor** (issue 33's target: every step's longest stall at most {TARGET_RATIO}x the
floor, napari alone adding one layer of the z-stack's shape in the same window and run; the ratio
is taken per run against that run's floor, the slower of napari's two additions; a step that opens
a napari window, GUV's "7 calibrate T" (the loop's own viewer), against the slower of that and
napari's own new viewer in the same run, the row "{WINDOW_FLOOR_ROW}"): within
{TARGET_RATIO}x in every run, {ratio_met} of {len(every)} steps; by their median, {ratio_median} of
{len(every)}{"" if not over else "; above it (median): " + "; ".join(over)}. Cancel in step 2, one
second into the run, to the step idle (median): {cancel_text}.

**Full garbage collections.** Python collects the whole process's cyclic garbage when enough new
objects have been made since the last full collection, inside whatever runs then (with napari, the
steps' layers and the numerics loaded, it walks {objects_text}), and napari runs one
at every layer removal (napari alone removing a layer, median: {removal_text}). The probe records
each one (`gc.callbacks`); the last two columns give each step's longest stall less the full
collections that fell inside it, and its ratio to the floor measured the same way. By that measure
{ratio_less_gc} of {len(every)} steps are within {TARGET_RATIO}x by their median. The target is judged on
the stall as the user sees it, collections included.{collection_text}

**Collections at idle** (`napari_vlfe.widgets._collector`). Left to Python, the collection falls
inside whatever allocates when it is due: before this, inside GUV's SART mask, on top of the
stall of its layers' additions, and the one step over the target. Run at a step's start instead
(tried, not kept), it competed with the step's worker for the two cores and that step went over. The workspace
now runs a due collection (the oldest generation grown by {DUE_GROWTH:g} of what the last full
collection kept, half way to Python's own trigger) once it has been quiet for {IDLE_MS / 1000:g} s
after a step: no worker running or showing its result, no mouse button held, the pointer where it
was; and only from the event loop's own wait (Qt's aboutToBlock), never inside a step's or
napari's processEvents. A user who moves the mouse or clicks again postpones it, up to
{GIVE_UP_S:g} s, after which Python collects as before. The freeze is the collection's own, alone
rather than on top of a layer's drawing. {idle_text}

The older absolute target: no stall longer than {TARGET_S} s. Worst of all steps in all runs: {worst:.3f} s
({"met" if worst <= TARGET_S else "not met"}); steps within the target in every run: {n_met} of
{len(steps)}, by their median: {n_median} of {len(steps)}. The "napari alone" rows of each sample are napari
adding one layer of the z-stack's shape, in its world and units, in the same window (the floor
under every step that adds a layer, median {floor_text}; where a collection fell inside napari's own
addition, the floor is that much higher and the ratios against it that much lower), removing one, and (GUV) opening a new
viewer. Of the {len(adding)} steps that add layers, {within_floor} stall no longer (median) than the slower of
their sample's two floors.

"Open the workspace" builds the tab in front and the Set-up tab; a worker thread imports what the
other steps import (the core's numerics, pandas, Micro-Manager's packages), compiles napari's numba
kernels for label textures and makes the synthetic sample napari's sample menu would otherwise make
on the GUI thread; then the other tabs are built one per turn of the event loop, and a layer of
each kind the steps add (`Workspace.warm_up`: 2D and 3D images, points, int32 object labels, E/N/O
labels with their colours) is handed to napari's own factories for layer controls and canvas
visuals, one per turn, and dropped before it is drawn, so that no step pays napari's first-use
costs of them. None enters the layer list: adding and removing them (as before) put them in the
user's list for a moment and cost a full collection at each removal. Last, in a turn of its own,
one full collection: the one the warm-up's imports and models bring on, which Python would
otherwise run inside the user's first step. pint's unit registry is built on the GUI thread first
(pint's lazy build is not thread-safe). The loop's window and its two layers are made when T has
been measured, one part per turn (a full collection, the viewer hidden, each layer, the window
shown); a run fills them in.

{format_markdown_table(["sample", "step", "layers added", "duration (s)", "longest stall, median (s)",
                        "worst (s)", "/ floor, median", "/ floor, worst", f"<= {TARGET_RATIO}x floor",
                        "less full collections, median (s)", "/ floor, less collections"], table)}

![longest stall per step](ui_responsiveness.png)

What keeps the main thread free: every step computes in a worker thread (napari's
`thread_worker`), and what it hands back is ready to show: contrast limits are computed in the
worker (napari would otherwise scan each new volume on the main thread), the DMD image of a mask
and the DMD frames of an upload too; the numba kernels release the GIL (`nogil=True`); a step that
adds several layers lets the window handle its events between two of them (and the mask step
between the scale bar and the DMD image's colour bar, whose first draws each compile their shaders
and render their text); progress reports that
pile up are shown newest-first instead of one inside another (napari's progress bar handles pending
events while it updates); step 2 adds the focal stack only when asked; saving and opening a
session (its masks' DMD images included) and the loop's session + NWB run in workers; the
comparison plot is drawn to pixels in the worker (matplotlib's Agg canvas, no pyplot), the GUI
thread only shows them; every step reports between its planes, iterations or patterns (the PSF of
step 2 too), so Cancel lands at the next report. What remains (`--trace` prints
the main thread's stack at each stall): napari building a new layer's controls, visuals and overlays
and drawing it, which grows with the layers already in the viewer, and the microsphere sample's
synthetic frame, which napari's sample-data menu makes on the main thread.
"""
    print(write_text_atomic(DOCS / "ui_responsiveness.md", text))


if __name__ == "__main__":
    import sys

    if "--one" in sys.argv:
        _one(sys.argv[sys.argv.index("--one") + 1], sys.argv[sys.argv.index("--rows") + 1], "--trace" in sys.argv)
        # the viewers are left to the exit: closing one holding 4D image + labels aborts Mesa's
        # llvmpipe here now and then, and the rows are written
        os._exit(0)
    runs = int(sys.argv[sys.argv.index("--runs") + 1]) if "--runs" in sys.argv else 3
    main(trace="--trace" in sys.argv, runs=runs)
