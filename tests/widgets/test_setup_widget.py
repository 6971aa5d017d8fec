import pytest

from napari_vlfe.widgets._setup_widget import OpticalSetupWidget

pytestmark = pytest.mark.gui


def test_widget_docks_and_loads_guv(make_napari_viewer, guv_dir):
    viewer = make_napari_viewer()
    widget = OpticalSetupWidget(viewer)
    viewer.window.add_dock_widget(widget, name="Optical set-up")
    widget.path.value = guv_dir / "setup.json"
    widget.load()
    assert widget.pitch_um.value == 100
    assert "focusable range" in widget.table.value


def test_widget_reports_bad_form_without_raising(make_napari_viewer):
    viewer = make_napari_viewer()
    widget = OpticalSetupWidget(viewer)
    widget.immersion_index.value = 1.0
    widget.numerical_aperture.value = 1.2
    widget.update_sampling()
    assert "numerical_aperture" in widget.status.value


def test_plugin_widget_docks_through_napari(make_napari_viewer):
    from napari_vlfe.widgets._workspace import Workspace

    viewer = make_napari_viewer()
    dock, widget = viewer.window.add_plugin_dock_widget("napari-vlfe", "Workspace")
    assert isinstance(widget, Workspace) and isinstance(widget.steps["setup"], OpticalSetupWidget)


def test_load_with_an_empty_field_says_what_is_missing(make_napari_viewer, tmp_path):
    """An empty file field is the current folder to magicgui; Load said '[Errno 21] Is a directory'."""
    viewer = make_napari_viewer()
    widget = OpticalSetupWidget(viewer)
    before = widget.pitch_um.value
    widget.load()
    assert "choose a set-up file first" in widget.status.value and "Errno" not in widget.status.value
    widget.path.value = tmp_path
    widget.load()
    assert "choose a set-up file first" in widget.status.value
    assert widget.pitch_um.value == before


def test_save_with_an_empty_field_names_the_field(make_napari_viewer, tmp_path, monkeypatch):
    """Save with its field empty wrote to the working folder's name ('[Errno 21] Is a directory')."""
    monkeypatch.chdir(tmp_path)
    viewer = make_napari_viewer()
    widget = OpticalSetupWidget(viewer)
    widget.save_path.value = ""
    widget.save()
    assert widget.status.value.startswith("save to: ") and "Errno" not in widget.status.value
    assert list(tmp_path.iterdir()) == []
    widget.save_path.value = tmp_path / "mine.json"
    widget.save()
    assert (tmp_path / "mine.json").is_file() and "saved" in widget.status.value
