"""Time series: one calibration, every frame into one OME-Zarr store, equal to frame-by-frame reconstruction."""

import numpy as np
import pytest

from napari_vlfe.core.imaging.calibration import calibrate_lenslet_grid
from napari_vlfe.core.imaging.pipeline import reconstruct
from napari_vlfe.core.imaging.series import open_frames, reconstruct_series
from napari_vlfe.core.io.ome_zarr import read_ome_zarr
from napari_vlfe.core.optics.setup_io import load_setup


@pytest.fixture(scope="module")
def guv_series(guv_dir, guv_frames):
    side = load_setup(guv_dir / "setup.json").imaging
    grid = calibrate_lenslet_grid(guv_frames["white"], side.lenslet_pitch_px, dark=guv_frames["dark"])
    raw = guv_frames["raw"]
    # a moving, dimming object: the frame shifted by one lenslet per frame, and scaled
    frames = np.stack([(np.roll(raw, 15 * k, axis=1) * (1 - 0.1 * k)).astype(raw.dtype) for k in range(4)])
    return side, grid, frames


def _frame_by_frame(side, grid, frames, guv_frames, **options):
    return np.stack([reconstruct(f, side, lenslet_grid=grid, white=guv_frames["white"], dark=guv_frames["dark"],
                                 **options).zstack.data for f in frames])


@pytest.mark.parametrize("mode", ["fast", "wave"])
def test_series_equals_frame_by_frame(tmp_path, guv_series, guv_frames, mode):
    import tifffile

    side, grid, frames = guv_series
    depths = np.arange(-2.0, 3.0)
    source = tmp_path / "series.tif"
    tifffile.imwrite(source, frames, photometric="minisblack")  # a multi-page TIFF, read page by page
    store, volume_grid = reconstruct_series(source, side, grid, tmp_path / "z.ome.zarr", white=guv_frames["white"],
                                            dark=guv_frames["dark"], depths_um=depths, mode=mode, n_iter=4,
                                            time_interval_s=0.1)
    written = read_ome_zarr(store)
    expected = _frame_by_frame(side, grid, frames, guv_frames, depths_um=depths, mode=mode, n_iter=4)
    assert written.data.shape == expected.shape == (4, *volume_grid.shape)
    np.testing.assert_allclose(np.asarray(written.data), expected, rtol=1e-6, atol=1e-6 * expected.max())
    assert written.scale == pytest.approx((0.1, *volume_grid.spacing_um))
    assert written.attributes["mode"] == mode and written.attributes["iterations"] == 4
    assert written.attributes["origin_um"] == pytest.approx([volume_grid.z_um[0], volume_grid.y_um[0],
                                                             volume_grid.x_um[0]])


def test_frames_from_a_folder_leave_out_its_white_and_dark(tmp_path, guv_series, guv_frames):
    import tifffile

    _, _, frames = guv_series
    for k, frame in enumerate(frames[:3]):
        tifffile.imwrite(tmp_path / f"frame_{k:02d}.tif", frame)
    tifffile.imwrite(tmp_path / "white.tif", guv_frames["white"])
    stack, names = open_frames(tmp_path, exclude=[tmp_path / "white.tif"])
    assert names == ["frame_00.tif", "frame_01.tif", "frame_02.tif"]
    assert stack.chunks[0] == (1, 1, 1)  # one task per frame, read when needed
    np.testing.assert_array_equal(np.asarray(stack[2]), frames[2])
    with pytest.raises(ValueError, match="no frames"):
        open_frames(tmp_path / "empty" if (tmp_path / "empty").mkdir() is None else None)


@pytest.mark.cluster
@pytest.mark.parametrize("mode", ["fast", "wave"])
def test_series_on_a_memory_limited_cluster(tmp_path, guv_series, guv_frames, mode):
    """Two worker processes with a memory limit, frames as tasks: the series finishes, no worker is
    lost, nothing large is embedded in the graph (dask warns from 10 MB; the wave model is 100s of
    MB and is built on the cluster), and the store equals frame-by-frame reconstruction."""
    import warnings

    import distributed

    side, grid, frames = guv_series
    series = np.concatenate([frames, frames[::-1]]) if mode == "fast" else frames  # 8 or 4 frames
    depths = np.arange(-2.0, 3.0)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, memory_limit="1.5GiB",
                                  dashboard_address=None) as cluster:
        with distributed.Client(cluster) as client:
            client.wait_for_workers(2)
            workers = set(client.scheduler_info()["workers"])
            with warnings.catch_warnings():
                warnings.filterwarnings("error", message=".*large graph.*")
                store, _ = reconstruct_series(series, side, grid, tmp_path / "c.ome.zarr", white=guv_frames["white"],
                                              dark=guv_frames["dark"], depths_um=depths, n_iter=3, mode=mode,
                                              client=client)
            assert set(client.scheduler_info()["workers"]) == workers  # none restarted
    expected = _frame_by_frame(side, grid, series, guv_frames, depths_um=depths, n_iter=3, mode=mode)
    # issue 14's criterion: within 1e-5 of the maximum (one-thread workers sum float32 FFTs and products
    # in another order than the two-thread test process)
    np.testing.assert_allclose(np.asarray(read_ome_zarr(store).data), expected, rtol=0, atol=1e-5 * expected.max())


def test_series_refusals(tmp_path, guv_series, guv_frames):
    side, grid, frames = guv_series
    with pytest.raises(ValueError, match="white"):
        reconstruct_series(frames, side, grid, tmp_path / "a.ome.zarr", white=None)
    with pytest.raises(ValueError, match="mode"):
        reconstruct_series(frames, side, grid, tmp_path / "a.ome.zarr", white=guv_frames["white"], mode="best")
    with pytest.raises(ValueError, match="white frame"):
        reconstruct_series(frames[:, :100], side, grid, tmp_path / "a.ome.zarr", white=guv_frames["white"])


def test_bad_frames_and_stores_are_named(tmp_path):
    from napari_vlfe.core.io.ome_zarr import read_ome_zarr

    with pytest.raises(ValueError, match=r"\(T, H, W\)"):
        open_frames(np.ones((4, 4)))
    with pytest.raises(FileNotFoundError, match="frames not found"):
        open_frames(tmp_path / "missing.tif")
    corrupt = tmp_path / "broken.ome.zarr"
    corrupt.mkdir()
    (corrupt / "zarr.json").write_text("{not json")
    with pytest.raises(ValueError, match="broken.ome.zarr"):
        read_ome_zarr(corrupt)


def _write_every_layout(folder, frames):
    """The multi-frame layouts tifffile writes, each with the frames it must give back in order."""
    import tifffile

    layouts = {}
    path = folder / "one_series.tif"
    tifffile.imwrite(path, frames, photometric="minisblack")  # one series of N pages
    layouts[path] = frames
    path = folder / "page_by_page.tif"
    with tifffile.TiffWriter(path) as writer:  # N series of one page (a camera loop writing frames)
        for frame in frames:
            writer.write(frame)
    layouts[path] = frames
    path = folder / "page_by_page.ome.tif"
    with tifffile.TiffWriter(path, ome=True) as writer:
        for frame in frames:
            writer.write(frame)
    layouts[path] = frames
    path = folder / "contiguous.tif"
    with tifffile.TiffWriter(path) as writer:
        for frame in frames:
            writer.write(frame, contiguous=True)
    layouts[path] = frames
    path = folder / "imagej_t.tif"
    tifffile.imwrite(path, frames, imagej=True, metadata={"axes": "TYX"})
    layouts[path] = frames
    path = folder / "imagej_tz.tif"  # a hyperstack: frames in page order (t, z)
    tifffile.imwrite(path, frames.reshape(2, 2, *frames.shape[1:]), imagej=True, metadata={"axes": "TZYX"})
    layouts[path] = frames
    return layouts


def test_every_multi_page_layout_is_read_as_its_frames(tmp_path):
    """Frames written page by page used to be read as one frame (tifffile.imread gives the first
    series alone): every layout gives its T frames, in order, through open_frames, the reader
    `reconstruct` uses; and read_raw_image refuses a series instead of returning its first frame."""
    from napari_vlfe.core.imaging.pipeline import _stack_length
    from napari_vlfe.core.imaging.raw_io import read_raw_image, tiff_frames

    rng = np.random.default_rng(0)
    frames = (rng.random((4, 12, 18)) * 4000).astype(np.uint16)
    for path, expected in _write_every_layout(tmp_path, frames).items():
        held = tiff_frames(path)
        assert (held.count, held.shape, held.dtype) == (4, (12, 18), np.uint16), path.name
        assert _stack_length(path) == 4, path.name
        stack, names = open_frames(path)
        assert stack.shape == (4, 12, 18) and len(names) == 4, path.name
        assert np.array_equal(stack.compute(), expected), path.name
        with pytest.raises(ValueError, match="holds 4 frames"):
            read_raw_image(path)
    import tifffile

    single = tmp_path / "single.tif"
    tifffile.imwrite(single, frames[0])
    assert tiff_frames(single).count == 1 and np.array_equal(read_raw_image(single), frames[0])


def test_series_of_different_frame_shapes_are_refused(tmp_path):
    import tifffile

    from napari_vlfe.core.imaging.raw_io import tiff_frames

    path = tmp_path / "mixed.tif"
    with tifffile.TiffWriter(path) as writer:
        writer.write(np.zeros((12, 18), np.uint16))
        writer.write(np.zeros((10, 18), np.uint16))
    with pytest.raises(ValueError, match="series 1 holds"):
        tiff_frames(path)
    with pytest.raises(ValueError, match="series 1 holds"):
        open_frames(path)
