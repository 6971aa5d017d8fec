"""What every step widget shares: running one core call in a worker with progress and cancel,
reporting failures as notifications, and finding the pipeline objects that layers carry."""

import threading
from collections.abc import Callable

from magicgui.widgets import Container, Label, PushButton
from qtpy.QtCore import QObject, Signal, Slot

from napari_vlfe._layers import META
from napari_vlfe.core.progress import Cancelled

__all__ = ["META", "StepWidget", "notify"]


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


class StepWidget(Container):
    """A pipeline step: subclasses add their parameters, then call :meth:`run` with one core call."""

    busy_text = "working…"

    def __init__(self, viewer, **kwargs):
        super().__init__(labels=True, **kwargs)
        self._viewer = viewer
        self._cancel = threading.Event()
        self.worker = None
        self.run_button = PushButton(text=self.run_label)
        self.cancel_button = PushButton(text="Cancel", enabled=False)
        self.status = Label(value="")
        self.run_button.changed.connect(self._start)
        self.cancel_button.changed.connect(self.cancel)

    run_label = "Run"

    def finish_layout(self) -> None:
        self.extend([self.run_button, self.cancel_button, self.status])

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

    def run(self, job: Callable, on_result: Callable):
        from napari.qt.threading import create_worker
        from napari.utils import progress

        self._cancel.clear()
        bar = progress(total=0, desc=self.busy_text)
        cancel = self._cancel

        def report(done: int, total: int, message: str) -> None:
            if cancel.is_set():
                raise Cancelled()
            relay.progressed.emit(done, total, message)

        running = {"yes": True}

        def show(done: int, total: int, message: str) -> None:
            # progress goes to napari's progress bar; the status line keeps "working" and then the
            # result, whatever order the queued signals arrive in
            if not running["yes"]:
                return
            bar.total = max(total, 1)
            bar.n = done
            bar.set_description(message)
            bar.refresh()

        relay = _Relay(show)

        def returned(result):
            running["yes"] = False
            try:
                on_result(result)
            except Exception as exc:  # a bad result must not crash the viewer
                notify(f"{self.busy_text} failed: {exc}", error=True)
                self.status.value = f"error: {exc}"
                return
            if self.status.value == self.busy_text:  # the step said nothing more: say it finished
                self.status.value = f"{self.busy_text}: done"

        def errored(exc):
            running["yes"] = False
            if isinstance(exc, Cancelled):
                self.status.value = "cancelled"
                notify(f"{self.busy_text} cancelled")
            else:
                self.status.value = f"error: {exc}"
                notify(f"{self.busy_text} failed: {exc}", error=True)

        def finished():
            bar.close()
            self.run_button.enabled = True
            self.cancel_button.enabled = False
            self._relay = None

        # our own "errored" handler: failures become notifications, not re-raised tracebacks
        worker = create_worker(job, report, _start_thread=False,
                               _connect={"returned": returned, "errored": errored, "finished": finished})
        self._relay = relay  # keep the relay alive as long as the worker
        self.worker = worker
        self.run_button.enabled = False
        self.cancel_button.enabled = True
        self.status.value = self.busy_text
        worker.start()
        return worker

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

    def add_or_update(self, name: str, data, kind: str = "image", **kwargs):
        if name in self._viewer.layers:
            layer = self._viewer.layers[name]
            if layer.data.shape == getattr(data, "shape", None) and type(layer).__name__.lower() == kind:
                layer.data = data
                for key in ("scale", "translate", "metadata"):
                    if key in kwargs:
                        setattr(layer, key, kwargs[key])
                return layer
            self._viewer.layers.remove(name)
        return getattr(self._viewer, f"add_{kind}")(data, name=name, **kwargs)
