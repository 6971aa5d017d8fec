"""B of Eq. 1 in blocks of voxel rows held by a dask.distributed cluster, for scenes whose B does not
fit one worker.

B has one row per E or N voxel (in the volume's flat order, so a block of rows is a slab of
planes) and one column per ray. The builder walks the rays in blocks of directions (each a task,
as :func:`~.transport.transport_matrix` does), cuts every such column block into the row blocks at
once, and joins the pieces of each row block on a worker: no process ever holds more than one
column block and one row block. The products the solvers need are map-reduce over the row blocks:

* ``B r``: every block multiplies its rows by r (r sent once per product to each worker), and the
  pieces are concatenated: ``(B r)_i = B_i r``;
* ``B^T y``: every block multiplies by its part of y, and the partial ray vectors are summed:
  ``B^T y = sum_i B_i^T y_i``;
* row sums are per block, column sums and squares summed over the blocks.

:func:`~.solvers.sart` and :func:`~.solvers.projected_fista` accept a :class:`BlockedTransport`
in place of a :class:`~.transport.TransportMatrix` and give the same mask (tested).
"""

from __future__ import annotations

import numpy as np
from scipy import sparse

from napari_vlfe.core.grid import VolumeGrid
from napari_vlfe.core.labels import LABEL_E, check_labels
from napari_vlfe.core.optics.rays import RayBundle

__all__ = ["BlockedTransport", "blocked_transport_matrix"]


def _split_rows(block: sparse.csc_matrix, bounds) -> list:
    """A column block of B cut into its row blocks (each CSR, the products' layout)."""
    csr = block.tocsr()
    return [csr[lo:hi] for lo, hi in bounds]


def _join(pieces) -> _RowBlock:
    return _RowBlock(sparse.hstack(list(pieces), format="csr"))


class _RowBlock:
    """One row block of B on a worker, with its CSR and CSC arrays for the two products."""

    def __init__(self, csr: sparse.csr_matrix):
        from napari_vlfe.core.illumination.solvers import _Operator

        self.operator = _Operator(csr.tocsc())
        self.shape = csr.shape
        self.nnz = csr.nnz

    def matvec(self, x):
        return self.operator.matvec(x)

    def rmatvec(self, y):
        return self.operator.rmatvec(y)

    def statistics(self, rows_that_count):
        from napari_vlfe.core.illumination.solvers import segment_sums

        indptr, indices, data = self.operator.adjoint  # CSC of the block: one column per ray
        data = data.astype(np.float64)
        stats = {"entries": np.diff(indptr).astype(np.int64), "sums": segment_sums(indptr, data),
                 "squares": segment_sums(indptr, data * data)}
        if rows_that_count is not None:
            stats["reach"] = segment_sums(indptr, np.asarray(rows_that_count, dtype=np.float64)[indices])
        return stats

    def row_sums(self):
        from napari_vlfe.core.illumination.solvers import segment_sums

        indptr, _, data = self.operator.forward
        return segment_sums(indptr, data.astype(np.float64))


def _matvec(block, x):
    return block.matvec(x)


def _rmatvec(block, y):
    return block.rmatvec(y)


def _statistics(block, rows_that_count):
    return block.statistics(rows_that_count)


def _row_sums(block):
    return block.row_sums()


class BlockedTransport:
    """B in row blocks on a cluster (or, without one, in this process), with the products of Eq. 1.

    Attributes
    ----------
    blocks : list
        Futures of the row blocks on the cluster's workers (the blocks themselves without a client).
    row_bounds : list of (start, stop)
        The rows of B (E and N voxels, flat order) of each block.
    voxel_index, row_class, rays, grid
        As in :class:`~.transport.TransportMatrix`.
    """

    def __init__(self, blocks, row_bounds, n_rays: int, voxel_index, row_class, rays: RayBundle, grid: VolumeGrid,
                 client=None):
        self.blocks = list(blocks)
        self.row_bounds = [tuple(b) for b in row_bounds]
        self.shape = (int(voxel_index.size), int(n_rays))
        self.voxel_index = voxel_index
        self.row_class = row_class
        self.rays = rays
        self.grid = grid
        self.client = client

    @property
    def target(self) -> np.ndarray:
        """v of Eq. 1: 1 at E, 0 at N."""
        return (self.row_class == LABEL_E).astype(np.float64)

    def _map(self, function, *per_block):
        if self.client is None:
            return [function(block, *args) for block, *args in zip(self.blocks, *per_block)]
        futures = [self.client.submit(function, block, *args, pure=False) for block, *args in zip(self.blocks, *per_block)]
        return self.client.gather(futures)

    def _broadcast(self, value):
        if self.client is None:
            return [value] * len(self.blocks)
        # one copy per worker, not one per block
        return [self.client.scatter(value, broadcast=True, hash=False)] * len(self.blocks)

    def matvec(self, x) -> np.ndarray:
        """``B x`` (one value per E/N voxel): each block's rows, concatenated."""
        x = np.ascontiguousarray(x, dtype=np.float64)
        if x.shape != (self.shape[1],):
            raise ValueError(f"x must have one value per ray ({self.shape[1]}), got shape {x.shape}")
        return np.concatenate(self._map(_matvec, self._broadcast(x)))

    def rmatvec(self, y) -> np.ndarray:
        """``B^T y`` (one value per ray): the blocks' partial products summed."""
        y = np.ascontiguousarray(y, dtype=np.float64)
        if y.shape != (self.shape[0],):
            raise ValueError(f"y must have one value per E/N voxel ({self.shape[0]}), got shape {y.shape}")
        parts = self._map(_rmatvec, [y[lo:hi] for lo, hi in self.row_bounds])
        return np.sum(parts, axis=0)

    def row_sums(self) -> np.ndarray:
        return np.concatenate(self._map(_row_sums))

    def column_statistics(self, rows_that_count=None) -> dict:
        """Per ray, summed over the blocks: ``entries`` (voxels it reaches), ``sums``, ``squares``
        and, given a boolean per row, ``reach`` (how many of those rows it reaches)."""
        rows = [None] * len(self.blocks) if rows_that_count is None else \
            [np.asarray(rows_that_count)[lo:hi] for lo, hi in self.row_bounds]
        parts = self._map(_statistics, rows)
        return {key: np.sum([p[key] for p in parts], axis=0) for key in parts[0]}

    def restricted(self, columns: np.ndarray) -> _Restricted:
        """The products over a subset of the rays (the solvers' kept rays)."""
        return _Restricted(self, np.asarray(columns))


class _Restricted:
    """B[:, columns] as products: zeros in the other rays' places."""

    def __init__(self, transport: BlockedTransport, columns: np.ndarray):
        self.transport, self.columns = transport, columns
        self.shape = (transport.shape[0], columns.size)

    def matvec(self, x):
        full = np.zeros(self.transport.shape[1])
        full[self.columns] = x
        return self.transport.matvec(full)

    def rmatvec(self, y):
        return self.transport.rmatvec(y)[self.columns]


def blocked_transport_matrix(labels, grid: VolumeGrid, rays: RayBundle, alpha: float = 0.9,
                             alpha_n: float | None = None, *, n_row_blocks: int = 4, chunk_directions: int = 1,
                             client=None, path: str = "auto") -> BlockedTransport:
    """Build B (:func:`~.transport.transport_matrix`) in ``n_row_blocks`` blocks of voxel rows.

    Parameters
    ----------
    labels, grid, rays, alpha, alpha_n, path
        As in :func:`~.transport.transport_matrix`.
    n_row_blocks : int
        Blocks of E/N voxel rows, near-equal in rows (contiguous in the volume's flat order).
    chunk_directions : int
        Directions (v rows of the light field) walked per building task.
    client : distributed.Client, optional
        Build and hold the blocks on this cluster; without one they are built and held here.

    Returns
    -------
    BlockedTransport
        Equal to :func:`~.transport.transport_matrix`'s B, block by block (tested).
    """
    import dask

    from napari_vlfe.core.illumination.transport import _block, transport_rows

    labels = check_labels(labels, grid)
    if isinstance(n_row_blocks, bool) or int(n_row_blocks) != n_row_blocks or n_row_blocks < 1:
        raise ValueError(f"n_row_blocks must be a positive integer, got {n_row_blocks!r}")
    if isinstance(chunk_directions, bool) or int(chunk_directions) != chunk_directions or chunk_directions < 1:
        raise ValueError(f"chunk_directions must be a positive integer, got {chunk_directions!r}")
    rows = transport_rows(labels, grid, rays, alpha, alpha_n, path)
    n_rows = rows.voxel_index.size
    edges = np.linspace(0, n_rows, int(n_row_blocks) + 1).round().astype(int)
    bounds = [(int(lo), int(hi)) for lo, hi in zip(edges[:-1], edges[1:])]
    n_dirs, step = rays.n_directions, int(chunk_directions)
    pieces = []
    for v0 in range(0, n_dirs, step):
        column_block = dask.delayed(_block, pure=True)(grid, labels, rows, rays, v0, min(n_dirs, v0 + step))
        pieces.append(dask.delayed(_split_rows, nout=len(bounds), pure=True)(column_block, bounds))
    joined = [dask.delayed(_join, pure=True)([p[i] for p in pieces]) for i in range(len(bounds))]
    if client is not None:
        blocks = client.compute(joined)  # futures: each block stays on the worker that joined it
        client.wait_for_workers(1)
        from distributed import wait

        wait(blocks)
    else:
        blocks = list(dask.compute(*joined))
    n_rays = n_dirs * rays.n_directions * rays.n_t * rays.n_s
    return BlockedTransport(blocks, bounds, n_rays, rows.voxel_index, rows.row_class, rays, grid, client)
