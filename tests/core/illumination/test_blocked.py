"""B in blocks of voxel rows on a real cluster: the blocks are B's rows, the map-reduce products are
scipy's, and SART and FISTA give the in-memory masks."""

import numpy as np
import pytest

from napari_vlfe.core.illumination.blocked import blocked_transport_matrix
from napari_vlfe.core.illumination.solvers import projected_fista, sart
from napari_vlfe.core.illumination.transport import transport_matrix
from napari_vlfe.core.simulation.samples import random_sphere_labels


@pytest.fixture(scope="module")
def scene(small_illumination):
    side, rays, grid = small_illumination
    labels = random_sphere_labels(grid, 0.12, radius_range_um=(2, 5), seed=0)
    return rays, grid, labels, transport_matrix(labels, grid, rays, 0.7)


def _checks(blocked, direct, client=None):
    B = direct.matrix
    assert blocked.shape == B.shape
    assert len(blocked.blocks) >= 4
    np.testing.assert_array_equal(blocked.voxel_index, direct.voxel_index)
    # each block holds exactly its rows of B
    blocks = client.gather(blocked.blocks) if client is not None else blocked.blocks
    for (lo, hi), block in zip(blocked.row_bounds, blocks):
        csr = block.operator
        indptr, indices, data = csr.forward
        from scipy import sparse

        rows = sparse.csr_matrix((data, indices, indptr), shape=block.shape)
        assert (rows != B[lo:hi].tocsr()).nnz == 0
    rng = np.random.default_rng(4)
    x, y = rng.random(B.shape[1]), rng.random(B.shape[0])
    # against scipy's products of the whole matrix (float64)
    B64 = B.astype(np.float64)
    np.testing.assert_allclose(blocked.matvec(x), B64 @ x, rtol=1e-12, atol=1e-12 * np.abs(B64 @ x).max())
    np.testing.assert_allclose(blocked.rmatvec(y), B64.T @ y, rtol=1e-12, atol=1e-12 * np.abs(B64.T @ y).max())
    for name, solve, n_iter in (("SART", sart, 40), ("FISTA", projected_fista, 40)):
        whole, split = solve(direct, n_iter=n_iter), solve(blocked, n_iter=n_iter)
        assert split.iterations == whole.iterations, name
        np.testing.assert_allclose(split.r, whole.r, rtol=0, atol=1e-9, err_msg=name)
        np.testing.assert_allclose(split.residuals, whole.residuals, rtol=1e-9, err_msg=name)


def test_blocks_in_this_process_equal_the_whole_matrix(scene):
    rays, grid, labels, direct = scene
    _checks(blocked_transport_matrix(labels, grid, rays, 0.7, n_row_blocks=5, chunk_directions=2), direct)


@pytest.mark.cluster
@pytest.mark.slow
def test_blocks_on_a_cluster_equal_the_whole_matrix(scene, dask_client):

    rays, grid, labels, direct = scene
    blocked = blocked_transport_matrix(labels, grid, rays, 0.7, n_row_blocks=4, chunk_directions=3,
                                       client=dask_client)
    held = dask_client.who_has(blocked.blocks)
    assert len({w for workers in held.values() for w in workers}) == 2  # spread over both workers
    _checks(blocked, direct, dask_client)


def test_blocked_refusals(scene):
    rays, grid, labels, _ = scene
    with pytest.raises(ValueError, match="n_row_blocks"):
        blocked_transport_matrix(labels, grid, rays, n_row_blocks=0)
    with pytest.raises(ValueError, match="chunk_directions"):
        blocked_transport_matrix(labels, grid, rays, chunk_directions=1.5)
    blocked = blocked_transport_matrix(labels, grid, rays, n_row_blocks=4)
    with pytest.raises(ValueError, match="one value per ray"):
        blocked.matvec(np.ones(3))
    with pytest.raises(ValueError, match="one value per E/N voxel"):
        blocked.rmatvec(np.ones(3))
