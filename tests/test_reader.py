import numpy as np
import pytest
import tifffile

from napari_vlfe._reader import get_reader


def test_reads_guv_with_scale_units_and_calibration_frames(guv_dir):
    reader = get_reader(str(guv_dir / "Lightfield_GUVExperim1.tif"))
    assert reader is not None
    [(data, kwargs, kind)] = reader(str(guv_dir / "Lightfield_GUVExperim1.tif"))
    assert kind == "image" and data.shape == (436, 436)
    assert kwargs["scale"] == pytest.approx((6.5 / 60, 6.5 / 60))
    assert kwargs["units"] == ("um", "um")
    meta = kwargs["metadata"]["napari_vlfe"]
    assert meta["white"].shape == (436, 436) and meta["dark"].shape == (436, 436)


def test_declines_files_without_metadata_and_calibration_frames(tmp_path, guv_dir):
    tifffile.imwrite(tmp_path / "plain.tif", np.zeros((8, 8), np.uint16))
    assert get_reader(str(tmp_path / "plain.tif")) is None
    assert get_reader(str(guv_dir / "DarkFrame_GUVExperim1.tif")) is None
    assert get_reader(str(guv_dir / "setup.json")) is None


def test_contradictory_metadata(tmp_path, guv_dir):
    import shutil

    shutil.copy(guv_dir / "setup.json", tmp_path / "setup.json")
    tifffile.imwrite(tmp_path / "lf.tif", np.zeros((100, 120), np.uint16))
    reader = get_reader(str(tmp_path / "lf.tif"))
    with pytest.raises(ValueError, match="contradictory metadata"):
        reader(str(tmp_path / "lf.tif"))


def test_napari_opens_it_through_the_plugin(make_napari_viewer, guv_dir):
    viewer = make_napari_viewer()
    layers = viewer.open(str(guv_dir / "Lightfield_GUVExperim1.tif"), plugin="napari-vlfe")
    assert layers[0].data.shape == (436, 436)
    assert tuple(layers[0].scale) == pytest.approx((6.5 / 60, 6.5 / 60))
