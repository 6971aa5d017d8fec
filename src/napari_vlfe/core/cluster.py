"""Memory of this process and of a ``dask.distributed`` cluster's workers, for limits and reports.

A worker's ``memory_limit`` counts its whole resident set, interpreter and libraries included, so
what a computation needs is measured above the process's resident set at rest: the working set.
"""

from __future__ import annotations

import resource
import sys

__all__ = ["current_client", "persist_and_wait", "scattered_array", "process_memory_mib", "reset_peak_memory",
           "worker_memory_mib", "worker_spilled_mib", "WORKER_MEMORY_POLICY", "TERMINATE_FRACTION", "worker_rest_mib",
           "local_cluster"]

_MIB = 2.0**20

#: dask's memory thresholds for this project's graphs. Their tasks hold bounded blocks (bands of
#: lenslet rows, tiles, blocks of planes) whose results go to a store, and a worker's limit counts
#: its whole resident set, the interpreter and its libraries (about 160 MiB here) included. dask's
#: fractions of that limit (spill at 60-70 %, pause at 80 %) then sit at or below a worker at rest
#: when the limit is a few times the working set: spilling cannot shrink the interpreter, and a
#: paused worker holds its memory and stops the very tasks that would free it (measured: workers
#: pausing and resuming for over 1,200 s on a 2048^2 frame at a quarter of its working set). So no
#: spilling and no pausing; the nanny still terminates a worker past ``TERMINATE_FRACTION``.
WORKER_MEMORY_POLICY = {"distributed.worker.memory.target": False, "distributed.worker.memory.spill": False,
                        "distributed.worker.memory.pause": False}
#: dask's default: a nanny restarts its worker past this fraction of the limit
TERMINATE_FRACTION = 0.95
# above an imported worker's resting set: the numba kernels and readers its first task loads (57
# MiB measured here) and room for the bounded tasks' buffers and results (16-55 MiB per worker for
# the fast mode's bands, docs/scaling.md). Measured with the CLI: a 1024^2 frame at 61 planes needs
# 245-250 MiB per worker; a 2048^2 one is killed at 250. Below this floor a worker can pass the
# nanny's threshold while it holds results but runs no task, which dask does not count against a
# task: the workers were then restarted for ever (a 2048^2 frame at 236 MiB ran past 300 s).
_FIRST_TASK_HEADROOM_MIB = 112.0
# what a reconstruction's worker imports before its first task runs
_WORKER_MODULES = ("distributed", "distributed.worker", "numpy", "scipy.ndimage", "numba", "tifffile",
                   "napari_vlfe.core.imaging.chunked", "napari_vlfe.core.imaging.series",
                   "napari_vlfe.core.io.ome_zarr")


def _proc_status() -> dict[str, float]:
    values = {}
    with open("/proc/self/status") as status:
        for line in status:
            key, _, rest = line.partition(":")
            if key in ("VmRSS", "VmHWM"):
                values[key] = float(rest.split()[0]) / 1024.0  # kB
    return values


def process_memory_mib() -> tuple[float, float]:
    """(resident set now, peak resident set), MiB.

    On Linux the peak is the kernel's high-water mark of this process's memory (``VmHWM``): reset
    by :func:`reset_peak_memory`, and not inherited from the process that started this one (as
    ``getrusage``'s ``ru_maxrss`` is, across fork and exec: a dask worker would report its nanny's
    parent).
    """
    try:
        status = _proc_status()
        return status["VmRSS"], status["VmHWM"]
    except (OSError, KeyError):
        import psutil

        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        peak = peak / _MIB if sys.platform == "darwin" else peak / 1024.0  # bytes on macOS, KiB elsewhere
        return float(psutil.Process().memory_info().rss / _MIB), float(peak)


def reset_peak_memory() -> bool:
    """Reset the peak resident set to the current one (Linux, ``/proc/self/clear_refs``); False where
    the system does not allow it."""
    try:
        with open("/proc/self/clear_refs", "w") as refs:
            refs.write("5")
        return True
    except OSError:
        return False


def worker_memory_mib(client) -> dict[str, tuple[float, float]]:
    """Per worker address: (resident set now, peak resident set), MiB."""
    return client.run(process_memory_mib)


def _written(dask_worker=None) -> float:
    metrics = getattr(getattr(dask_worker, "data", None), "cumulative_metrics", None)  # a dict: spilling off
    return float(metrics.get(("disk-write", "bytes"), 0.0)) / _MIB if metrics is not None else 0.0


def worker_spilled_mib(client) -> dict[str, float]:
    """Per worker address: what it has written to disk so far by spilling, MiB (0 with spilling off).

    A spilling storm -- the same blocks written again and again because the worker's resident set
    stays above its spill threshold -- shows as far more written than the data the graph holds.
    """
    return client.run(_written)


def current_client(client=None):
    """``client``, else the ``dask.distributed`` client this process made current (dask's default
    scheduler then), else None (the threaded scheduler). Graphs that scatter data and persist
    iterations are built for the client they run on, so an active client is named, not guessed."""
    if client is not None:
        return client
    try:
        from distributed import default_client
    except ImportError:
        return None
    try:
        return default_client()
    except ValueError:  # no client in this process
        return None


def persist_and_wait(collection, client=None):
    """Persist ``collection`` (on ``client`` if given) and, on a cluster, wait until it is computed.

    Iterations rebind a persisted collection to the next one, which names the previous one's keys.
    The client drops the previous futures at once, while it may still be sending the graph that
    reads them, and a key the scheduler releases before that graph arrives is lost ("lost
    dependencies", seen intermittently here). Waiting first keeps them until nothing needs them.
    """
    if client is None:
        return collection.persist()
    from distributed import wait

    result = client.persist(collection)
    wait(result)
    return result


def scattered_array(array, client=None, keep: list | None = None, row_starts=None):
    """``array`` as a dask array that does not embed numpy data in its graph.

    A dask array is returned as it is. On a cluster a numpy array is scattered (without content
    hashing: equal frames are still separate data), whole or, given ``row_starts`` (increasing, the
    first 0), in blocks of rows ``row_starts[i]:row_starts[i + 1]`` spread over the workers, and the
    futures are appended to ``keep``: a graph names a scattered future by key only, so the caller
    holds them until what reads them is computed. On the threaded scheduler (one process, shared
    memory) the array is wrapped as one chunk.
    """
    import dask.array as da
    import numpy as np

    if array is None or isinstance(array, da.Array):
        return array
    array = np.asarray(array)
    if client is None:
        return da.from_array(array, chunks=-1)
    starts = [0] if row_starts is None else [int(r) for r in row_starts]
    if starts[0] != 0 or any(b <= a for a, b in zip(starts, starts[1:])) or starts[-1] >= max(array.shape[0], 1):
        raise ValueError(f"row_starts must increase from 0 within the {array.shape[0]} rows, got {row_starts!r}")
    bounds = [*starts, array.shape[0]]
    pieces = [np.ascontiguousarray(array[a:b]) for a, b in zip(bounds[:-1], bounds[1:])]
    futures = client.scatter(pieces, direct=True, hash=False)
    if keep is not None:
        keep.extend(futures)
    return da.concatenate([da.from_delayed(f, shape=p.shape, dtype=p.dtype) for f, p in zip(futures, pieces)])


def worker_rest_mib(modules: tuple[str, ...] = _WORKER_MODULES) -> float:
    """The resident set of a fresh interpreter that has imported ``modules`` (what a worker of this
    project's graphs holds at rest, MiB), measured in a subprocess (about 2 s)."""
    import subprocess

    code = ("import " + ", ".join(modules) + "\nfrom napari_vlfe.core.cluster import process_memory_mib\n"
            "print(process_memory_mib()[0])")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(done.stdout.strip().splitlines()[-1])


def local_cluster(n_workers: int, memory_limit: int | str | None = None, *, threads_per_worker: int = 1):
    """A ``distributed.LocalCluster`` of worker processes for this project's graphs.

    Parameters
    ----------
    n_workers : int
        Worker processes.
    memory_limit : int (bytes) or str, optional
        Each worker's limit; default dask's share of the machine's memory ("auto").

    Raises
    ------
    ValueError
        A limit below what a worker holds at rest plus the first tasks' headroom, over the nanny's
        termination fraction: every worker would be killed at once and restarted, over and over.
        The message names the minimum.

    Notes
    -----
    The workers neither spill nor pause (:data:`WORKER_MEMORY_POLICY`); the limit still terminates a
    worker that passes ``TERMINATE_FRACTION`` of it.
    """
    import dask
    import distributed
    from dask.utils import format_bytes, parse_bytes

    if memory_limit not in (None, "auto", 0):
        limit = parse_bytes(memory_limit) if isinstance(memory_limit, str) else int(memory_limit)
        rest = worker_rest_mib()
        minimum = (rest + _FIRST_TASK_HEADROOM_MIB) / TERMINATE_FRACTION * _MIB
        if limit < minimum:
            raise ValueError(f"a memory limit of {format_bytes(limit)} per worker is below what a worker needs "
                             f"before its first task: {rest:.0f} MiB at rest (the interpreter, numpy, scipy, "
                             f"numba, dask) and {_FIRST_TASK_HEADROOM_MIB:.0f} MiB for the kernels and buffers of its "
                             f"first tasks, under the "
                             f"{TERMINATE_FRACTION:.0%} at which dask restarts a worker: give at least "
                             f"{format_bytes(int(minimum))} (the work itself comes on top)")
    with dask.config.set(WORKER_MEMORY_POLICY):
        # the config travels to the worker processes as they start
        return distributed.LocalCluster(n_workers=n_workers, threads_per_worker=threads_per_worker, processes=True,
                                        memory_limit=memory_limit or "auto",
                                        # no dashboard; the scheduler's HTTP routes on a free port (None
                                        # would still bind 8787, another user's)
                                        dashboard_address=":0", scheduler_kwargs={"dashboard": False})
