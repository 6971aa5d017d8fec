"""Arrays sent to a dask.distributed cluster without embedding them in graphs."""

import numpy as np
import pytest

from napari_vlfe.core.cluster import scattered_array


@pytest.mark.cluster
def test_blocks_of_rows_are_spread_over_the_workers(dask_client):

    frame = np.arange(120 * 30, dtype=np.uint16).reshape(120, 30)
    keep = []
    array = scattered_array(frame, dask_client, keep, row_starts=[0, 40, 70, 100])
    assert array.chunks[0] == (40, 30, 30, 20)
    assert len(keep) == 4
    holders = {worker for workers in dask_client.who_has(keep).values() for worker in workers}
    assert len(holders) == 2  # no worker is sent the whole frame
    assert np.array_equal(dask_client.compute(array[35:75]).result(), frame[35:75])
    # the graph names the scattered blocks; it holds no array data of its own
    graph = dict(array.__dask_graph__())
    assert not any(isinstance(v, np.ndarray) for v in graph.values())


def test_threads_get_one_chunk_and_dask_arrays_pass_through():
    import dask.array as da

    frame = np.ones((10, 4))
    assert scattered_array(frame).chunks == ((10,), (4,))
    lazy = da.ones((10, 4), chunks=5)
    assert scattered_array(lazy) is lazy
    assert scattered_array(None) is None


@pytest.mark.cluster
def test_row_starts_are_checked(dask_client):
    for starts in ([5, 10], [0, 10, 10], [0, 200]):
        with pytest.raises(ValueError, match="row_starts"):
            scattered_array(np.zeros((100, 3)), dask_client, [], row_starts=starts)
