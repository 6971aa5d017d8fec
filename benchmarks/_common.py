"""Timing and memory helpers for the benchmarks (medians of repeats; traced peak memory)."""

from __future__ import annotations

import gc
import os
import platform
import statistics
import time
import tracemalloc
from pathlib import Path

DOCS = Path(__file__).resolve().parent.parent / "docs"


def measure(function, repeats: int = 3):
    """(result, median seconds of ``repeats`` runs, peak traced MB of one run).

    A first, untimed run warms up imports, caches and JIT compilation, so neither the times nor the
    memory include one-off start-up costs.
    """
    function()
    gc.collect()
    tracemalloc.start()
    start = time.perf_counter()
    result = function()
    times = [time.perf_counter() - start]
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    for _ in range(repeats - 1):
        gc.collect()
        start = time.perf_counter()
        result = function()
        times.append(time.perf_counter() - start)
    return result, statistics.median(times), peak / 1e6


def timed(function, repeats: int):
    """(result, median seconds of ``repeats`` runs), no warm-up run: the first run counts."""
    times, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = function()
        times.append(time.perf_counter() - start)
    return result, statistics.median(times)


def machine() -> str:
    return f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"


def bench_main(bench, description: str, quick_help: str, argv=None) -> None:
    """The command line of a benchmark that writes one doc: ``--docs``, ``--quick`` (``quick_help``
    says what it keeps) and ``--numba-threads``; ``bench(docs_path, quick=...)`` returns the path
    it wrote."""
    import argparse

    import numba

    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--docs", default="docs", help="output folder (default: docs)")
    parser.add_argument("--quick", action="store_true", help=quick_help)
    parser.add_argument("--numba-threads", type=int, default=0, help="numba threads (default: all cores)")
    args = parser.parse_args(argv)
    if args.numba_threads:
        numba.set_num_threads(args.numba_threads)
    print(f"wrote {bench(Path(args.docs), quick=args.quick)}")
