import numpy as np
import pytest

from napari_vlfe.core.imaging.chunked import reconstruct_chunked
from napari_vlfe.core.imaging.pipeline import reconstruct
from napari_vlfe.core.simulation.samples import microsphere_sample


@pytest.fixture(scope="module")
def spheres():
    return microsphere_sample(n_lenslets=(14, 12), n_spheres=3)


@pytest.mark.slow
def test_chunked_pipeline_equals_in_memory(spheres):
    reference = reconstruct(spheres.raw, spheres.side, white=spheres.white, dark=spheres.dark,
                            lenslet_grid=spheres.lenslet_grid, n_iter=10, mode="fast")
    focal, zstack = reconstruct_chunked(spheres.raw, spheres.side, spheres.lenslet_grid, white=spheres.white,
                                        dark=spheres.dark, n_iter=10, lenslet_rows_per_chunk=3, tile=(5, 5))
    assert np.allclose(focal.data, reference.focal_stack.data, rtol=1e-4, atol=1e-4 * reference.focal_stack.data.max())
    assert np.allclose(zstack.data, reference.zstack.data, rtol=1e-3, atol=1e-4 * reference.zstack.data.max())
    assert zstack.grid == reference.zstack.grid


def test_chunked_reads_dask_frames(spheres):
    import dask.array as da

    raw = da.from_array(spheres.raw, chunks=(64, -1))
    focal, zstack = reconstruct_chunked(raw, spheres.side, spheres.lenslet_grid, white=spheres.white,
                                        dark=spheres.dark, n_iter=3)
    reference = reconstruct(spheres.raw, spheres.side, white=spheres.white, dark=spheres.dark,
                            lenslet_grid=spheres.lenslet_grid, n_iter=3, mode="fast")
    assert np.allclose(focal.data, reference.focal_stack.data, rtol=1e-4, atol=1e-4 * focal.data.max())
    # the PSF is wider than the 14 x 12-lenslet plane: deconvolved in chunks of planes
    np.testing.assert_allclose(zstack.data, reference.zstack.data, rtol=0, atol=1e-5 * reference.zstack.data.max())


def test_chunked_rejects_other_frame(spheres):
    with pytest.raises(ValueError, match="calibrated on a"):
        reconstruct_chunked(np.zeros((50, 50)), spheres.side, spheres.lenslet_grid)
    with pytest.raises(ValueError, match="mode"):
        reconstruct_chunked(spheres.raw, spheres.side, spheres.lenslet_grid, white=spheres.white, mode="best")
    with pytest.raises(ValueError, match="white"):
        reconstruct_chunked(spheres.raw, spheres.side, spheres.lenslet_grid, mode="wave")
    with pytest.raises(ValueError, match="supersample"):
        reconstruct_chunked(spheres.raw, spheres.side, spheres.lenslet_grid, white=spheres.white, supersample=2)
    with pytest.raises(ValueError, match="lenslet_rows_per_chunk"):
        reconstruct_chunked(spheres.raw, spheres.side, spheres.lenslet_grid, lenslet_rows_per_chunk=0)


@pytest.fixture(scope="module")
def guv_wave(guv_dir, guv_frames):
    """GUV (28 x 28 lenslets of 15 px) in wave mode at three planes, and its in-memory z-stack."""
    from napari_vlfe.core.imaging.calibration import calibrate_lenslet_grid
    from napari_vlfe.core.optics.setup_io import load_setup

    side = load_setup(guv_dir / "setup.json").imaging
    grid = calibrate_lenslet_grid(guv_frames["white"], side.lenslet_pitch_px, dark=guv_frames["dark"])
    options = dict(white=guv_frames["white"], dark=guv_frames["dark"], mode="wave", supersample=2, n_iter=6,
                   depths_um=[-2.0, 0.0, 2.0])
    reference = reconstruct(guv_frames["raw"], side, lenslet_grid=grid, **options).zstack
    return side, grid, options, reference


def test_chunked_wave_mode_equals_in_memory_and_writes_ome_zarr(tmp_path, guv_frames, guv_wave):
    from napari_vlfe.core.io.ome_zarr import read_ome_zarr

    side, grid, options, reference = guv_wave
    focal, zstack = reconstruct_chunked(guv_frames["raw"], side, grid, lenslet_rows_per_chunk=3, tile=(10, 10),
                                        out=tmp_path / "z.ome.zarr", **options)
    assert focal is None  # wave mode makes no focal stack
    stored = read_ome_zarr(tmp_path / "z.ome.zarr")
    assert stored.data.chunks[1][0] < stored.data.shape[1]  # written in tiles, not assembled
    assert stored.scale == pytest.approx(reference.grid.spacing_um)
    assert stored.attributes["mode"] == "wave" and zstack.grid == reference.grid
    np.testing.assert_allclose(np.asarray(zstack.data), reference.data, rtol=0, atol=1e-5 * reference.data.max())


@pytest.mark.cluster
@pytest.mark.slow
def test_chunked_wave_mode_on_a_cluster_embeds_no_frame(guv_frames, guv_wave, dask_client):
    """Frames scattered, not embedded: dask warns of a large graph (from 10 MB); here any graph
    over 1 MB fails the test (a raw frame is 0.4 MB, the three frames 1.1 MB)."""
    import warnings

    import dask

    side, grid, options, reference = guv_wave
    with dask.config.set({"distributed.admin.large-graph-warning-threshold": "1MB"}):
        with warnings.catch_warnings():
            warnings.filterwarnings("error", message=".*large graph.*")
            _, zstack = reconstruct_chunked(guv_frames["raw"], side, grid, tile=(10, 10), client=dask_client, **options)
    np.testing.assert_allclose(zstack.data, reference.data, rtol=0, atol=1e-5 * reference.data.max())


@pytest.mark.cluster
@pytest.mark.slow
def test_chunked_runs_on_the_current_client_without_naming_it(guv_frames, guv_wave, dask_client):
    """A user's session with a distributed Client made current: the graph runs on it (dask's default
    scheduler) with its scattered frames held, and still equals the in-memory z-stack."""

    side, grid, options, reference = guv_wave
    _, zstack = reconstruct_chunked(guv_frames["raw"], side, grid, tile=(10, 10), **options)
    np.testing.assert_allclose(zstack.data, reference.data, rtol=0, atol=1e-5 * reference.data.max())
