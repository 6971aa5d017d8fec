"""What every step widget shares: running one core call in a worker with progress and cancel,
reporting failures as notifications, and finding the pipeline objects that layers carry."""

import contextlib
import threading
import time
import weakref
from collections.abc import Callable

from magicgui.widgets import ComboBox, Container, Label, ProgressBar, PushButton
from psygnal import Signal as Event
from qtpy.QtCore import QObject, Signal, Slot

from napari_vlfe._layers import META, layer_grid
from napari_vlfe.core.progress import Cancelled
from napari_vlfe.widgets._collector import IdleCollector

__all__ = ["META", "StepWidget", "notify", "LayerChoice", "describe", "show_layer", "source_name", "layer_grid",
           "open_4d_window", "carries"]


def describe(widget, text: str, unit: str = ""):
    """Give a control its tooltip: what it sets, in which unit, and (for a number) its range; the
    unit goes into the field's label too ("spacing (um)"), where a user reads it."""
    tip = text
    label = getattr(widget, "label", "")
    if unit and label and f"({unit})" not in label:
        widget.label = f"{label} ({unit})"
    low, high = getattr(widget, "min", None), getattr(widget, "max", None)
    if low is not None and high is not None:
        tip += f" Range {low:g} to {high:g}{(' ' + unit) if unit else ''}."
    elif unit:
        tip += f" In {unit}."
    widget.tooltip = tip
    return widget


def carries(key: str):
    """A layer test: does the layer carry the pipeline object ``key`` (``"mask"``, ``"lightfield"``)?"""
    return lambda layer: key in layer.metadata.get(META, {})


def source_name(layer) -> str:
    """The name of the raw frame (or other source) a layer came from: it keeps the layers of two
    samples apart (``z-stack [GUV]`` beside ``z-stack [microspheres]``)."""
    if layer is None:
        return ""
    return layer.metadata.get(META, {}).get("source") or layer.name


def show_layer(viewer, layer) -> None:
    """Make a new layer visible where the user looks: every slider that is not displayed is moved
    into the layer's extent (to its middle) when it lies outside, and the camera frames the layer."""
    import numpy as np

    extent = np.asarray(layer.extent.world, dtype=float)  # (2, layer.ndim), world order
    offset = viewer.dims.ndim - layer.ndim
    displayed = set(viewer.dims.displayed)
    for axis in range(layer.ndim):
        world_axis = offset + axis
        low, high = extent[0, axis], extent[1, axis]
        if world_axis not in displayed and not (low <= viewer.dims.point[world_axis] <= high):
            viewer.dims.set_point(world_axis, 0.5 * (low + high))
    others = [other for other in viewer.layers if other.ndim == viewer.dims.ndim]
    if layer.ndim < viewer.dims.ndim and others:
        # napari 0.9's fit_to_view indexes the given layers' extent by the displayed world axes, which
        # a lower-dimensional layer alone does not have: frame it together with the smallest layer of
        # full rank (a 2D frame under a z-stack: the frame's extent, and the z-stack's depth)
        size = [np.prod(np.ptp(np.asarray(other.extent.world, float), axis=0)[-2:]) for other in others]
        viewer.fit_to_view(layers=[layer, others[int(np.argmin(size))]])
    else:
        viewer.fit_to_view(layers=[layer])


def open_4d_window(data, lenslet_spacing_um: float, title: str, name: str, contrast_limits):
    """A 4D light field (V, U, T, S) in a napari viewer of its own, on the centre direction: its
    (v, u) sliders never mix with the main viewer's (z, y, x) ones."""
    import napari

    d = lenslet_spacing_um
    window = napari.Viewer(title=title)
    window.add_image(data, name=name, scale=(1, 1, d, d), axis_labels=("v", "u", "t", "s"),
                     units=("pixel", "pixel", "um", "um"), contrast_limits=contrast_limits, colormap="gray")
    n_v, n_u = data.shape[:2]
    window.dims.set_point(0, n_v // 2)
    window.dims.set_point(1, n_u // 2)
    return window


#: the delay between two parts of a job split over turns of the event loop: a timer of 0 ms is a
#: posted event, run before any timer that is due, so the window's own timers would wait for the
#: whole chain
TURN_MS = 10


def _let_the_window_breathe() -> None:
    """Handle pending events (paints, timers, clicks) between two layers a step adds: each new layer
    costs napari 0.15-0.25 s of main-thread work on a slow machine; in one go a step's three layers
    froze the window for their sum (docs/ui_responsiveness.md)."""
    from qtpy.QtWidgets import QApplication

    app = QApplication.instance()
    if app is not None:
        app.processEvents()


#: every step widget of the process (all workspaces), and how many results are being shown now
_STEPS: "weakref.WeakSet[StepWidget]" = weakref.WeakSet()
_RESULTS_SHOWING = [0]
#: the process's one idle collector (Python's garbage collector is one per process): busy while any
#: step's core call runs or its result is shown
IDLE_COLLECTOR = IdleCollector(busy=lambda: _RESULTS_SHOWING[0] > 0 or any(step.busy for step in list(_STEPS)))


class LayerChoice(ComboBox):
    """A combo box of the viewer's layers that a step can use.

    ``accepts(layer)`` decides what is offered (any compatible layer, from napari-vlfe or another
    tool); ``preferred(layer)`` what may become the default: until the user picks a layer, the
    newest preferred layer is chosen whenever one is added, so the default follows the work (the
    previous step's newest output). A layer the user picked stays picked while others come and go;
    when the chosen layer is removed, the newest preferred layer takes its place, or none: never an
    accepted layer of another kind (a ground truth, a user's other image), which a user must pick.
    """

    def __init__(self, owner, label: str, accepts, preferred=None, tooltip: str = ""):
        self._owner, self._accepts = owner, accepts
        self._preferred = preferred or accepts
        self._picked = None  # the layer the user chose, if any
        self._setting = False  # True while the box itself sets its value (not a user's pick)
        super().__init__(label=label, choices=self._choices, tooltip=tooltip or None, nullable=True)
        layers = owner._viewer.layers
        # the layer list outlives the box (a viewer's teardown removes every layer after the docks
        # are gone): both handlers first ask whether the box still exists (_gone); no Python slot on
        # the box's own destruction (Qt calls those while it tears the widget down)
        layers.events.inserted.connect(self._inserted)
        layers.events.removed.connect(self._removed)
        self.changed.connect(self._user_changed)
        self._set(self._newest_preferred())

    @staticmethod
    def _safe(test, layer) -> bool:
        try:
            return bool(test(layer))
        except Exception:  # a layer of unexpected form is not offered, not an error
            return False

    def _choices(self, *_):
        return [(layer.name, layer) for layer in self._owner._viewer.layers if self._safe(self._accepts, layer)]

    def _set(self, layer) -> None:
        """Set the value as the box's own choice (never counted as a user's pick)."""
        setting, self._setting = self._setting, True
        try:
            self.value = layer
        finally:
            self._setting = setting

    def follow(self, layer) -> None:
        """Choose ``layer`` as the step's default (a step's own new output), not as a user's pick:
        the default goes on following the work."""
        self._set(layer)

    def _user_changed(self, value) -> None:
        if not self._setting:
            self._picked = value

    def _newest_preferred(self):
        for layer in reversed(list(self._owner._viewer.layers)):  # opened after the data: the newest
            if self._safe(self._accepts, layer) and self._safe(self._preferred, layer):
                return layer
        return None

    def _gone(self) -> bool:
        """The step closed, or the Qt box deleted: events must not touch it."""
        if getattr(self._owner, "closed", False):
            return True
        try:
            from qtpy import sip

            return bool(sip.isdeleted(self.native))
        except (ImportError, TypeError, RuntimeError):
            return False

    def _keep(self, current) -> None:
        """Choices refreshed, ``current`` kept while it is a usable layer of the viewer, else the
        newest preferred layer, or none."""
        self.reset_choices()
        usable = current is not None and current in self._owner._viewer.layers and self._safe(self._accepts, current)
        self._set(current if usable else self._newest_preferred())

    def reset_choices(self, *_):
        """Refresh the offered layers; the value the box held stays chosen when it is still offered
        (a refresh is never a user's pick)."""
        setting, self._setting = self._setting, True
        try:
            super().reset_choices()
        finally:
            self._setting = setting

    def _inserted(self, event):
        if self._gone():
            return
        with contextlib.suppress(RuntimeError):  # deleted between the test and the call
            current = self.value
            self._keep(current)
            layer = event.value
            picked = self._picked is not None and self._picked in self._owner._viewer.layers
            if not picked and self._safe(self._accepts, layer) and self._safe(self._preferred, layer):
                self._set(layer)

    def _removed(self, event):
        if self._gone():
            return
        if self._picked is event.value:
            self._picked = None
        with contextlib.suppress(RuntimeError):
            self._keep(self.value)


class _Relay(QObject):
    """Carries progress from the worker thread to the GUI thread.

    The relay lives in the GUI thread and its slot is a QObject method, so a signal emitted in the
    worker thread reaches the slot through Qt's event queue (a plain Python callable would be
    called in the emitting thread)."""

    progressed = Signal(int, int, str)

    def __init__(self, callback):
        super().__init__()
        self._callback = callback
        self.progressed.connect(self.forward)

    @Slot(int, int, str)
    def forward(self, done, total, message):
        self._callback(done, total, message)


def notify(message: str, error: bool = False) -> None:
    from napari.utils.notifications import show_error, show_info

    (show_error if error else show_info)(message)


def checked_path(edit, field: str, *, folder: bool = False, required: bool = False, must_exist: bool = True):
    """The path a file or folder field holds, or None when its text is empty (a cleared field's value
    reads ".", the working directory, which must not stand for "nothing chosen").

    Errors name the field: an empty field that is ``required``, a folder where a file is asked for
    (or a file where a folder is), a path that does not exist (unless ``must_exist`` is False: a
    folder to be made). The reader's own message would name the frame it was reading, not the field.
    """
    from pathlib import Path

    text = getattr(getattr(edit, "line_edit", None), "value", None)
    value = edit.value
    if value is None or str(value) in ("", ".") or (isinstance(text, str) and not text.strip()):
        if required:
            raise ValueError(f"{field}: empty; choose a {'folder' if folder else 'file'}")
        return None
    path = Path(value)
    if folder and path.is_file():
        raise ValueError(f"{field}: {path} is a file; expected a folder")
    if not folder and path.is_dir():
        raise ValueError(f"{field}: {path} is a folder; expected a file")
    if must_exist and not path.exists():
        raise FileNotFoundError(f"{field}: {path} does not exist")
    return path


class _CloseWatch(QObject):
    """Calls ``on_close`` when the watched window is about to close (its Close event), before napari
    tears the window and the docks in it down."""

    def __init__(self, on_close):
        super().__init__()
        self._on_close = on_close

    def eventFilter(self, watched, event):  # noqa: N802 (Qt's name)
        from qtpy.QtCore import QEvent

        if event.type() == QEvent.Type.Close:
            self._on_close()
        return False


class StepWidget(Container):
    """A pipeline step: subclasses add their parameters, then call :meth:`run` with one core call.

    Workers never outlive the step: when the window holding it closes, or the step's Qt widget is
    deleted, :meth:`shutdown` cancels the running core call and waits for its thread, and every
    callback still queued for the GUI thread (progress, result, error) finds the step closed and
    does nothing (it would otherwise touch deleted Qt objects, which aborts the process).
    """

    busy_text = "working…"
    #: emitted with the step's result after it was shown (the workspace links the steps with it)
    finished = Event(object)
    #: how long :meth:`shutdown` waits for a cancelled core call to stop (s): the steps report
    #: between planes, iterations and patterns, each well under this on the slowest machine measured
    shutdown_timeout_s = 30.0

    def __init__(self, viewer, **kwargs):
        super().__init__(labels=True, **kwargs)
        self._viewer = viewer
        self._cancel = threading.Event()
        self.worker = None
        self._running: list[threading.Event] = []  # one "done" event per core call not yet returned
        self._closed = {"yes": False}  # a dict: the destroyed handler must not hold the widget
        self._watch = None
        _STEPS.add(self)  # the idle collector asks every step whether it is busy
        #: threads of the step's core calls (None: :func:`~napari_vlfe.core.threads.default_threads`);
        #: the workspace sets it from the Set-up tab
        self.threads: int | None = None
        self.run_button = PushButton(text=self.run_label)
        self.cancel_button = PushButton(text="Cancel", enabled=False)
        self.progress_bar = ProgressBar(value=0, min=0, max=1, visible=False, label="")
        # the running step's message: a line of its own (as the bar's row label it widened every label
        # of the form, clipping the fields' values)
        self.progress_line = Label(value="", visible=False)
        self.progress_line.native.setWordWrap(True)
        self.progress_line.tooltip = "What the running step is doing."
        self.status = Label(value="")
        self.status.native.setWordWrap(True)
        #: buttons that start work of this step: disabled while any of its workers runs (one at a time)
        self.busy_buttons: list = [self.run_button]
        self.run_button.tooltip = "Run this step in the background (the viewer stays usable; Cancel stops it)."
        self.cancel_button.tooltip = "Stop the running step at its next chunk; nothing of it is added."
        self.status.tooltip = "What the step did last, with its figures."
        self.progress_bar.tooltip = "How far the running step is."
        self.run_button.changed.connect(self._start)
        self.cancel_button.changed.connect(self.cancel)
        closed, cancel = self._closed, self._cancel

        def on_destroyed(*_):
            # the Qt widget is gone: nothing may touch it; the core call stops at its next report
            closed["yes"] = True
            cancel.set()

        # connected only while a core call runs (see run): a step nobody holds is collected by
        # Python's garbage collector, which may clear the objects this handler uses before sip
        # deletes the widget and Qt emits destroyed (seen: the Event's lock gone, and a segfault)
        self._on_destroyed = on_destroyed

    run_label = "Run"

    @property
    def closed(self) -> bool:
        """Whether the step was shut down (its window closed or its widget deleted)."""
        return self._closed["yes"]

    def finish_layout(self) -> None:
        self.extend([self.run_button, self.cancel_button, self.progress_bar, self.progress_line, self.status])

    # subclasses implement: prepare() -> (callable taking a progress callback, result handler)
    def prepare(self):
        raise NotImplementedError

    def _start(self, *_):
        try:
            job, on_result = self.prepare()
        except (ValueError, KeyError, TypeError, FileNotFoundError) as exc:
            self.status.value = f"error: {exc}"
            notify(str(exc), error=True)
            return None
        return self.run(job, on_result)

    def shutdown(self, timeout_s: float | None = None) -> bool:
        """Cancel the running core calls, wait for their threads (up to ``timeout_s``, default
        :attr:`shutdown_timeout_s`) and drop every callback still to come; True when none is left
        running. Called when the step's window closes; safe to call more than once."""
        self._closed["yes"] = True
        self._cancel.set()
        deadline = time.monotonic() + (self.shutdown_timeout_s if timeout_s is None else timeout_s)
        for done in list(self._running):
            done.wait(max(0.0, deadline - time.monotonic()))
        return not any(not done.is_set() for done in self._running)

    def _watch_window(self) -> None:
        """Shut down when the top-level window holding the step closes (napari's main window)."""
        window = self.native.window()
        if self._watch is None and window is not None and window is not self.native:
            self._watch = _CloseWatch(self.shutdown)
            window.installEventFilter(self._watch)

    @property
    def busy(self) -> bool:
        """Whether a worker of this step is running (a second one is refused: two workers on one
        step raced each other's results, e.g. two calibrations of T on one core)."""
        return bool(self._running) or (self.worker is not None and self.worker.is_running)

    def run(self, job: Callable, on_result: Callable, busy_text: str | None = None):
        """Run ``job(progress)`` in a worker and hand its result to ``on_result`` in the GUI thread;
        ``busy_text`` names this run in the status line and notifications (default: the step's
        :attr:`busy_text`). Returns the worker, or None while another run of the step is going."""
        from napari.qt.threading import create_worker
        from napari.utils import progress

        if self.closed or self.busy:
            return None
        text = busy_text or self.busy_text
        self._cancel.clear()
        self._watch_window()
        bar = progress(total=0, desc=text)
        cancel, closed = self._cancel, self._closed
        done = threading.Event()
        self._running.append(done)

        threads = self.threads

        def work(progress_callback):
            from napari_vlfe.core.threads import thread_limits

            try:
                with thread_limits(threads):  # the Set-up tab's threads, else the free CPUs
                    return job(progress_callback)
            finally:
                done.set()  # the core call returned or raised: shutdown() may stop waiting

        def report(done_: int, total: int, message: str) -> None:
            if cancel.is_set():
                raise Cancelled()
            relay.progressed.emit(done_, total, message)

        running = {"yes": True}
        newest = {"report": None, "showing": False}

        def alive(callback):
            """A GUI-thread callback that does nothing once the step closed, and never lets a
            deleted Qt object's RuntimeError reach Qt (which aborts the process)."""

            def guarded(*args):
                if closed["yes"]:
                    return None
                try:
                    return callback(*args)
                except RuntimeError as exc:
                    if "deleted" not in str(exc):
                        raise
                    closed["yes"] = True  # its widgets are gone: the step is closed
                    return None

            return guarded

        @alive
        def show(done_: int, total: int, message: str) -> None:
            # progress goes to napari's progress bar; the status line keeps "working" and then the
            # result, whatever order the queued signals arrive in
            if not running["yes"]:
                return
            newest["report"] = (done_, total, message)
            if newest["showing"]:
                # napari's bar handles pending events while it updates, which delivers the next
                # queued report inside this one: keep only the newest, shown by the outer call
                # (reports piled up would otherwise nest one update in another, one level each)
                return
            newest["showing"] = True
            try:
                while newest["report"] is not None and running["yes"] and not closed["yes"]:
                    done_, total, message = newest["report"]
                    newest["report"] = None
                    bar.total = max(total, 1)
                    bar.n = done_
                    bar.set_description(message)
                    bar.refresh()
                    self.progress_bar.max = max(total, 1)  # the dock's own bar: napari's sits in a collapsed dock
                    self.progress_bar.value = min(done_, max(total, 1))
                    self.progress_line.value = message
            finally:
                newest["showing"] = False

        relay = _Relay(show)

        @alive
        def returned(result):
            running["yes"] = False
            # busy while the result is shown: adding layers hands the event loop its pending events
            # (_let_the_window_breathe), this worker's "finished" among them
            _RESULTS_SHOWING[0] += 1
            try:
                try:
                    on_result(result)
                except Exception as exc:  # a bad result must not crash the viewer
                    notify(f"{text} failed: {exc}", error=True)
                    self.status.value = f"error: {exc}"
                    return
                self.finished.emit(result)
            finally:
                _RESULTS_SHOWING[0] -= 1
            # the step's figures, then "done": the status line never keeps saying "computing"
            said = self.status.value
            self.status.value = f"{text}: done" if said == text else f"{said} - done"

        @alive
        def errored(exc):
            running["yes"] = False
            if isinstance(exc, Cancelled):
                self.status.value = "cancelled"
                notify(f"{text} cancelled")
            else:
                self.status.value = f"error: {exc}"
                notify(f"{text} failed: {exc}", error=True)

        def finished():
            if done in self._running:
                self._running.remove(done)
            with contextlib.suppress(RuntimeError, TypeError):  # the widget may be gone already
                self.native.destroyed.disconnect(self._on_destroyed)
            with contextlib.suppress(RuntimeError):  # napari's bar, whose dock may be gone with its window
                bar.close()
            self._relay = None
            alive(self._idle)()
            # a full collection that is due runs once the workspace is quiet, not in the next click
            IDLE_COLLECTOR.step_ended()

        # our own "errored" handler: failures become notifications, not re-raised tracebacks
        worker = create_worker(work, report, _start_thread=False,
                               _connect={"returned": returned, "errored": errored, "finished": finished})
        self._relay = relay  # keep the relay alive as long as the worker
        self.worker = worker
        for button in self.busy_buttons:
            button.enabled = False
        self.cancel_button.enabled = True
        self.status.value = text
        self.progress_bar.value, self.progress_bar.max = 0, 1
        self.progress_bar.visible = True
        self.progress_line.value, self.progress_line.visible = text, True
        self.native.destroyed.connect(self._on_destroyed)  # until finished(): the worker holds the step
        worker.start()
        return worker

    def _idle(self) -> None:
        self.progress_bar.visible = False
        self.progress_line.visible = False
        self.cancel_button.enabled = False
        self.sync_buttons()

    def sync_buttons(self) -> None:
        """Enable the step's buttons for its state (none runs): by default every busy button;
        a step whose buttons need a previous result overrides it."""
        for button in self.busy_buttons:
            button.enabled = True

    def cancel(self, *_):
        """Ask the running core call to stop at its next chunk boundary."""
        self._cancel.set()

    # helpers --------------------------------------------------------------------------------
    def layer_meta(self, layer, key: str, what: str):
        if layer is None:
            raise ValueError(f"choose a layer with {what}")
        value = layer.metadata.get(META, {}).get(key)
        if value is None:
            raise ValueError(f"layer '{layer.name}' carries no {what}; run the previous step first")
        return value

    def add_or_update(self, name: str, data, kind: str = "image", viewer=None, **kwargs):
        """Add a step's output layer, or replace the one of the same name (the same step on the same
        source); the layer is then shown where the user looks (:func:`show_layer`). ``viewer``: a
        viewer other than the step's own (the loop's window)."""
        viewer = self._viewer if viewer is None else viewer
        if name in viewer.layers:
            layer = viewer.layers[name]
            # __class__, not type(): a dock's viewer hands out layers behind napari's PublicOnlyProxy,
            # whose type() is the proxy (every update removed and re-added the layer, a floor's stall).
            # Of another shape but as many axes, the layer takes the data too: napari re-slices it,
            # where a removal would cost a full garbage collection (docs/ui_responsiveness.md)
            if layer.ndim == getattr(data, "ndim", None) and layer.__class__.__name__.lower() == kind:
                layer.data = data
                for key in ("scale", "translate", "metadata", "contrast_limits"):
                    if key in kwargs:
                        setattr(layer, key, kwargs[key])
                show_layer(viewer, layer)
                return layer
            viewer.layers.remove(name)
        layer = getattr(viewer, f"add_{kind}")(data, name=name, **kwargs)
        show_layer(viewer, layer)
        _let_the_window_breathe()
        return layer
