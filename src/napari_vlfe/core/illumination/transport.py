"""The transport matrix B of Eq. 1 (v = B r).

``beta_ij`` is the light ray j delivers to voxel i: its transmission up to i (the product of the
transmissions alpha of the E and N voxels it crossed before i, each raised to the chord over dz; O
voxels, the carrier, are transparent) times its chord in i over dz, from the exact traversal. The
products are accumulated in log space so that thousands of factors neither underflow to garbage
nor lose precision; an opaque voxel (alpha = 0) stops the ray. Rows are the E and N voxels only,
columns all rays in the flattened (V, U, T, S) order of a mask, so ``B @ mask.ravel()`` is the
light each voxel receives."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy import sparse

from napari_vlfe.core.grid import VolumeGrid
from napari_vlfe.core.illumination.raycast import cost_estimates
from napari_vlfe.core.illumination.traversal import COUNT, FILL, walk_rays, walk_voxels
from napari_vlfe.core.labels import LABEL_E, check_labels
from napari_vlfe.core.optics.rays import RayBundle
from napari_vlfe.core.progress import ProgressCallback, report
from napari_vlfe.core.threads import one_thread_per_task

__all__ = ["TransportMatrix", "transport_matrix", "TRANSPORT_MODELS", "BEAM_DIRECTIONS_PER_PIXEL"]

#: the transport models: thin lines through the lenslet centres, or the pixels' beams
TRANSPORT_MODELS = ("line", "beam")
#: sub-rays per axis of a beam in B_beam by default (the planned doses' convergence in q:
#: ``docs/dose_masks.md``)
BEAM_DIRECTIONS_PER_PIXEL = 8


@dataclass
class TransportMatrix:
    """B (CSC, rows = E and N voxels, columns = rays) with the voxel of each row and its class."""

    matrix: sparse.csc_matrix
    voxel_index: np.ndarray  # flat index into the volume of each row
    row_class: np.ndarray  # LABEL_E or LABEL_N per row
    rays: RayBundle
    grid: VolumeGrid
    model: str = "line"  # "line": thin rays through the lenslet centres; "beam": the pixels' beams
    directions_per_pixel: int = 1  # sub-rays per axis of each beam ("beam" only)

    @property
    def target(self) -> np.ndarray:
        """v of Eq. 1: 1 at E, 0 at N."""
        return (self.row_class == LABEL_E).astype(np.float64)


def _check_alpha(name: str, value: float) -> float:
    value = float(value)
    if not (0.0 <= value <= 1.0) or math.isnan(value):
        raise ValueError(f"{name} must be a transmission in [0, 1], got {value}")
    return value


class TransportRows(NamedTuple):
    """What every block of B shares (:func:`transport_rows`): the rows (E and N voxels in flat
    order: each row's voxel and class, and each voxel's row, -1 for O), each row's log transmission
    per axial crossing, the occupied planes (first, last) and the traversal path ("voxel" or "ray")."""

    voxel_index: np.ndarray
    row_class: np.ndarray
    row_of_voxel: np.ndarray
    log_alpha: np.ndarray
    planes: tuple[int, int]
    path: str


def _columns(grid, labels, rows: TransportRows, rays, v0, v1):
    """CSC columns of the rays with v in [v0, v1), by the ray walk or its voxel-driven twin."""
    row_of_voxel, log_alpha, planes, path = rows.row_of_voxel, rows.log_alpha, rows.planes, rows.path
    n_rows_total = rows.voxel_index.size
    slope_y, slope_x = rays.slopes()
    n_cols = (v1 - v0) * rays.n_directions * rays.n_t * rays.n_s
    pupil = rays.pupil()[v0:v1]  # no column outside the NA
    lenses = (rays.lenslet_y_um(), rays.lenslet_x_um(), slope_y[v0:v1], slope_x[v0:v1])
    if path == "voxel":
        # one search for the pairs; float32 values straight from the kernel, light below float32's
        # smallest normal (and behind an opaque voxel) never stored, not even as a denormal
        indptr, indices, data = walk_voxels(FILL, grid, *lenses, labels, log_alpha=log_alpha, pupil=pupil)
    else:
        counts = np.zeros(n_cols, dtype=np.int64)
        walk_rays(COUNT, grid, *lenses, row_of_voxel, log_alpha, counts=counts, planes=planes, pupil=pupil)
        indptr = np.zeros(n_cols + 1, dtype=np.int64)
        np.cumsum(counts, out=indptr[1:])
        indices = np.empty(indptr[-1], dtype=np.int32)
        data = np.empty(indptr[-1], dtype=np.float64)
        walk_rays(FILL, grid, *lenses, row_of_voxel, log_alpha, indptr=indptr, indices=indices, data=data,
                  planes=planes, pupil=pupil)
        data[data < np.finfo(np.float32).tiny] = 0.0
        data = data.astype(np.float32)
    indptr = indptr.astype(np.int32) if indptr[-1] < 2**31 else indptr
    matrix = sparse.csc_matrix((data, indices, indptr), shape=(n_rows_total, n_cols), copy=False)
    if not data.all():
        matrix.eliminate_zeros()
    return matrix


@one_thread_per_task
def _block(grid, labels, rows: TransportRows, rays, v0, v1):
    """A block of B as a dask task: :func:`_columns` on one numba thread (the task's own), beside
    the other tasks."""
    return _columns(grid, labels, rows, rays, v0, v1)


def transport_rows(labels, grid: VolumeGrid, rays: RayBundle, alpha: float, alpha_n: float | None,
                   path: str = "auto") -> TransportRows:
    """What every block of B shares (:class:`TransportRows`), for checked labels."""
    alpha_e = _check_alpha("alpha", alpha)
    alpha_n = alpha_e if alpha_n is None else _check_alpha("alpha_n", alpha_n)
    flat = labels.ravel()
    voxel_index = np.flatnonzero(flat).astype(np.int64)
    row_class = flat[voxel_index]
    row_of_voxel = np.full(labels.shape, -1, dtype=np.int32)
    row_of_voxel.ravel()[voxel_index] = np.arange(voxel_index.size, dtype=np.int32)
    with np.errstate(divide="ignore"):
        log_alpha = np.where(row_class == LABEL_E, np.log(alpha_e), np.log(alpha_n)).astype(np.float64)
    occupied = np.flatnonzero(labels.any(axis=(1, 2)))
    planes = (int(occupied[0]), int(occupied[-1])) if occupied.size else (1, 0)
    if path == "auto":
        voxel_work, ray_work = cost_estimates(labels, grid, rays, planes) if occupied.size else (0.0, 1.0)
        path = "voxel" if voxel_work <= ray_work else "ray"
    elif path not in ("voxel", "ray"):
        raise ValueError(f"path must be 'auto', 'voxel' or 'ray', got {path!r}")
    return TransportRows(voxel_index, row_class, row_of_voxel, log_alpha, planes, path)


def transport_matrix(
    labels,
    grid: VolumeGrid,
    rays: RayBundle,
    alpha: float = 0.9,
    alpha_n: float | None = None,
    *,
    chunk_directions: int | None = None,
    client=None,
    path: str = "auto",
    model: str = "line",
    directions_per_pixel: int | None = None,
    progress: ProgressCallback = None,
) -> TransportMatrix:
    """Build B for a labelled volume, of thin rays or of the pixels' beams.

    Parameters
    ----------
    labels : ndarray (Z, Y, X) of {0, 1, 2}
    grid : VolumeGrid
    rays : RayBundle
        The light field's rays (illumination side, or imaging side for v = B T r').
    alpha : float
        Transmission of an E voxel, and of an N voxel unless ``alpha_n`` is given (the paper uses one
        alpha for all non-empty voxels). 1 = transparent, 0 = opaque.
    chunk_directions : int, optional
        Build in blocks of this many v rows with dask (one task each); with ``client`` the blocks
        run on a dask.distributed cluster.
    path : "auto", "voxel" or "ray"
        Find the (ray, voxel) pairs from the labelled voxels' side (cost grows with E and N voxels)
        or by walking every ray (cost grows with rays x planes); both give the same B, "auto"
        takes the cheaper by an estimate. ("line" only.)
    model : "line" or "beam"
        ``"line"``: each ray a thin line through its lenslet's centre (the paper's model, the fast
        approximation). ``"beam"``: each ray the beam of its DMD pixel, the model of the
        simulator's ``diffraction`` effect (:mod:`~napari_vlfe.core.optics.beams`): the pixel's
        cell of directions widened by the aperture's diffraction, ``directions_per_pixel``
        sub-rays per axis, each spread over the lenslet aperture in every plane. What the beam
        model costs and what it changes in the delivered dose: ``docs/dose_masks.md``.
    directions_per_pixel : int, optional
        ``"beam"`` only: sub-rays per axis over each pixel's cell (1-16); default
        :data:`BEAM_DIRECTIONS_PER_PIXEL`, the order at which the planned doses converge.

    Returns
    -------
    TransportMatrix

    Notes
    -----
    Rays outside the NA (``kx^2 + ky^2 > (NA/n)^2``) are empty columns: they carry no light.

    ``beta_ij = (l_ij / dz) prod_{k before i on ray j} alpha_k^(l_kj / dz)`` (paper Eq. 1 with the
    exact traversal of :mod:`~napari_vlfe.core.illumination.traversal`): l is the chord of ray j in
    a voxel, so a ray crossing a voxel along the axis has weight 1 there and is attenuated by alpha,
    a longer oblique chord absorbs and receives more, a clipped corner less. B's pattern is exactly
    the voxels the ray cast tests. The products are summed as logs in float64; B is stored as
    float32 values with int32 indices.

    References
    ----------
    .. [1] D. C. Schedl and O. Bimber, "Volumetric Light-Field Excitation", Sci. Rep. 6, 29193 (2016), Eq. 1 (v = B r, beta_ij the product of the transmissions before voxel i).
    .. [2] J. Amanatides and A. Woo, "A fast voxel traversal algorithm for ray tracing", Eurographics 1987.

    Examples
    --------
    One ray along the axis through four N voxels of transmission 1/2: Beer-Lambert, alpha^k:

    >>> import numpy as np
    >>> from napari_vlfe.core import MicrolensArray, Objective, OpticalSide, PixelDevice, RayBundle, VolumeGrid
    >>> side = OpticalSide(Objective(40, 0.95, 1.0), MicrolensArray(125, 2631), PixelDevice(13.7, 10, 10, "dmd"), 470)
    >>> one_ray = RayBundle(side, 1, 1, 1)
    >>> column = VolumeGrid((4, 1, 1), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    >>> B = transport_matrix(np.full((4, 1, 1), 2, np.uint8), column, one_ray, alpha=0.5)
    >>> B.matrix.toarray().ravel().tolist()
    [1.0, 0.5, 0.25, 0.125]
    """
    labels = check_labels(labels, grid)
    if model not in TRANSPORT_MODELS:
        raise ValueError(f"model must be one of {TRANSPORT_MODELS}, got {model!r}")
    if model == "line" and directions_per_pixel not in (None, 1):
        raise ValueError(f"directions_per_pixel is for model='beam'; thin lines have 1, got {directions_per_pixel!r}")
    rows = transport_rows(labels, grid, rays, alpha, alpha_n, path)
    if model == "beam":
        from napari_vlfe.core.illumination._beam import beam_matrix

        if client is not None or chunk_directions is not None:
            raise ValueError("model='beam' is built on this machine's threads: leave chunk_directions and client unset")
        q = BEAM_DIRECTIONS_PER_PIXEL if directions_per_pixel is None else directions_per_pixel
        matrix = beam_matrix(labels, grid, rays, rows.row_of_voxel, rows.log_alpha, rows.planes, q, progress)
        return TransportMatrix(matrix, rows.voxel_index, rows.row_class, rays, grid, "beam", int(q))
    n_dirs = rays.n_directions
    report(progress, 0, 1, "transport matrix B")
    if chunk_directions is None and client is None:
        matrix = _columns(grid, labels, rows, rays, 0, n_dirs)
    else:
        import dask

        step = int(chunk_directions or 1)
        if step < 1:
            raise ValueError(f"chunk_directions must be a positive integer, got {chunk_directions!r}")
        tasks = [dask.delayed(_block)(grid, labels, rows, rays, v0, min(n_dirs, v0 + step))
                 for v0 in range(0, n_dirs, step)]
        blocks = client.gather(client.compute(tasks)) if client is not None else dask.compute(*tasks)
        matrix = sparse.hstack(list(blocks), format="csc")
    report(progress, 1, 1, "transport matrix B")
    return TransportMatrix(matrix.tocsc(), rows.voxel_index, rows.row_class, rays, grid)
