"""The napari-vlfe workspace: every step in one dock, as tabs that scroll, linked to each other.

One dock keeps the canvas large (separate docks for eight steps left it a fifth of the window);
each tab scrolls instead of stretching the window; the steps hand their outputs on (a decoded
light field becomes step 2's default, the Set-up tab shows and edits the optics step 1 uses).
"""

from __future__ import annotations

import atexit
import threading
from collections.abc import Mapping
from typing import TYPE_CHECKING

from qtpy.QtCore import Qt, Signal
from qtpy.QtWidgets import (
    QButtonGroup,
    QGridLayout,
    QScrollArea,
    QSizePolicy,
    QStackedWidget,
    QToolButton,
    QVBoxLayout,
    QWidget,
)

from napari_vlfe.widgets._annotation import AnnotationWidget
from napari_vlfe.widgets._common import META, source_name
from napari_vlfe.widgets._device import DeviceDock
from napari_vlfe.widgets._imaging import CalibrationWidget, ReconstructionWidget
from napari_vlfe.widgets._loop import LoopDock
from napari_vlfe.widgets._masks import MaskWidget
from napari_vlfe.widgets._session import SessionWidget
from napari_vlfe.widgets._setup_widget import OpticalSetupWidget
from napari_vlfe.widgets._simulation import SimulationWidget

if TYPE_CHECKING:
    import napari

__all__ = ["Workspace", "TABS"]

#: (key, tab title, tooltip, widget class), in the order of the work
TABS = (
    ("calibration", "1 Import", "Open a raw light field, calibrate its lenslets, decode it to 4D", CalibrationWidget),
    ("reconstruction", "2 Volume", "Focal stack and 3D deconvolution: the z-stack", ReconstructionWidget),
    ("annotation", "3 Label", "E/N/O labels: objects to excite (E) and to keep dark (N)", AnnotationWidget),
    ("mask", "4 Mask", "The illumination mask: S1-S3 ray casts or SART / FISTA on v = B r", MaskWidget),
    ("simulation", "5 Simulate", "What the mask does in the sample, with the effects chosen", SimulationWidget),
    ("device", "6 DMD", "Upload the mask's frames to a DLPC900 and run them", DeviceDock),
    ("loop", "7 Loop", "The closed loop through Micro-Manager devices: calibrate T, record, mask, project, "
                       "re-record, compare with the prediction", LoopDock),
    ("setup", "Set-up", "The optics of the chosen raw frame, and their sampling", OpticalSetupWidget),
    ("session", "Session", "Save or reopen the work", SessionWidget),
)

_KEYS = tuple(key for key, *_ in TABS)
_CLASSES = {key: widget_class for key, _, _, widget_class in TABS}

#: how long the exit waits for a warm-up worker still importing (seconds on a slow machine)
WARM_UP_JOIN_S = 60.0
#: the warm-up collects once when its worker imported at least this many modules: the steps'
#: imports (some 900 modules: scipy, pandas, pymmcore-plus, numba's compiler) make enough objects
#: to bring on a full collection; a later dock in the same process imports none
WARM_UP_COLLECT_AFTER_MODULES = 50
#: the warm-up workers' ends, one event each, set when its work is done
_WARM_UPS: list = []


def _join_warm_ups() -> None:
    """Wait for the warm-up workers still running (at exit: a worker still importing when Python
    tears PyQt's objects down would emit into deleted signals, which aborts the process)."""
    from qtpy.QtCore import QThreadPool

    if not _WARM_UPS or any(not done.wait(WARM_UP_JOIN_S) for done in list(_WARM_UPS)):
        return  # none started in this process, or one still running after the wait
    # the work is done; the worker's own ends (its signals) still run on the pool's thread
    QThreadPool.globalInstance().waitForDone(int(WARM_UP_JOIN_S * 1000))

atexit.register(_join_warm_ups)

#: the widest the workspace gets: the width of napari's layer controls, whose column it joins
DOCK_WIDTH_PX = 330
#: tab buttons per row: nine titles in rows of three fit the dock's width without scroll arrows
TABS_PER_ROW = 3
#: the widest a field's label gets; a longer one wraps onto a second line
LABEL_MAX_PX = 104
#: the narrowest a path field gets: wide enough for a file name's tail ("...guv/white.tif")
PATH_FIELD_MIN_PX = 150


class TabRows(QWidget):
    """Tabs as rows of buttons over a stack of pages: every step is one click away at the dock's
    width (a tab bar showed four of nine titles, the others behind scroll arrows). Offers the part of
    QTabWidget's interface the workspace uses (count, tabText, widget, currentIndex, setCurrentIndex,
    currentChanged)."""

    #: the index of the page brought to the front (before it is shown)
    currentChanged = Signal(int)  # noqa: N815 (QTabWidget's name)

    def __init__(self, per_row: int = TABS_PER_ROW):
        super().__init__()
        self._per_row = per_row
        self._buttons: list[QToolButton] = []
        self._group = QButtonGroup(self)
        self._group.setExclusive(True)
        self._grid = QGridLayout()
        self._grid.setContentsMargins(2, 2, 2, 2)
        self._grid.setSpacing(2)
        self._stack = QStackedWidget()
        layout = QVBoxLayout(self)
        layout.setContentsMargins(0, 0, 0, 0)
        layout.setSpacing(2)
        layout.addLayout(self._grid)
        layout.addWidget(self._stack)
        self._group.idClicked.connect(self.setCurrentIndex)
        # the tab in front reads as chosen (napari's theme draws a checked tool button like the rest)
        self.setStyleSheet("QToolButton:checked { font-weight: bold; border-bottom: 2px solid palette(highlight); }")

    def addTab(self, page: QWidget, title: str) -> int:  # noqa: N802 (QTabWidget's name)
        index = len(self._buttons)
        button = QToolButton()
        button.setText(title)
        button.setCheckable(True)
        button.setAutoRaise(True)
        button.setSizePolicy(QSizePolicy.Policy.Expanding, QSizePolicy.Policy.Fixed)
        self._group.addButton(button, index)
        self._grid.addWidget(button, index // self._per_row, index % self._per_row)
        self._buttons.append(button)
        self._stack.addWidget(page)
        if index == 0:
            button.setChecked(True)
        return index

    def setTabToolTip(self, index: int, tip: str) -> None:  # noqa: N802
        self._buttons[index].setToolTip(tip)

    def tabButton(self, index: int) -> QToolButton:  # noqa: N802
        return self._buttons[index]

    def count(self) -> int:
        return len(self._buttons)

    def tabText(self, index: int) -> str:  # noqa: N802
        return self._buttons[index].text()

    def widget(self, index: int) -> QWidget | None:
        return self._stack.widget(index)

    def currentIndex(self) -> int:  # noqa: N802
        return self._stack.currentIndex()

    def setCurrentIndex(self, index: int) -> None:  # noqa: N802
        self._buttons[index].setChecked(True)
        self.currentChanged.emit(index)
        self._stack.setCurrentIndex(index)


class _Steps(Mapping):
    """The workspace's steps by key (every key of :data:`TABS`), each step's widget built on first
    use: building all nine when the dock opened imported the core's modules on the GUI thread (1.2 s
    in a fresh process, the window frozen). Iterating builds every step; :meth:`built` gives only
    those built so far (what closing and the thread setting act on)."""

    def __init__(self, build):
        self._build = build
        self._made: dict = {}

    def __getitem__(self, key: str):
        if key not in self._made:
            if key not in _KEYS:
                raise KeyError(key)
            self._made[key] = self._build(key)
        return self._made[key]

    def __contains__(self, key) -> bool:
        return key in _KEYS

    def __iter__(self):
        return iter(_KEYS)

    def __len__(self) -> int:
        return len(_KEYS)

    def built(self) -> dict:
        return dict(self._made)


class Workspace(QWidget):
    """All napari-vlfe steps in one tabbed, scrolling dock."""

    def __init__(self, viewer: napari.viewer.Viewer):
        super().__init__()
        self._viewer = viewer
        self._threads: int | None = None
        self.tabs = TabRows()
        self._pages: dict[str, QScrollArea] = {}
        for key, title, tip, _ in TABS:
            scroll = QScrollArea()
            scroll.setWidgetResizable(True)
            scroll.setHorizontalScrollBarPolicy(Qt.ScrollBarPolicy.ScrollBarAlwaysOff)
            scroll.setFrameShape(QScrollArea.Shape.NoFrame)
            self._pages[key] = scroll
            index = self.tabs.addTab(scroll, title)
            self.tabs.setTabToolTip(index, tip)
        # the tab in front, and those the others talk to, now; the rest when the dock has opened
        # (after the warm-up's worker imported what they import) or when first shown
        self.steps = _Steps(self._build_step)
        for key in ("calibration", "setup"):
            self.steps[key]
        self.tabs.currentChanged.connect(self._build_shown)
        layout = QVBoxLayout(self)
        layout.setContentsMargins(0, 0, 0, 0)
        layout.addWidget(self.tabs)
        self.setMaximumWidth(DOCK_WIDTH_PX)
        self._placed = False
        self.warmed_up = False
        self._warm_up_imported = 0  # modules the warm-up worker imported
        self._warm_up_done = threading.Event()
        self._warm_up_done.set()  # none started yet
        self._link()

    def _build_shown(self, index: int) -> None:
        self.steps[_KEYS[index]]

    def _build_step(self, key: str) -> QWidget:
        from napari_vlfe.widgets._common import StepWidget

        step = _CLASSES[key](self._viewer)
        _narrow(step)
        self._pages[key].setWidget(step.native)
        if isinstance(step, StepWidget):
            step.threads = self._threads
        return step

    def event(self, event):
        """Taken out of its dock (the dock closed: napari re-parents the widget to nothing, then
        deletes the dock): every step's running core call is cancelled and joined first."""
        from qtpy.QtCore import QEvent

        if event.type() == QEvent.Type.ParentChange and self.parent() is None:
            self.shutdown()
        return super().event(event)

    def shutdown(self) -> bool:
        """Cancel and join every step's running core call (:meth:`StepWidget.shutdown`); True when
        none is left running."""
        from napari_vlfe.widgets._common import StepWidget

        # the warm-up worker is not joined here: superqt holds it and its signals past the dock, and
        # the exit waits for it (_join_warm_ups); waiting here would freeze the window while it imports
        results = [step.shutdown() for step in self.steps.built().values() if isinstance(step, StepWidget)]
        return all(results)

    def showEvent(self, event):  # noqa: N802 (Qt's name)
        super().showEvent(event)
        if not self._placed:
            self._placed = True
            from qtpy.QtCore import QTimer

            QTimer.singleShot(0, self.join_layer_column)
            QTimer.singleShot(50, self._start_warm_up)

    def _start_warm_up(self) -> None:
        """The first-use costs that need no window (imports, the unit registry, layer models) in a
        worker thread; then, back in the GUI thread, those that do (:meth:`warm_up`)."""
        import pint
        from napari.qt.threading import create_worker

        # pint builds its application registry lazily and not thread-safely: the object becomes a
        # UnitRegistry before its definitions are loaded, so a layer the GUI thread adds meanwhile
        # (a user's first click) finds no 'pixel' (UndefinedUnitError, seen in CI). Built here, on
        # the GUI thread, before the worker starts: 0.2-0.3 s once per process, while the dock opens.
        pint.get_application_registry().parse_units("pixel")
        done = self._warm_up_done
        done.clear()

        def job():
            import sys

            before = len(sys.modules)
            try:
                _warm_up_models()
            finally:
                self._warm_up_imported = len(sys.modules) - before
                done.set()

        worker = create_worker(job, _start_thread=False)
        worker.finished.connect(self._warm_up_if_open)
        self._warm_up_worker = worker  # held: a worker nobody holds may be collected mid-run
        _WARM_UPS[:] = [event for event in _WARM_UPS if not event.is_set()] + [done]
        worker.start()

    def _warm_up_if_open(self) -> None:
        """Back on the GUI thread: the steps not built yet, one per turn of the event loop (each
        20-30 ms once its imports are done), then :meth:`warm_up`."""
        from qtpy.QtCore import QTimer

        from napari_vlfe.widgets._common import TURN_MS

        try:
            if self._viewer.window is None or not self.isVisible():
                return
            missing = [key for key in _KEYS if key not in self.steps.built()]
            if missing:
                self.steps[missing[0]]
                QTimer.singleShot(TURN_MS, self._warm_up_if_open)
            else:
                self.warm_up()
        except RuntimeError:  # the dock or the viewer closed while the worker ran
            pass

    def warm_up(self) -> None:
        """Pay napari's first-use costs of the layer kinds the steps add (imports, layer controls,
        canvas visuals: 0.2-0.4 s for the first int32 labels on a slow machine) once, when the dock
        opens, instead of inside the first step that adds such a layer (docs/ui_responsiveness.md).
        One kind per turn of the event loop; :attr:`warmed_up` when all are done."""
        import numpy as np

        from napari_vlfe._layers import class_labels_kwargs
        from napari_vlfe.core.grid import VolumeGrid

        layers = self._viewer.layers
        unit = str(layers[-1].units[-1]) if len(layers) else "um"
        # objects are int32 labels, E/N/O uint8 labels with the class colours: napari converts each
        # (dtype, colormap) kind to a texture with its own numba kernel, compiled or loaded on first use
        objects = np.zeros((2, 2, 2), np.int32)
        objects[0, 0, 0] = 1
        classes = class_labels_kwargs(VolumeGrid.centred([0.0, 1.0], 2, 2, 1.0, 1.0), "napari-vlfe warm-up classes")
        kinds = []
        for add, data, kwargs in (("add_image", np.zeros((2, 2), np.float32), {}),
                                  ("add_points", np.zeros((1, 2)), {}),
                                  ("add_image", np.zeros((2, 2, 2), np.float32), {}),
                                  ("add_labels", objects, {}),
                                  ("add_labels", np.ones((2, 2, 2), np.uint8), classes)):
            kind = add[4:]
            if not kwargs and any(layer.__class__.__name__.lower() == kind and layer.ndim == data.ndim
                                  and getattr(layer.data, "dtype", None) == data.dtype for layer in layers):
                continue  # the user's own layers paid for it already
            # in the units of the layers there (um, as the steps' layers, in an empty viewer):
            # napari warns when a viewer mixes units
            kinds.append((add, data, {"name": f"napari-vlfe warm-up {kind}", **kwargs, "units": (unit,) * data.ndim}))
        self._warm_up_kinds = kinds
        self._warm_up_next()

    def _warm_up_next(self) -> None:
        import gc

        from qtpy.QtCore import QTimer

        from napari_vlfe.widgets._common import IDLE_COLLECTOR, TURN_MS

        try:
            if self._warm_up_kinds:
                _pay_first_use(self._viewer, *self._warm_up_kinds.pop(0))
                QTimer.singleShot(TURN_MS, self._warm_up_next)
                return
            # last, in a turn of its own: the full garbage collection that the warm-up's imports
            # and models bring on (0.2-0.4 s here), where the worker imported the steps' modules
            # (the first dock of the process). Python would run it anyway once enough objects have
            # been made, inside whatever runs then: the user's first step
            if self._warm_up_imported >= WARM_UP_COLLECT_AFTER_MODULES:
                gc.collect()
                IDLE_COLLECTOR.collected()  # the baseline the next idle collection is due against
            self.warmed_up = True
        except RuntimeError:  # the viewer closed meanwhile
            pass

    def join_layer_column(self) -> bool:
        """Move the workspace's dock under napari's layer list, once, when first shown.

        napari docks a plugin's widget on the right; beside the layer controls' column (320 px at
        least) that leaves the canvas about half of a 1600 x 1000 window. Under the layer list, in
        the column that is there anyway, the canvas keeps about three quarters; the tabs scroll, and
        the user can still drag the dock anywhere."""
        from qtpy.QtWidgets import QDockWidget, QMainWindow

        dock = self.parentWidget()
        while dock is not None and not isinstance(dock, QDockWidget):
            dock = dock.parentWidget()
        window = dock.parentWidget() if dock is not None else None
        if not isinstance(window, QMainWindow) or dock.isFloating():
            return False
        columns = {d.windowTitle(): d for d in window.findChildren(QDockWidget) if d.isVisible() and d is not dock}
        layer_list, controls = columns.get("layer list"), columns.get("layer controls")
        if layer_list is None or window.dockWidgetArea(layer_list) != Qt.DockWidgetArea.LeftDockWidgetArea:
            return False
        window.splitDockWidget(layer_list, dock, Qt.Orientation.Vertical)
        docks = [d for d in (controls, layer_list) if d is not None] + [dock]
        height = max(window.height(), 600)
        shares = {3: (0.30, 0.32, 0.38), 2: (0.4, 0.6)}[len(docks)]
        window.resizeDocks(docks, [int(height * f) for f in shares], Qt.Orientation.Vertical)
        # the column as wide as the workspace wants (napari's layer controls leave it ~270 px, where
        # a label and a value do not both fit)
        window.resizeDocks([dock], [DOCK_WIDTH_PX], Qt.Orientation.Horizontal)
        return True

    def _link(self):
        """The steps hand on what they make through their signals and public methods."""
        calibration, setup = self.steps["calibration"], self.steps["setup"]
        setup.setup_changed.connect(calibration.use_default_setup)
        setup.applied.connect(self._use_setup)
        calibration.raw_layer.changed.connect(self._show_chosen_setup)
        calibration.finished.connect(lambda _: self.steps["reconstruction"].light_field_ready())
        setup.threads.changed.connect(self._use_threads)
        self._show_chosen_setup()

    def _use_threads(self, value: int) -> None:
        """The Set-up tab's threads reach every step (0: the default, the CPUs not busy)."""
        from napari_vlfe.widgets._common import StepWidget

        self._threads = int(value) or None
        for step in self.steps.built().values():
            if isinstance(step, StepWidget):
                step.threads = self._threads

    def _show_chosen_setup(self, *_):
        layer = self.steps["calibration"].raw_layer.value
        meta = {} if layer is None else layer.metadata.get(META, {})
        self.steps["setup"].show_setup(meta.get("setup"), source_name(layer))

    def _use_setup(self, setup):
        """The Set-up tab's edits reach the steps: the chosen raw frame carries the new optics (its
        illumination side kept when the form has none)."""
        calibration = self.steps["calibration"]
        layer = calibration.raw_layer.value
        if layer is None:
            self.steps["setup"].report_applied(None)
            return None
        meta = dict(layer.metadata.get(META, {}))
        previous = meta.get("setup")
        if setup.illumination is None and previous is not None and previous.illumination is not None:
            from napari_vlfe.core.optics.sampling import OpticalSetup

            setup = OpticalSetup(setup.imaging, previous.illumination, setup.description)
        meta["setup"] = setup
        meta.setdefault("source", layer.name)
        meta.setdefault("kind", "raw light field")
        layer.metadata = {**layer.metadata, META: meta}
        calibration.show_optics()
        self.steps["setup"].report_applied(layer.name)
        return layer.name

    def show_step(self, key: str) -> QWidget:
        """Bring a step's tab to the front."""
        keys = [k for k, *_ in TABS]
        self.tabs.setCurrentIndex(keys.index(key))
        return self.steps[key]


#: what the steps' widgets import when built (the core's numerics, pandas for the mask's table,
#: Micro-Manager's packages for the loop): 1.2 s in a fresh process, imported by the warm-up's worker
STEP_IMPORTS = ("napari_vlfe.core.imaging.pipeline", "napari_vlfe.core.imaging.deconvolution",
                "napari_vlfe.core.imaging.refocus", "napari_vlfe.core.illumination.masks",
                "napari_vlfe.core.illumination.feasibility", "pandas", "pymmcore_plus", "useq")


def _pay_first_use(viewer, add: str, data, kwargs: dict) -> None:
    """napari's first-use costs of one layer kind, paid without touching the user's layer list.

    napari's own factories make the layer's controls and its canvas visual, which are then dropped
    before they are drawn (so no GL resources are made). Adding and removing a layer instead costs a
    full garbage collection at the removal (napari's, 0.2-0.4 s in a process holding napari and the
    numerics) and puts a layer in the user's list for a moment: that stays only as the way for a
    napari without those (private) factories."""
    from napari.layers import Image, Labels, Points

    from napari_vlfe.widgets._common import _let_the_window_breathe

    layer = {"add_image": Image, "add_labels": Labels, "add_points": Points}[add](data, **kwargs)
    try:
        from napari._qt.layer_controls.qt_layer_controls_container import create_qt_layer_controls
        from napari._vispy.utils.qt_font import FontInfo
        from napari._vispy.utils.visual import create_vispy_layer

        # the visual is never drawn, so a font of its own does (the canvas's is not a plugin's to reach)
        font_info = FontInfo()
    except (ImportError, AttributeError, TypeError):
        font_info = None
    if font_info is not None:
        controls = visual = None
        try:
            controls = create_qt_layer_controls(layer)
            visual = create_vispy_layer(layer, font_info=font_info)
            return
        except (TypeError, KeyError, AttributeError):  # another napari's signatures: the long way
            pass
        finally:
            if controls is not None:
                controls.close()
                controls.deleteLater()
            if visual is not None:
                visual.close()
    viewer.add_layer(layer)
    _let_the_window_breathe()  # drawn: its shaders compiled
    viewer.layers.remove(layer)


def _warm_up_models() -> None:
    """The steps' imports (:data:`STEP_IMPORTS`), and layer models of the kinds the steps add, made
    and dropped in a worker thread: their first use imports pandas (features), scikit-image's colour
    module (label colours) and scipy.linalg, and compiles napari's numba kernels that turn labels
    into textures: 1-1.5 s that would otherwise stall the window when the first layer is added
    (pint's unit registry is built before, on the GUI thread: see :meth:`Workspace._start_warm_up`).
    Models hold no Qt objects, so a worker may make them."""
    import importlib

    import numpy as np
    from napari.layers import Image, Labels, Points

    from napari_vlfe._layers import CLASS_COLOURS

    for name in STEP_IMPORTS:
        try:
            importlib.import_module(name)
        except ImportError:  # an optional extra not installed: its step says so when used
            pass
    # the synthetic sample napari's sample menu would otherwise make on the GUI thread
    from napari_vlfe._sample_data import _microsphere_frames

    _microsphere_frames()
    Image(np.zeros((2, 2, 2), np.float32), units="um")
    objects = Labels(np.arange(8, dtype=np.int32).reshape(2, 2, 2), units="um",
                     features={"index": [0], "class": ["O"]})
    classes = Labels(np.ones((2, 2, 2), np.uint8), units="um", colormap=dict(CLASS_COLOURS))
    for layer in (objects, classes):
        try:  # napari's own step from labels to a texture (private: a napari without it is no error)
            layer.colormap._data_to_texture(np.asarray(layer.data))
        except (AttributeError, TypeError):
            pass
    Points(np.zeros((1, 2)), units="um")


def _narrow(container) -> None:
    """Fit a step's form to the dock's width: labels wrap within :data:`LABEL_MAX_PX` (magicgui gives
    every label the widest one's width, which pushed the fields out of sight), status lines wrap, a
    path field keeps room for a file name (its chooser a narrow button), a combo box elides."""
    from magicgui.widgets import ComboBox, FileEdit, Label
    from qtpy.QtWidgets import QSizePolicy

    _cap_labels(container)
    for widget in container:
        if isinstance(widget, Label):
            # a status line wraps at the column's width instead of widening the tab past it
            widget.native.setSizePolicy(QSizePolicy.Policy.Ignored, QSizePolicy.Policy.Preferred)
            widget.native.setMinimumWidth(1)
        elif isinstance(widget, FileEdit):
            # the text shows its tail (the file's name), not its start: a path's end is what tells
            # two files apart ("ession" was all a 40 px field showed)
            widget.line_edit.native.setMinimumWidth(PATH_FIELD_MIN_PX)
            button = widget.choose_btn.native
            button.setToolTip(f"Choose: {button.text()}")
            button.setText("…")
            button.setFixedWidth(button.fontMetrics().horizontalAdvance("…") + 16)
            _show_the_tail(widget)
        elif isinstance(widget, ComboBox):
            from qtpy.QtWidgets import QComboBox

            widget.native.setSizeAdjustPolicy(QComboBox.SizeAdjustPolicy.AdjustToMinimumContentsLengthWithIcon)
            widget.native.setMinimumContentsLength(8)


def _cap_labels(container) -> None:
    """Every label of the form as wide as the widest, up to :data:`LABEL_MAX_PX`; longer ones wrap
    onto a second line (magicgui widens every label to the widest, uncapped)."""
    labelled = [w._labeled_widget() for w in container]
    labelled = [w for w in labelled if w is not None]
    if not labelled:
        return
    widest = max(w._label_widget.native.sizeHint().width() for w in labelled)
    width = min(widest, LABEL_MAX_PX)
    for w in labelled:
        label = w._label_widget.native
        label.setWordWrap(True)
        w.label_width = width
        label.setMaximumWidth(width)


def _show_the_tail(edit) -> None:
    """Scroll a path field to its end whenever its text changes (a line edit shows its start)."""
    line = edit.line_edit.native

    def to_end(*_):
        if not line.hasFocus():
            line.setCursorPosition(len(line.text()))

    line.textChanged.connect(to_end)
    to_end()


WORKSPACE_NAME = "Workspace"


def open_workspace(viewer, key: str | None = None) -> Workspace:
    """Open (or find) the one workspace dock of a viewer, with the given step's tab in front."""
    _, workspace = viewer.window.add_plugin_dock_widget("napari-vlfe", WORKSPACE_NAME)
    if key is not None:
        workspace.show_step(key)
    return workspace


def open_annotation(viewer: napari.viewer.Viewer) -> None:
    """Layers > Segment: the workspace at step 3."""
    open_workspace(viewer, "annotation")


def open_reconstruction(viewer: napari.viewer.Viewer) -> None:
    """Layers > Filter: the workspace at step 2."""
    open_workspace(viewer, "reconstruction")
