import numpy as np
import pytest

from napari_vlfe.core.imaging.chunked import reconstruct_chunked
from napari_vlfe.core.imaging.pipeline import reconstruct
from napari_vlfe.core.simulation.samples import microsphere_sample


@pytest.fixture(scope="module")
def spheres():
    return microsphere_sample(n_lenslets=(14, 12), n_spheres=3)


def test_chunked_pipeline_equals_in_memory(spheres):
    reference = reconstruct(spheres.raw, spheres.side, white=spheres.white, dark=spheres.dark,
                            lenslet_grid=spheres.lenslet_grid, n_iter=10)
    focal, zstack = reconstruct_chunked(spheres.raw, spheres.side, spheres.lenslet_grid, white=spheres.white,
                                        dark=spheres.dark, n_iter=10, lenslet_rows_per_chunk=3, tile=(5, 5))
    assert np.allclose(focal.data, reference.focal_stack.data, rtol=1e-4, atol=1e-4 * reference.focal_stack.data.max())
    assert np.allclose(zstack.data, reference.zstack.data, rtol=1e-3, atol=1e-4 * reference.zstack.data.max())
    assert zstack.grid == reference.zstack.grid


def test_chunked_reads_dask_frames(spheres):
    import dask.array as da

    raw = da.from_array(spheres.raw, chunks=(64, -1))
    focal, _ = reconstruct_chunked(raw, spheres.side, spheres.lenslet_grid, white=spheres.white, dark=spheres.dark,
                                   n_iter=1)
    reference = reconstruct(spheres.raw, spheres.side, white=spheres.white, dark=spheres.dark,
                            lenslet_grid=spheres.lenslet_grid, n_iter=1)
    assert np.allclose(focal.data, reference.focal_stack.data, rtol=1e-4, atol=1e-4 * focal.data.max())


def test_chunked_rejects_other_frame(spheres):
    with pytest.raises(ValueError, match="calibrated on a"):
        reconstruct_chunked(np.zeros((50, 50)), spheres.side, spheres.lenslet_grid)
