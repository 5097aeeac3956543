"""Benchmark: goal-flow sampling latency, K goals with log-probabilities for one context.

Measures ``GoalFlow.sample(context, K)`` (context encoder, folding the context into the flow,
K samples and their log-densities; batch of one context) on an **untrained** model with the
default :class:`~services.goal_flow.model.GoalFlowConfig` (weights at zuko's random
initialisation: the cost does not depend on the weights' values). Each timed call gets a
different context from a pool of 32 random embeddings; calls run under
``torch.inference_mode`` after a warm-up. For comparison the same model is also timed through
zuko's own distribution object (``flow(c).rsample_and_log_prob((K,))``).

Usage: ``python -m bench.goal_flow [--json PATH] [--num-goals 64] [--repeats 1000]
[--threads 1,2] [--flow maf|nsf]`` (also ``dgp bench goal-flow``). With several thread counts
each is measured and the fastest is reported at the top level. Budget (docs/design.md §3):
p50 <= 3 ms for K = 64.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
from pathlib import Path
from typing import Any

from bench.timing import parse_threads, time_calls, write_report

__all__ = ["main"]

BUDGET_P50_MS = 3.0
_CONTEXT_POOL = 32


def _measure(flow: str, k: int, threads: int, repeats: int, warmup: int, seed: int) -> dict[str, Any]:
    import torch

    from services.goal_flow.model import GoalFlow, GoalFlowConfig

    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    model = GoalFlow(GoalFlowConfig(flow=flow)).eval()
    contexts = torch.randn(_CONTEXT_POOL, model.config.context_dim)

    def ours(i: int) -> object:
        return model.sample(contexts[i % _CONTEXT_POOL], k)

    def zuko_reference(i: int) -> object:
        c = contexts[i % _CONTEXT_POOL]
        u, lp = model.flow(model.encode(c)).rsample_and_log_prob((k,))
        return model.normaliser.inverse(u), lp + model.normaliser.log_abs_det()

    with torch.inference_mode():
        conditioned = model.condition(contexts[0])
        full = time_calls(ours, repeats, warmup)
        condition = time_calls(lambda i: model.condition(contexts[i % _CONTEXT_POOL]), repeats, warmup)
        sample_only = time_calls(lambda i: conditioned.sample(k), repeats, warmup)
        reference = time_calls(zuko_reference, max(repeats // 4, 50), max(warmup // 4, 10))
    return {
        **{key: full[key] for key in ("p50_ms", "p90_ms", "p99_ms", "mean_ms")},
        "threads": threads,
        "condition_p50_ms": condition["p50_ms"],
        "sample_conditioned_p50_ms": sample_only["p50_ms"],
        "zuko_reference_p50_ms": reference["p50_ms"],
        "zuko_reference_p99_ms": reference["p99_ms"],
        "speedup_vs_zuko_p50": reference["p50_ms"] / full["p50_ms"],
        "model_version": model.model_version,
        "config": model.config.to_dict(),
    }


def main(argv: list[str] | None = None) -> int:
    """CLI entry point (``dgp bench goal-flow``); returns the process exit status."""
    parser = argparse.ArgumentParser(prog="dgp bench goal-flow", description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", type=Path, default=None, help="write the results as JSON to this path")
    parser.add_argument("--num-goals", type=int, default=64, help="goals K per context (default 64)")
    parser.add_argument("--repeats", type=int, default=1000, help="timed calls (default 1000)")
    parser.add_argument("--warmup", type=int, default=100, help="untimed calls first (default 100)")
    parser.add_argument(
        "--threads", type=parse_threads, default=[1], help="torch intra-op threads, e.g. 1 or 1,2 (default 1)"
    )
    parser.add_argument("--flow", choices=("maf", "nsf"), default="maf", help="flow type (default maf)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the weights and contexts")
    args = parser.parse_args(argv)
    if args.num_goals < 1 or args.repeats < 1 or args.warmup < 0:
        parser.error("--num-goals and --repeats must be >= 1, --warmup >= 0")

    import torch

    previous = torch.get_num_threads()
    try:
        runs = [
            _measure(args.flow, args.num_goals, t, args.repeats, args.warmup, args.seed) for t in args.threads
        ]
    finally:
        torch.set_num_threads(previous)
    for r in runs:
        print(
            f"flow={args.flow} K={args.num_goals} threads={r['threads']}: p50 {r['p50_ms']:.3f} ms, "
            f"p99 {r['p99_ms']:.3f} ms (condition {r['condition_p50_ms']:.3f}, sample "
            f"{r['sample_conditioned_p50_ms']:.3f}; zuko distribution path p50 {r['zuko_reference_p50_ms']:.3f})",
            flush=True,
        )
    best = min(runs, key=lambda r: r["p50_ms"])
    report = {
        "p50_ms": best["p50_ms"],
        "p99_ms": best["p99_ms"],
        "K": args.num_goals,
        "flow": args.flow,
        "threads": best["threads"],
        "torch": torch.__version__,
        "model": "untrained (zuko initialisation), default GoalFlowConfig",
        "budget_p50_ms": BUDGET_P50_MS,
        "within_budget": best["p50_ms"] <= BUDGET_P50_MS,
        "repeats": args.repeats,
        "warmup": args.warmup,
        "runs": runs,
        "machine": {
            "python": platform.python_version(),
            "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(),
        },
    }
    write_report(report, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
