"""Helpers shared by the benchmarks: the timing loop and the JSON report."""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = ["parse_threads", "time_calls", "write_report"]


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


def write_report(report: dict[str, Any], path: Path | None, *, echo: bool = False) -> None:
    """The benchmark's JSON report: printed to stdout when ``echo``, written to ``path`` (its
    folder created) when given; without ``echo``, a ``wrote PATH`` line says where it went."""
    text = json.dumps(report, indent=2)
    if echo:
        print(text)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text + "\n")
        if not echo:
            print(f"wrote {path}")


def parse_threads(text: str) -> list[int]:
    """``"1,2,4"`` -> ``[1, 2, 4]`` for a ``--threads`` option; ``ArgumentTypeError`` unless every
    value is a positive integer."""
    try:
        values = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"threads must be positive integers, got {text!r}") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"threads must be positive integers, got {text!r}")
    return values
