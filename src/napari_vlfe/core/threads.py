"""How many threads a call may use: one setting for BLAS, numba, scipy's FFTs and dask's local scheduler.

Lab machines are shared and dask workers run many tasks at once: a library that starts a thread per
core whatever else runs makes everybody slower. Measured on the GUV frame (wave mode, 2 cores, one
CPU-bound neighbour process): OpenBLAS's own threads made the deconvolution 3.5x slower than on the
quiet machine, one BLAS thread 1.4x (docs/threads.md). So:

* every public entry point that computes (``reconstruct``, the chunked and series reconstructions,
  ``compute_mask``, the CLI) runs inside :func:`thread_limits`;
* the default is :func:`default_threads`: the CPUs this process may use less those busy with other
  work right now, 1 inside a dask worker (dask runs one task per worker thread), or
  ``NAPARI_VLFE_THREADS``;
* the small batched matrix products of the wave model run with one BLAS thread always (OpenBLAS
  threads cost more than they gain there, quiet or busy); tasks that dask runs side by side run
  with one thread each (:func:`one_thread_per_task`).
"""

from __future__ import annotations

import contextlib
import contextvars
import functools
import operator
import os
import sys
import threading
from collections.abc import Callable
from typing import ParamSpec, TypeVar, overload

__all__ = ["THREADS_ENV", "available_cpus", "busy_cpus", "current_threads", "default_threads", "limits_threads",
           "one_thread_per_task",
           "single_blas_thread", "thread_limits", "check_threads"]

P = ParamSpec("P")
R = TypeVar("R")

#: Environment variable with the default number of threads (a positive integer)
THREADS_ENV = "NAPARI_VLFE_THREADS"

# the threads of the call running in this thread (a context variable: every thread, napari's
# workers and dask's included, starts without one and so with the default)
_current: contextvars.ContextVar[int | None] = contextvars.ContextVar("napari_vlfe_threads", default=None)
_controller = None
_controller_modules = 0
_controller_lock = threading.Lock()


def check_threads(threads, name: str = "threads") -> int | None:
    """``threads`` as a positive int, or None (the default); anything else raises, naming ``name``."""
    if threads is None:
        return None
    message = f"{name} must be a positive whole number of threads or None (the default), got {threads!r}"
    if isinstance(threads, bool):
        raise ValueError(message)
    try:
        value = operator.index(threads)
    except TypeError:
        raise ValueError(message) from None
    if value < 1:
        raise ValueError(message)
    return value


def available_cpus() -> int:
    """The CPUs this process may run on (its affinity mask, e.g. a container's or taskset's share)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not Linux
        return max(1, os.cpu_count() or 1)


def _own_running() -> int:
    """Threads of this process the kernel has runnable now (our own pools' workers, still spinning
    after a parallel region, are not somebody else's work)."""
    count = 0
    try:
        tasks = os.listdir("/proc/self/task")
    except OSError:
        return 1
    for task in tasks:
        try:
            with open(f"/proc/self/task/{task}/stat") as f:
                # the state follows the command name in parentheses, which may hold spaces
                state = f.read().rsplit(")", 1)[1].split()[0]
        except (OSError, IndexError):
            continue
        count += state == "R"
    return max(count, 1)


def busy_cpus() -> int:
    """CPUs busy with other work now: the kernel's count of runnable threads (``/proc/loadavg``),
    less this process's own. The median of a few readings 2 ms apart, so one short burst does not
    count; 0 where the count cannot be read (not Linux)."""
    import time

    readings = []
    for i in range(5):
        try:
            with open("/proc/loadavg") as f:
                running = int(f.read().split()[3].split("/")[0])
        except (OSError, ValueError, IndexError):
            return 0
        readings.append(max(0, running - _own_running()))
        if i < 4:
            time.sleep(0.002)
    return sorted(readings)[len(readings) // 2]


def _in_dask_worker() -> bool:
    # a dask worker has imported distributed already: importing it only to ask cost 0.4 s, on
    # the first mask of every session that never uses dask
    distributed = sys.modules.get("distributed")
    if distributed is None:
        return False
    try:
        distributed.get_worker()
    except ValueError:
        return False
    return True


def default_threads() -> int:
    """Threads a call uses when not told: ``NAPARI_VLFE_THREADS``; else 1 inside a dask worker (one
    thread per task: dask already runs a task per worker thread); else the available CPUs less the busy
    ones (:func:`available_cpus`, :func:`busy_cpus`), at least 1."""
    text = os.environ.get(THREADS_ENV, "").strip()
    if text:
        try:
            value = int(text)
        except ValueError:
            value = 0
        if value < 1:
            raise ValueError(f"{THREADS_ENV} must be a positive whole number of threads, got {text!r}")
        return value
    if _in_dask_worker():
        return 1
    return max(1, available_cpus() - busy_cpus())


def current_threads() -> int:
    """The threads of the call this thread runs (set by :func:`thread_limits`), else the default."""
    value = _current.get()
    return value if value is not None else default_threads()


def _blas():
    """threadpoolctl's view of the loaded BLAS and OpenMP libraries, built again after imports: a
    library loaded later (scipy's own OpenBLAS, on its first import) is otherwise never limited."""
    global _controller, _controller_modules
    with _controller_lock:
        if _controller is None or _controller_modules != len(sys.modules):
            from threadpoolctl import ThreadpoolController

            _controller = ThreadpoolController()
            _controller_modules = len(sys.modules)
        return _controller


@contextlib.contextmanager
def thread_limits(threads: int | None = None, *, blas: int | None = None):
    """Run the block with at most ``threads`` threads: numba's parallel loops (this thread's),
    scipy's FFTs (:func:`current_threads`), BLAS and OpenMP pools (threadpoolctl; ``blas`` threads if
    given, e.g. 1 where dask runs tasks side by side) and dask's local scheduler (``num_workers``).

    Parameters
    ----------
    threads : int, optional
        Default :func:`default_threads` (inside another ``thread_limits``: that one's).
    blas : int, optional
        BLAS threads; default ``threads``.

    Yields
    ------
    int
        The threads the block may use.
    """
    threads = check_threads(threads)
    blas = check_threads(blas, "blas")
    if threads is None:
        threads = _current.get() or default_threads()
    import dask
    import numba

    token = _current.set(threads)
    previous_numba = numba.get_num_threads()
    pool_size = numba.config.NUMBA_NUM_THREADS  # type: ignore[attr-defined]  # set at import from the environment
    numba.set_num_threads(max(1, min(threads, int(pool_size))))
    try:
        with _blas().limit(limits=blas or threads), dask.config.set(num_workers=threads):
            yield threads
    finally:
        numba.set_num_threads(previous_numba)
        _current.reset(token)


@contextlib.contextmanager
def single_blas_thread():
    """One BLAS thread for the block (small products, where OpenBLAS's threads cost more than they gain)."""
    with _blas().limit(limits=1, user_api="blas"):
        yield


def one_thread_per_task(function):
    """Decorate a function dask runs as a task: it runs with one numba and FFT thread (this thread's;
    BLAS pools are the process's and left to the caller: dask's worker processes start with one).

    numba is limited only where it is loaded: a task whose module uses numba has loaded it with
    that module, and a worker that never needs it is spared its ~100 MB (the tiled wave mode's
    memory bound depends on it)."""
    @functools.wraps(function)
    def run(*args, **kwargs):
        import sys

        numba = sys.modules.get("numba")
        token = _current.set(1)
        previous = numba.get_num_threads() if numba is not None else None
        if numba is not None:
            numba.set_num_threads(1)
        try:
            return function(*args, **kwargs)
        finally:
            if numba is not None:
                numba.set_num_threads(previous)
            _current.reset(token)

    return run


@overload
def limits_threads(function: Callable[P, R], *, blas: int | None = None) -> Callable[P, R]: ...


@overload
def limits_threads(function: None = None, *, blas: int | None = None) -> Callable[[Callable[P, R]], Callable[P, R]]: ...


def limits_threads(function=None, *, blas=None):
    """Decorate a public entry point with a ``threads`` parameter: its body runs inside
    :func:`thread_limits` (``blas`` as there: 1 for entry points that run dask tasks side by side).
    The signature (and its types) stay the function's."""
    import inspect

    def decorate(function):
        signature = inspect.signature(function)
        if "threads" not in signature.parameters:
            raise TypeError(f"{function.__name__} needs a threads parameter to be decorated with limits_threads")

        @functools.wraps(function)
        def run(*args, **kwargs):
            threads = signature.bind(*args, **kwargs).arguments.get("threads")
            with thread_limits(check_threads(threads), blas=blas):
                return function(*args, **kwargs)

        return run

    return decorate(function) if function is not None else decorate


def split_rows(function, n_rows: int, threads: int | None = None) -> None:
    """Run ``function(start, stop)`` over ``threads`` contiguous parts of ``range(n_rows)``, one thread
    each, with one BLAS thread: the batched small products of the wave model, parallel without
    OpenBLAS's own threads (which spin, and lose most on a busy machine). ``function`` writes its
    part of the result itself; the parts must not overlap."""
    count = current_threads() if threads is None else (check_threads(threads) or 1)
    parts = max(1, min(count, int(n_rows)))
    bounds = [n_rows * i // parts for i in range(parts + 1)]
    with single_blas_thread():
        if parts == 1:
            function(0, n_rows)
            return
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(max_workers=parts, thread_name_prefix="napari-vlfe-rows") as pool:
            for future in [pool.submit(function, a, b) for a, b in zip(bounds[:-1], bounds[1:])]:
                future.result()
