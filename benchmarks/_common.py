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


def machine() -> str:
    return f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"
