import json

import pytest

from napari_vlfe.core.optics.setup_io import SetupError, load_setup, save_setup, setup_to_dict


def test_guv_setup_loads_and_matches_metadata(guv_dir):
    setup = load_setup(guv_dir / "setup.json")
    lf = load_setup(guv_dir / "metadata.txt", device_shape_px=(436, 436))
    assert setup.imaging.objective == lf.imaging.objective
    assert setup.imaging.microlens_array == lf.imaging.microlens_array
    assert setup.imaging.device == lf.imaging.device
    assert setup.imaging.wavelength_nm == lf.imaging.wavelength_nm == 593
    assert setup.illumination.device.kind == "dmd"


def test_round_trip(tmp_path, guv_dir):
    setup = load_setup(guv_dir / "setup.json")
    path = save_setup(setup, tmp_path / "copy.json")
    again = load_setup(path)
    assert again.imaging == setup.imaging
    assert again.illumination == setup.illumination
    assert not list(tmp_path.glob(".copy-*")), "temporary file left behind"


def test_units_are_converted(tmp_path, guv_dir):
    data = setup_to_dict(load_setup(guv_dir / "setup.json"))
    data["imaging"]["microlens_array"]["pitch"] = "0.1 mm"
    data["imaging"]["wavelength"] = {"value": 0.593, "unit": "um"}
    (tmp_path / "s.json").write_text(json.dumps(data))
    setup = load_setup(tmp_path / "s.json")
    assert setup.imaging.microlens_array.pitch_um == pytest.approx(100)
    assert setup.imaging.wavelength_nm == pytest.approx(593)


def _write(tmp_path, data):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    return path


def test_every_problem_is_reported_by_name(tmp_path, guv_dir):
    data = setup_to_dict(load_setup(guv_dir / "setup.json"))
    del data["imaging"]["objective"]["numerical_aperture"]
    data["imaging"]["microlens_array"]["pitch"] = {"value": 100, "unit": "furlong"}
    data["imaging"]["device"]["pixel_pitch"] = {"value": -6.5, "unit": "um"}
    del data["illumination"]["wavelength"]
    with pytest.raises(SetupError) as info:
        load_setup(_write(tmp_path, data))
    text = str(info.value)
    assert "imaging.objective.numerical_aperture: missing" in text
    assert "imaging.microlens_array.pitch: unknown unit 'furlong'" in text
    assert "imaging.device" in text and "pixel_pitch_um" in text
    assert "illumination.wavelength: missing" in text
    assert len(info.value.problems) == 4


def test_na_not_below_n_is_rejected(tmp_path, guv_dir):
    data = setup_to_dict(load_setup(guv_dir / "setup.json"))
    data["imaging"]["objective"]["immersion_index"] = 1.0
    with pytest.raises(ValueError, match="numerical_aperture must be smaller than"):
        load_setup(_write(tmp_path, data))


def test_device_smaller_than_a_lenslet_is_rejected(tmp_path, guv_dir):
    data = setup_to_dict(load_setup(guv_dir / "setup.json"))
    data["illumination"]["device"]["width_px"] = 10
    with pytest.raises(ValueError, match="illumination.*smaller than one lenslet"):
        load_setup(_write(tmp_path, data))


def test_bare_number_without_unit_is_rejected(tmp_path, guv_dir):
    data = setup_to_dict(load_setup(guv_dir / "setup.json"))
    data["imaging"]["microlens_array"]["pitch"] = 100
    with pytest.raises(SetupError, match="imaging.microlens_array.pitch: expected a length with a unit"):
        load_setup(_write(tmp_path, data))


def test_not_json_and_missing_file(tmp_path):
    (tmp_path / "x.json").write_text("{not json")
    with pytest.raises(SetupError, match="not valid JSON"):
        load_setup(tmp_path / "x.json")
    with pytest.raises(FileNotFoundError):
        load_setup(tmp_path / "nothing.json")


def test_napari_lf_metadata_missing_fields(tmp_path, guv_dir):
    data = json.loads((guv_dir / "metadata.txt").read_text())
    del data["calibrate"]["objective_na"]
    del data["calibrate"]["ulens_pitch"]
    path = tmp_path / "metadata.txt"
    path.write_text(json.dumps(data))
    with pytest.raises(SetupError) as info:
        load_setup(path)
    assert "calibrate.objective_na: missing" in str(info.value)
    assert "calibrate.ulens_pitch: missing" in str(info.value)
