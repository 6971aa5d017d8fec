"""OME-Zarr stores read back with the ome-zarr package's own reader and with zarr directly."""

import dask.array as da
import numpy as np
import pytest

from napari_vlfe.core.io.ome_zarr import is_ome_zarr, read_ome_zarr, write_ome_zarr


def test_series_metadata_as_the_ngff_reader_sees_it(tmp_path):
    import zarr
    from ome_zarr.io import parse_url
    from ome_zarr.reader import Multiscales, Reader

    rng = np.random.default_rng(0)
    series = rng.random((3, 4, 256, 200)).astype(np.float32)
    store = write_ome_zarr(tmp_path / "s.ome.zarr", da.from_array(series, chunks=(1, 4, 256, 200)), (2.0, 0.5, 0.25),
                           time_interval_s=0.05, attributes={"mode": "wave"})
    node = [n for n in Reader(parse_url(str(store)))() if n.load(Multiscales)][0]
    axes = node.metadata["axes"]
    assert [a["name"] for a in axes] == ["t", "z", "y", "x"]
    assert [a["type"] for a in axes] == ["time", "space", "space", "space"]
    assert [a["unit"] for a in axes] == ["second", "micrometer", "micrometer", "micrometer"]
    scales = [t[0]["scale"] for t in node.metadata["coordinateTransformations"]]
    assert scales[0] == pytest.approx([0.05, 2.0, 0.5, 0.25])
    # each level halves y and x, never z or t, and stops before a side falls under 64 px
    assert [tuple(level.shape) for level in node.data] == [(3, 4, 256, 200), (3, 4, 128, 100)]
    assert scales[1] == pytest.approx([0.05, 2.0, 1.0, 0.5])
    np.testing.assert_array_equal(np.asarray(node.data[0]), series)
    # chunks: one frame's volume
    assert zarr.open_group(str(store), mode="r")["s0"].chunks == (1, 4, 256, 200)
    ours = read_ome_zarr(store)
    assert ours.axes == ("t", "z", "y", "x") and ours.attributes == {"mode": "wave"}
    assert isinstance(ours.data, da.Array) and is_ome_zarr(store)


def test_volume_without_time_and_refusals(tmp_path):
    volume = np.ones((5, 20, 30), np.float32)
    store = write_ome_zarr(tmp_path / "v.ome.zarr", volume, (1.0, 0.4, 0.4))
    read = read_ome_zarr(store)
    assert read.axes == ("z", "y", "x") and read.scale == pytest.approx((1.0, 0.4, 0.4))
    assert len(read.levels) == 1  # 20 px: no smaller level is worth having
    with pytest.raises(FileExistsError):
        write_ome_zarr(store, volume, (1.0, 0.4, 0.4))
    write_ome_zarr(store, 2 * volume, (1.0, 0.4, 0.4), overwrite=True)
    assert float(read_ome_zarr(store).data.max()) == 2.0
    with pytest.raises(ValueError, match="spacing_um"):
        write_ome_zarr(tmp_path / "x.ome.zarr", volume, (1.0, 0.0, 0.4))
    with pytest.raises(ValueError, match="shape"):
        write_ome_zarr(tmp_path / "x.ome.zarr", np.ones((4, 4)), (1.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="OME-Zarr"):
        read_ome_zarr(tmp_path)


def test_a_failed_write_leaves_no_store(tmp_path):
    def fail(block):
        raise RuntimeError("disk full")

    broken = da.ones((2, 3, 16, 16), chunks=(1, 3, 16, 16), dtype=np.float32).map_blocks(fail, dtype=np.float32)
    with pytest.raises(RuntimeError, match="disk full"):
        write_ome_zarr(tmp_path / "broken.ome.zarr", broken, (1.0, 1.0, 1.0))
    assert list(tmp_path.iterdir()) == []


def test_lost_chunks_and_edited_shapes_are_refused_never_read_as_zeros(tmp_path):
    """zarr reads a chunk that is not there as its fill value (0): a frame whose chunk file was
    lost, or frames beyond the written ones after an edit of the shape in zarr.json, came back as
    zeros. An all-zero frame that zarr itself did not write (empty chunk) still reads as data."""
    import json
    import shutil

    import pytest

    from napari_vlfe.core.io.ome_zarr import read_ome_zarr, write_ome_zarr

    series = np.stack([np.full((2, 70, 70), k + 1, np.float32) for k in range(3)])
    series[1] = 0.0  # an all-zero frame: zarr leaves its chunk out
    store = write_ome_zarr(tmp_path / "s.ome.zarr", series, (1.0, 2.0, 2.0), time_interval_s=0.5)
    assert np.array_equal(np.asarray(read_ome_zarr(store).data), series)
    assert "written" not in read_ome_zarr(store).attributes  # the record is the reader's, not the user's

    lost = tmp_path / "lost.ome.zarr"
    shutil.copytree(store, lost)
    shutil.rmtree(lost / "s0" / "c" / "2")  # the last frame's chunk file gone
    with pytest.raises(ValueError, match=r"chunk 2/0/0/0 of level 's0' \(frame 2\) is missing"):
        read_ome_zarr(lost)

    edited = tmp_path / "edited.ome.zarr"
    shutil.copytree(store, edited)
    meta = json.loads((edited / "s0" / "zarr.json").read_text())
    meta["shape"][0] = 5
    (edited / "s0" / "zarr.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"has shape \[5, 2, 70, 70\], but \[3, 2, 70, 70\] was written"):
        read_ome_zarr(edited)
