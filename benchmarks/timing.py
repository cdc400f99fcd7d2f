"""Timing shared by the benchmark scripts (run as ``python benchmarks/NAME.py``, so this
folder is on the import path)."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable


def median_seconds(
    fn: Callable[[], object], repeats: int, clock: Callable[[], float] = time.perf_counter
) -> float:
    """Median seconds of one call of ``fn`` over ``repeats`` calls: wall time, or with
    ``clock=time.process_time`` the CPU of this process (all its threads)."""
    times = []
    for _ in range(repeats):
        t0 = clock()
        fn()
        times.append(clock() - t0)
    return statistics.median(times)
