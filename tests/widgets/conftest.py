import pytest

#: how long a widget test waits for a step: a guard against a hang, not a speed target (a busy
#: machine makes a step slow, never wrong; speed is measured in benchmarks/)
PATIENCE_MS = 600_000


def _wait_for(qtbot, widget, timeout=PATIENCE_MS):
    """Wait until the widget's worker finished (returned, errored or was cancelled)."""
    worker = widget.worker
    assert worker is not None, "the widget started no worker"
    qtbot.waitUntil(lambda: not widget.cancel_button.enabled, timeout=timeout)
    return worker


@pytest.fixture
def wait_for():
    return _wait_for


@pytest.fixture
def viewer(make_napari_viewer):
    return make_napari_viewer()


@pytest.fixture
def microspheres(viewer):
    from napari_vlfe._sample_data import microsphere_ground_truth, microsphere_lightfield

    layers = []  # the raw frame, then its ground truth
    for data, kwargs, kind in microsphere_lightfield() + microsphere_ground_truth():
        layers.append(getattr(viewer, f"add_{kind}")(data, **kwargs))
    return layers
