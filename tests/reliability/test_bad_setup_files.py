"""Set-up files (napari-vlfe JSON and napari-LF metadata.txt): every bad field is a SetupError naming it."""

import json

import pytest

from napari_vlfe.core.optics.setup_io import SetupError, load_setup

from .conftest import DELETE, edited

CASES = [
    ("imaging.objective.magnification", 0, "imaging.objective.*magnification"),
    ("imaging.objective.magnification", -60, "magnification"),
    ("imaging.objective.magnification", "sixty", "imaging.objective.magnification: expected a number"),
    ("imaging.objective.magnification", True, "imaging.objective.magnification: expected a number"),
    ("imaging.objective.numerical_aperture", 1.5, "numerical_aperture must be smaller"),
    ("imaging.objective.numerical_aperture", DELETE, "imaging.objective.numerical_aperture: missing"),
    ("imaging.objective.immersion_index", 0.5, "immersion_index must be >= 1"),
    ("imaging.objective.tube_lens_focal_length", {"value": 0, "unit": "mm"}, "tube_lens_focal_length"),
    ("imaging.objective.tube_lens_focal_length", {"value": -200, "unit": "mm"}, "tube_lens_focal_length"),
    ("imaging.objective.tube_lens_focal_length", "200", "imaging.objective.tube_lens_focal_length: expected"),
    ("imaging.objective.magnifcation", 60, r"magnifcation: unknown key \(did you mean 'magnification'\?\)"),
    ("imaging.microlens_array.pitch", {"value": 100, "unit": "furlong"}, "unknown unit 'furlong'"),
    ("imaging.microlens_array.pitch", 100, r"imaging.microlens_array.pitch: expected a length with a unit"),
    ("imaging.microlens_array.pitch", {"value": 100}, "imaging.microlens_array.pitch: expected"),
    ("imaging.microlens_array.pitch", "100um um", "imaging.microlens_array.pitch"),
    ("imaging.microlens_array.focal_length", DELETE, "focal_length: missing"),
    ("imaging.microlens_array.pich", {"value": 1, "unit": "um"}, "did you mean 'pitch'"),
    ("imaging.device.width_px", 436.5, "width_px: expected a whole number"),
    ("imaging.device.width_px", 1e400, "width_px: expected a whole number"),
    ("imaging.device.width_px", 0, "width_px"),
    ("imaging.device.height_px", "436", "height_px: expected a whole number"),
    ("imaging.device.kind", "scanner", "kind must be 'camera' or 'dmd'"),
    ("imaging.device.pixel_pitch", {"value": 1e400, "unit": "um"}, "expected a finite number"),
    ("imaging.device.pixel_pitch", {"value": 6.5, "unit": "um", "extra": 1}, "imaging.device.pixel_pitch"),
    ("imaging.device.pixle_pitch", {"value": 6.5, "unit": "um"}, "did you mean 'pixel_pitch'"),
    ("imaging.wavelength", {"value": 0.593, "unit": "nm"}, "wavelength_nm must be between 100 and 20000"),
    ("imaging.wavelength", {"value": 593, "unit": "m"}, "wavelength_nm must be between"),
    ("imaging.wavelength", DELETE, "imaging.wavelength: missing"),
    ("imaging.objective", "60x", "imaging.objective: expected an object"),
    ("imaging", DELETE, "imaging: missing section"),
    ("illumination.device", [1, 2], "illumination.device: expected an object"),
    ("illumination.device.width_px", -1024, "width_px"),
    ("version", 2, "version: expected 1"),
    ("format", "napari-lf/setup", "format: expected"),
    ("description", 42, "description: expected text"),
    ("imageing", {}, r"imageing: unknown key \(did you mean 'imaging'\?\)"),
]


@pytest.mark.parametrize("path, value, match", CASES, ids=[f"{c[0]}={c[1]!r}"[:60] for c in CASES])
def test_bad_setup_field_is_named(tmp_path, setup_dict, path, value, match):
    source = tmp_path / "setup.json"
    source.write_text(json.dumps(edited(setup_dict, path, value)))
    with pytest.raises(SetupError, match=match) as info:
        load_setup(source)
    assert str(source) in str(info.value)


@pytest.mark.parametrize("text, match", [
    ("", "not valid JSON"), ("{", "not valid JSON"), ("[1, 2]", "top level: expected a JSON object"),
    ('{"format": "napari-vlfe/setup", "imaging": NaN}', "imaging: expected an object"),
    ("\ufeff{}", "not valid JSON"),
])
def test_unreadable_setup_files(tmp_path, text, match):
    source = tmp_path / "setup.json"
    source.write_text(text, encoding="utf-8")
    with pytest.raises(SetupError, match=match):
        load_setup(source)


def test_binary_and_missing_setup_files(tmp_path):
    (tmp_path / "bin.json").write_bytes(b"\xff\xfe\xfa")
    with pytest.raises(SetupError, match="not UTF-8"):
        load_setup(tmp_path / "bin.json")
    with pytest.raises(FileNotFoundError, match="not found"):
        load_setup(tmp_path / "none.json")


METADATA = {"calibrate": {"ulens_pitch": 100, "pixel_size": 6.5, "ulens_focal_length": 2500,
                          "objective_magnification": 60, "objective_na": 1.2, "medium_index": 1.35,
                          "center_wavelength": 593, "tubelens_focal_length": 200}}


@pytest.mark.parametrize("key, value, match", [
    ("tubelens_focal_length", 0, "tube_lens_focal_length"),
    ("tubelens_focal_length", -5, "tube_lens_focal_length"),
    ("ulens_pitch", "100", "calibrate.ulens_pitch"),
    ("objective_na", 2.0, "numerical_aperture must be smaller"),
    ("pixel_size", DELETE, "calibrate.pixel_size: missing"),
    ("center_wavelength", 0.593, "wavelength_nm must be between"),
    ("medium_index", None, "calibrate.medium_index: missing"),
])
def test_bad_napari_lf_metadata(tmp_path, key, value, match):
    source = tmp_path / "metadata.txt"
    source.write_text(json.dumps(edited(METADATA, f"calibrate.{key}", value)))
    with pytest.raises(SetupError, match=match):
        load_setup(source)
