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


def test_a_folder_it_cannot_open_goes_to_napari_by_default(make_napari_viewer, tmp_path):
    """npe2 offers every folder to every reader that takes folders (it matches no folder name), so
    napari asks which reader to use: napari-vlfe declines the folder (``None``), and napari's own
    dialog preselects another reader, whose OK opens it (napari's first button in display-name order:
    "Volumetric ..." had sorted before "napari builtins" and failed)."""
    from napari._qt.dialogs.qt_reader_dialog import QtReaderDialog, open_with_dialog_choices, prepare_remaining_readers

    folder = tmp_path / "plain tiffs"
    folder.mkdir()
    for index in range(2):
        tifffile.imwrite(folder / f"plane_{index}.tif", np.full((4, 5), index, np.uint16))
    viewer = make_napari_viewer()
    readers = prepare_remaining_readers([str(folder)], None, None)
    assert "napari-vlfe" in readers and len(readers) > 1
    assert get_reader(str(folder)) is None
    dialog = QtReaderDialog(pth=str(folder), readers=readers)
    choice = dialog._get_plugin_choice()  # the button napari checks first
    assert choice != readers["napari-vlfe"]
    open_with_dialog_choices(choice, False, str(folder), readers, [str(folder)], False, viewer.window._qt_viewer)
    assert [layer.data.shape for layer in viewer.layers] == [(2, 4, 5)]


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


def _placed_store(tmp_path):
    from napari_vlfe.core.io.ome_zarr import write_ome_zarr
    from napari_vlfe.core.labels import CLASS_RGBA

    origin = (-1.5, -39.75, -34.75)
    series = np.random.default_rng(0).random((2, 4, 160, 140)).astype(np.float32)
    labels = np.zeros(series.shape, np.uint8)
    labels[:, 1, 20:40, 30:50] = 1
    labels[:, 2, 60:80, 10:30] = 2
    store = write_ome_zarr(tmp_path / "z.ome.zarr", series, (1.0, 0.5, 0.5), time_interval_s=0.2, origin_um=origin,
                           labels={"classes": (labels, {1: CLASS_RGBA[1], 2: CLASS_RGBA[2], "names": {1: "E", 2: "N"}})})
    return store, origin, labels


def _world(scale, translation, index):
    return np.asarray(scale) * np.asarray(index) + np.asarray(translation)


@pytest.mark.gui
def test_ngff_readers_place_a_series_and_its_labels_where_the_plugin_does(make_napari_viewer, tmp_path):
    """The sample origin is the NGFF translation of every level (the spec's dataset transforms):
    ome-zarr-py's reader, applied as the spec says, puts every pyramid level and the E/N/O label
    image exactly where napari-vlfe's layer lies (before, the origin was private and any other
    reader placed the series 22.5 um away)."""
    from ome_zarr.io import parse_url
    from ome_zarr.reader import Label, Multiscales, Reader

    from napari_vlfe.core.io.ome_zarr import read_ome_zarr_labels
    from napari_vlfe.core.labels import CLASS_RGBA

    store, origin, labels = _placed_store(tmp_path)
    viewer = make_napari_viewer()
    [ours] = viewer.open(str(store), plugin="napari-vlfe")
    nodes = list(Reader(parse_url(str(store)))())
    image = next(n for n in nodes if n.load(Multiscales) is not None and n.load(Label) is None)
    label = next(n for n in nodes if n.load(Label) is not None)
    for node in (image, label):
        levels = node.metadata["coordinateTransformations"]
        level0 = dict((t["type"], t[t["type"]]) for t in levels[0])
        level1 = dict((t["type"], t[t["type"]]) for t in levels[1])
        for corner in [(0, 0, 0, 0), (1, 3, 159, 139)]:
            assert np.allclose(ours.data_to_world(corner), _world(level0["scale"], level0["translation"], corner))
        # level 1 (y, x halved): its voxel 0 is the mean of level 0's first 2 x 2, half a voxel further
        assert np.allclose(_world(level1["scale"], level1["translation"], (0, 0, 0, 0)),
                           _world(level0["scale"], level0["translation"], (0, 0, 0.5, 0.5)))
    assert np.allclose(ours.data_to_world((0, 0, 0, 0)), (0.0, *origin))
    data, metadata = read_ome_zarr_labels(store, "classes")
    assert np.array_equal(np.asarray(data), labels)
    assert {c["label-value"]: tuple(c["rgba"]) for c in metadata["colors"]} == {1: CLASS_RGBA[1], 2: CLASS_RGBA[2]}
    assert {p["label-value"]: p["class"] for p in metadata["properties"]} == {1: "E", 2: "N"}


@pytest.mark.gui
def test_napari_ome_zarr_reads_the_series_and_labels_in_their_units(make_napari_viewer, tmp_path):
    """napari-ome-zarr (the reader napari offers first where it is installed) opens the series and
    the label image with the plugin's scale and units and the classes' colours. Its 0.10 release
    reads only the first transform of a dataset (the scale), so it drops every NGFF translation,
    this store's and any other's: that part is napari-ome-zarr's, checked below as it stands."""
    pytest.importorskip("napari_ome_zarr")
    store, origin, labels = _placed_store(tmp_path)
    viewer = make_napari_viewer()
    [ours] = viewer.open(str(store), plugin="napari-vlfe")
    theirs = viewer.open(str(store), plugin="napari-ome-zarr")
    image = next(layer for layer in theirs if layer._type_string == "image")
    label_layer = next(layer for layer in theirs if layer._type_string == "labels")
    for layer in (image, label_layer):
        assert tuple(layer.scale) == pytest.approx(tuple(ours.scale))
        assert [str(u) for u in layer.units] == [str(u) for u in ours.units]
    assert np.array_equal(np.asarray(label_layer.data[0]), labels)
    assert np.allclose(label_layer.colormap.map(np.array([1]))[0], np.array((255, 48, 48, 255)) / 255)
    # napari-ome-zarr 0.10: the translation is not applied (its reader, not the store)
    assert np.allclose(image.data_to_world((0, 0, 0, 0)), 0.0)
