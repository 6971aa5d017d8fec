"""Memory of this process and of a ``dask.distributed`` cluster's workers, for limits and reports.

A worker's ``memory_limit`` counts its whole resident set, interpreter and libraries included, so
what a computation needs is measured above the process's resident set at rest: the working set.
"""

from __future__ import annotations

import resource
import sys

__all__ = ["current_client", "persist_and_wait", "scattered_array", "process_memory_mib", "reset_peak_memory", "worker_memory_mib", "worker_spilled_mib"]

_MIB = 2.0**20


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
