"""napari-LF .lfc calibrations and raw/dark/white frames: fields validated by name and shape; a dark
frame brighter than the raw or the white is a warning with the fraction of pixels."""

import warnings

import h5py
import numpy as np
import pytest

from napari_vlfe.core.imaging.raw_io import correct_raw, read_lfc, read_raw_image


def _lfc(path, **changes):
    geometry = {"ns": 28, "nt": 28, "nu": 15, "nv": 15} | changes.pop("geometry", {})
    optics = {"objective_magnification": 60.0, "objective_na": 1.2, "medium_index": 1.35, "ulens_pitch": 100.0,
              "ulens_focal_length": 2500.0, "pixel_size": 6.5, "center_wavelength": 593.0,
              "tubelens_focal_length": 200.0} | changes.pop("optics", {})
    with h5py.File(path, "w") as h5:
        g = h5.create_group("geometry")
        for k, v in geometry.items():
            if v is not None:
                g.attrs[k] = v
        g.create_dataset("reverseCoefficients", data=changes.pop("reverse", np.array([[10.0, 15.4, 0.0],
                                                                                     [12.0, 0.0, 15.4]])))
        o = h5.create_group("optics")
        for k, v in optics.items():
            if v is not None:
                o.attrs[k] = v
        if "dark" in changes:
            h5.create_dataset("radiometry/dark_frame", data=changes.pop("dark"))
    return path


def test_a_good_lfc_reads(tmp_path):
    calibration = read_lfc(_lfc(tmp_path / "c.lfc"))
    assert (calibration.n_s, calibration.n_t) == (28, 28) and calibration.pitch_x_px == pytest.approx(15.4)


@pytest.mark.parametrize("changes, match", [
    ({"geometry": {"ns": "abc"}}, "/geometry attribute ns must be a whole number"),
    ({"geometry": {"ns": -5}}, "/geometry attribute ns must be a whole number >= 1, got -5"),
    ({"geometry": {"nt": 2.5}}, "/geometry attribute nt must be a whole number"),
    ({"geometry": {"nu": None}}, "/geometry attribute nu: missing"),
    ({"optics": {"pixel_size": "big"}}, "/optics attribute pixel_size must be a number"),
    ({"optics": {"objective_na": -1.0}}, "/optics attribute objective_na must be a positive"),
    ({"optics": {"tubelens_focal_length": 0.0}}, "/optics attribute tubelens_focal_length must be a positive"),
    ({"optics": {"center_wavelength": np.nan}}, "center_wavelength must be a positive finite"),
    ({"optics": {"objective_na": 1.6}}, "numerical_aperture must be smaller"),
    ({"reverse": np.arange(3.0)}, "reverseCoefficients must be a \\(2, >= 3\\) array"),
    ({"reverse": np.full((2, 3), np.inf)}, "reverseCoefficients contains NaN or inf"),
    ({"dark": np.arange(10)}, "/radiometry/dark_frame must be a 2D image"),
])
def test_bad_lfc_fields(tmp_path, changes, match):
    with pytest.raises(ValueError, match=match) as info:
        read_lfc(_lfc(tmp_path / "c.lfc", **changes))
    assert "c.lfc" in str(info.value)


def test_not_an_lfc(tmp_path):
    (tmp_path / "c.lfc").write_bytes(b"not hdf5 at all")
    with pytest.raises(ValueError, match="not a readable HDF5"):
        read_lfc(tmp_path / "c.lfc")
    with h5py.File(tmp_path / "e.lfc", "w"):
        pass
    with pytest.raises(ValueError, match="/geometry: missing group"):
        read_lfc(tmp_path / "e.lfc")
    with pytest.raises(FileNotFoundError):
        read_lfc(tmp_path / "none.lfc")


def test_dark_brighter_than_raw_is_a_warning_with_the_fraction():
    raw = np.full((20, 20), 100, np.uint16)
    dark = np.full((20, 20), 200, np.uint16)
    with pytest.warns(UserWarning, match="brighter than the raw frame on 100.0 % of the pixels"):
        out = correct_raw(raw, dark)
    assert not out.any()  # clipped at 0, never wrapped


def test_dark_as_bright_as_white_is_a_warning():
    raw = np.full((20, 20), 300, np.uint16)
    with pytest.warns(UserWarning, match="at least as bright as the white frame on 100.0 %"):
        with pytest.raises(ValueError, match="white frame is dark everywhere"):
            correct_raw(raw, np.full((20, 20), 200, np.uint16), np.full((20, 20), 150, np.uint16))


def test_a_sound_dark_frame_gives_no_warning():
    raw = np.full((20, 20), 300, np.uint16)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        correct_raw(raw, np.full((20, 20), 100, np.uint16), np.full((20, 20), 4000, np.uint16))


@pytest.mark.parametrize("frame, match", [
    (np.zeros((3, 4, 5)), "2D frame"), (np.full((4, 4), np.nan), "NaN or inf"),
])
def test_bad_raw_frames(frame, match):
    with pytest.raises(ValueError, match=match):
        correct_raw(frame)


def test_bad_calibration_frame_shapes():
    with pytest.raises(ValueError, match="dark"):
        correct_raw(np.zeros((4, 4)), dark=np.zeros((5, 5)))
    with pytest.raises(ValueError, match="white"):
        correct_raw(np.zeros((4, 4)), white=np.zeros((4, 5)))


def test_unreadable_raw_files(tmp_path):
    (tmp_path / "raw.tif").write_bytes(b"II*\x00garbage")
    with pytest.raises(ValueError, match="raw.tif"):
        read_raw_image(tmp_path / "raw.tif")
    with pytest.raises(FileNotFoundError):
        read_raw_image(tmp_path / "none.tif")
