"""Compile the numba kernels ahead of first use, into numba's on-disk cache.

On an empty cache the first mask of a session waits for numba to compile its kernels (seconds: the
exact traversal alone has a kernel per mode); with the cache filled it is a load. :func:`warm_up`
runs every step's kernels once on a tiny scene, each step in a process of its own (compilation
holds the interpreter, so processes, not threads, share it out over the cores), and the processes
write the cache that every later process, dask worker and napari session reads. ``make`` runs it
once after installing (``napari-vlfe warm-up``); it is quick when the cache is already full.

The cache lives beside the package's sources (``__pycache__``) where they are writable, else where
``NUMBA_CACHE_DIR`` points (numba's rule); a changed source invalidates only its own kernels.
"""

from __future__ import annotations

import time
from concurrent.futures import ProcessPoolExecutor

__all__ = ["WARM_UP_STEPS", "warm_up"]


def _scene():
    import numpy as np

    from napari_vlfe.core.simulation.samples import shadowed_target

    labels, grid, rays = shadowed_target()
    return np.ascontiguousarray(labels), grid, rays


def _masks() -> None:
    from napari_vlfe.core.illumination.masks import compute_mask

    labels, grid, rays = _scene()
    for strategy in ("S2", "SART", "FISTA"):
        compute_mask(labels, grid, rays, strategy, n_iter=2)


def _ray_walk() -> None:
    import numpy as np

    from napari_vlfe.core.illumination.raycast import ray_states
    from napari_vlfe.core.illumination.transport import transport_matrix
    from napari_vlfe.core.illumination.traversal import DEPOSIT, walk_rays

    labels, grid, rays = _scene()
    ray_states(labels, grid, rays, path="ray")
    transport_matrix(labels, grid, rays, path="ray")
    # the simulator's walks: every voxel a row, one ray per pixel and sub-rays of beams
    n_voxels = int(np.prod(grid.shape))
    slope_y, slope_x = rays.slopes()
    for q in (1, 2):
        walk_rays(DEPOSIT, grid, rays.lenslet_y_um(), rays.lenslet_x_um(), np.repeat(slope_y[:, :, None], q, 2),
                  np.repeat(slope_x[:, :, None], q, 2), None, np.zeros(n_voxels), intensity=np.ones(rays.n_rays),
                  n_rows_out=n_voxels, pupil=rays.pupil())


def _beams_and_doses() -> None:
    from napari_vlfe.core.illumination.dose import dose_mask
    from napari_vlfe.core.illumination.quantised import quantise_dose_mask
    from napari_vlfe.core.illumination.transport import transport_matrix

    labels, grid, rays = _scene()
    beam = transport_matrix(labels, grid, rays, model="beam", directions_per_pixel=2)
    for method in ("exact", "pdhg"):
        result = dose_mask(beam, 0.1, 0.02, method=method, max_iter=20)
    quantise_dose_mask(beam, result.mask, 3, 0.1, 0.02)


def _dmd() -> None:
    import numpy as np

    from napari_vlfe.device.protocol import erle_encode, pack_patterns

    patterns = np.zeros((2, 8, 16), np.uint8)
    patterns[0, 2:5, 3:9] = 1
    erle_encode(pack_patterns(patterns))


#: what :func:`warm_up` compiles, by step
WARM_UP_STEPS = {
    "ray cast, B and solvers": _masks,
    "ray walks (the simulator's light)": _ray_walk,
    "beams, dose masks, grey levels": _beams_and_doses,
    "DMD encoding": _dmd,
}


def _timed(name: str) -> float:
    start = time.perf_counter()
    WARM_UP_STEPS[name]()
    return time.perf_counter() - start


def warm_up(steps=None, processes: int | None = None) -> dict[str, float]:
    """Compile (or load) the kernels of ``steps`` (default all of :data:`WARM_UP_STEPS`) into
    numba's cache, in up to ``processes`` processes (default: this machine's free CPUs, at most
    one per step); returns each step's seconds. A full cache makes each step a load."""
    import multiprocessing

    from napari_vlfe.core.threads import default_threads

    names = list(WARM_UP_STEPS) if steps is None else list(steps)
    unknown = [name for name in names if name not in WARM_UP_STEPS]
    if unknown:
        raise ValueError(f"steps must be among {list(WARM_UP_STEPS)}, got {unknown}")
    n_processes = max(1, min(len(names), default_threads() if processes is None else int(processes)))
    if n_processes == 1:
        return {name: _timed(name) for name in names}
    # spawn: a fresh interpreter per process, whatever this one has loaded (threads, Qt, dask)
    with ProcessPoolExecutor(n_processes, mp_context=multiprocessing.get_context("spawn")) as pool:
        return dict(zip(names, pool.map(_timed, names)))
