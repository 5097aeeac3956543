"""Timing helper shared by the latency benchmarks."""

from __future__ import annotations

import time
from collections.abc import Callable

__all__ = ["time_calls"]


def time_calls(fn: Callable[[int], object], repeats: int, warmup: int) -> dict[str, float]:
    """Wall time of ``fn(i)`` for ``i = 0..repeats-1`` after ``warmup`` calls: p50/p90/p99/mean [ms]."""
    import numpy as np

    for i in range(warmup):
        fn(i)
    times = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter()
        fn(i)
        times[i] = time.perf_counter() - t0
    ms = times * 1e3
    return {
        "p50_ms": float(np.percentile(ms, 50)),
        "p90_ms": float(np.percentile(ms, 90)),
        "p99_ms": float(np.percentile(ms, 99)),
        "mean_ms": float(ms.mean()),
    }
