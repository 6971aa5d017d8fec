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
    # the metadata beside raw frames opens those frames (napari offers it to napari-vlfe alone)
    [(data, kwargs, _)] = get_reader(str(guv_dir / "setup.json"))(str(guv_dir / "setup.json"))
    assert kwargs["name"] == "Lightfield_GUVExperim1" and data.shape == (436, 436)
    (tmp_path / "alone").mkdir()
    (tmp_path / "alone" / "setup.json").write_text("{}")
    assert get_reader(str(tmp_path / "alone" / "setup.json")) is None  # no frame beside it


def test_contradictory_metadata(tmp_path, guv_dir):
    import shutil

    shutil.copy(guv_dir / "setup.json", tmp_path / "setup.json")
    tifffile.imwrite(tmp_path / "lf.tif", np.zeros((100, 120), np.uint16))
    reader = get_reader(str(tmp_path / "lf.tif"))
    with pytest.raises(ValueError, match="contradictory metadata"):
        reader(str(tmp_path / "lf.tif"))


@pytest.mark.gui
def test_napari_opens_it_through_the_plugin(make_napari_viewer, guv_dir):
    viewer = make_napari_viewer()
    layers = viewer.open(str(guv_dir / "metadata.txt"), plugin="napari-vlfe")
    assert layers[0].data.shape == (436, 436)
    assert tuple(layers[0].scale) == pytest.approx((6.5 / 60, 6.5 / 60))


def _series_store(tmp_path):
    import dask.array as da

    from napari_vlfe.core.io.ome_zarr import write_ome_zarr

    series = da.random.default_rng(0).random((3, 4, 160, 140), chunks=(1, 4, 160, 140)).astype(np.float32)
    return write_ome_zarr(tmp_path / "z.ome.zarr", series, (1.0, 0.5, 0.5), time_interval_s=0.2,
                          attributes={"mode": "fast", "origin_um": [-1.5, -39.75, -34.75]})


def test_reads_its_own_ome_zarr_lazily_and_declines_others(tmp_path):
    import dask.array as da
    import zarr
    from ome_zarr.writer import write_image

    store = _series_store(tmp_path)
    reader = get_reader(str(store))
    [(data, kwargs, kind)] = reader(str(store))
    assert kind == "image" and kwargs["multiscale"] and isinstance(data[0], da.Array)
    assert [d.shape for d in data] == [(3, 4, 160, 140), (3, 4, 80, 70)]
    assert kwargs["scale"] == pytest.approx((0.2, 1.0, 0.5, 0.5))
    assert kwargs["units"] == ("second", "micrometer", "micrometer", "micrometer")
    assert kwargs["axis_labels"] == ("t", "z", "y", "x")
    assert kwargs["translate"] == pytest.approx((0.0, -1.5, -39.75, -34.75))
    # an OME-Zarr image some other tool wrote is left to its own reader
    foreign = zarr.open_group(str(tmp_path / "other.ome.zarr"), mode="w")
    write_image(np.zeros((4, 32, 32), np.uint8), foreign, axes="zyx", scale_factors=())
    assert get_reader(str(tmp_path / "other.ome.zarr")) is None


@pytest.mark.gui
def test_napari_opens_a_series_without_loading_it(make_napari_viewer, tmp_path):
    store = _series_store(tmp_path)
    viewer = make_napari_viewer()
    [layer] = viewer.open(str(store), plugin="napari-vlfe")
    assert layer.multiscale and type(layer.data[0]).__name__ == "Array"  # dask, not numpy
    assert tuple(layer.scale) == pytest.approx((0.2, 1.0, 0.5, 0.5))
    assert [str(u) for u in layer.units] == ["second", "micrometer", "micrometer", "micrometer"]
    viewer.dims.set_point(0, 0.4)  # scroll to the third frame: shown from the store
    assert viewer.dims.point[0] == pytest.approx(0.4)
