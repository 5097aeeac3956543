"""Benchmark: our batched iLQR (services.mpc.ilqr) against mpc.pytorch on the same problems.

For each case (K goals, horizon N) the script draws K realistic goal-reaching problems, solves
the batch cold (zero initial controls) with both solvers, then re-evaluates *both* final control
sequences on the true dynamics (numpy explicit-Euler bicycle) with our objective
``J = (x_N - g)^T Q (x_N - g) + sum_k u_k^T R u_k`` and reports per-problem ratios
``J_ours / J_reference``.

Problems: a road that is straight or an arc of radius >= 25 m, placed at a random world pose;
the ego starts near its start (lateral offset within 1 m, heading error within 0.1 rad) at
0-12 m/s; the goal lies ``N * dt_s`` seconds ahead (the distance the mean of start and goal
speed covers, +-25 %), with a lateral offset within 3 m, speed 0-15 m/s and a heading error
within 0.15 rad of the road's.

Reference: ``mpc.MPC`` with the same explicit-Euler bicycle as a torch ``nn.Module`` (analytic
Jacobians, ``GradMethods.ANALYTIC``), float64, ``lqr_iter=50``, ``exit_unconverged=False``,
``verbose=0`` and otherwise its defaults, timed with torch's default thread count (reported) and,
as a second figure that is robust to CPU contention from other processes, with one thread. mpc.pytorch's horizon ``T`` counts states ``x_0..x_{T-1}``
and gives every step a control, so it runs with ``T = N + 1``: ``u_N`` only carries its own cost
and is discarded. Its cost ``sum_t 0.5 tau_t^T C_t tau_t + c_t^T tau_t`` over ``tau_t = [x_t, u_t]``
matches ``J`` up to the constant ``g^T Q g`` with ``C_t = blockdiag(0, 2R)`` for ``t < N``,
``C_N = blockdiag(2Q, 2R)``, ``c_N = [-2 Q g, 0]`` (terminal-only state cost).

Usage: ``python -m bench.mpc [--quick] [--json PATH] [--seed S] [--repeats R]`` (also
``dgp bench mpc``). Timings are wall-clock medians; ours excludes compilation (warm-up first).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np

from bench.timing import write_report
from services.core.types import wrap_angle
from services.mpc import ilqr
from services.mpc.reference import solve_reference

__all__ = ["main", "make_problems", "solve_reference"]

FULL_CASES = [(k, n) for k in (1, 16, 64, 256) for n in (20, 40)]
QUICK_CASES = [(64, 40)]


def make_problems(
    k: int, horizon: int, dt_s: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Draw ``k`` problems: initial states ``(k, 4)`` and goal states ``(k, 4)``.

    Each problem has its own road (straight with probability 1/3, else an arc of curvature
    within +-1/25 1/m) rotated and translated to a random world pose.
    """
    t_h = horizon * dt_s
    kappa = np.where(rng.random(k) < 1 / 3, 0.0, rng.uniform(-1 / 25, 1 / 25, k))
    d0 = rng.uniform(-1.0, 1.0, k)
    v0 = rng.uniform(0.0, 12.0, k)
    vg = rng.uniform(0.0, 15.0, k)
    s_goal = 0.5 * (v0 + vg) * t_h * rng.uniform(0.75, 1.25, k)
    d_goal = rng.uniform(-3.0, 3.0, k)

    def road(s: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        heading = kappa * s
        safe = np.where(kappa == 0.0, 1.0, kappa)
        cx = np.where(kappa == 0.0, s, np.sin(heading) / safe)
        cy = np.where(kappa == 0.0, 0.0, (1.0 - np.cos(heading)) / safe)
        return cx - d * np.sin(heading), cy + d * np.cos(heading), heading

    x0x, x0y, h0 = road(np.zeros(k), d0)
    gx, gy, hg = road(s_goal, d_goal)
    yaw0 = h0 + rng.uniform(-0.1, 0.1, k)
    yawg = hg + rng.uniform(-0.15, 0.15, k)
    # random world pose of each road
    theta = rng.uniform(-np.pi, np.pi, k)
    origin = rng.uniform(-200.0, 200.0, (k, 2))
    c, s = np.cos(theta), np.sin(theta)

    def world(px: np.ndarray, py: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return origin[:, 0] + c * px - s * py, origin[:, 1] + s * px + c * py

    wx0, wy0 = world(x0x, x0y)
    wgx, wgy = world(gx, gy)
    x0 = np.column_stack([wx0, wy0, v0, wrap_angle(yaw0 + theta)])
    goals = np.column_stack([wgx, wgy, vg, wrap_angle(yawg + theta)])
    return x0, goals


def _machine(cfg: ilqr.ILQRConfig) -> dict[str, Any]:
    import numba
    import torch

    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "numba": numba.__version__,
        "torch": torch.__version__,
        "torch_num_threads": torch.get_num_threads(),
        "ilqr_parallel": cfg.parallel,
        "load_average_1m_at_end": os.getloadavg()[0],
    }


def _parse_cases(text: str) -> list[tuple[int, int]]:
    cases = []
    for item in text.split(","):
        k, n = item.lower().split("x")
        cases.append((int(k), int(n)))
    return cases


def run_case(
    k: int, n: int, base: ilqr.ILQRConfig, rng: np.random.Generator, repeats: int, ref_repeats: int
) -> dict:
    """One case: the same batch through both solvers; timings and per-problem cost ratios."""
    cfg = replace(base, horizon=n)
    x0, goals = make_problems(k, n, cfg.dt_s, rng)
    ilqr.warmup(cfg)
    times = []
    sol = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        sol = ilqr.solve(x0, goals, cfg)
        times.append((time.perf_counter() - t0) * 1e3)
    assert sol is not None
    ref_times, warnings = [], 0
    ref_u = np.zeros((k, n, 2))
    for _ in range(ref_repeats):
        ref_u, ms, w = solve_reference(x0, sol.goals, cfg)
        ref_times.append(ms)
        warnings += w
    # Extra figure: torch's many small ops synchronise its threads, which collapses under CPU
    # contention; one thread is the load-robust comparison. (The main figure keeps torch's default.)
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        ref1_times = [solve_reference(x0, sol.goals, cfg)[1] for _ in range(ref_repeats)]
    finally:
        torch.set_num_threads(threads)
    # The other kernel (threads vs serial) last, so its worker threads cannot disturb the others.
    other_cfg = replace(cfg, parallel=not cfg.parallel)
    ilqr.warmup(other_cfg)
    other_times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        ilqr.solve(x0, goals, other_cfg)
        other_times.append((time.perf_counter() - t0) * 1e3)
    ours_cost = ilqr.objective(x0, goals, sol.controls, cfg)
    ref_cost = ilqr.objective(x0, goals, ref_u, cfg)
    ratio = ours_cost / ref_cost
    ours_ms, ref_ms = float(np.median(times)), float(np.median(ref_times))
    return {
        "K": k,
        "N": n,
        "ours_ms": ours_ms,
        "ours_parallel_ms" if not cfg.parallel else "ours_serial_ms": float(np.median(other_times)),
        "reference_ms": ref_ms,
        "speedup": ref_ms / ours_ms,
        "reference_1thread_ms": float(np.median(ref1_times)),
        "speedup_vs_1thread": float(np.median(ref1_times)) / ours_ms,
        "cost_ratio_median": float(np.median(ratio)),
        "cost_ratio_max": float(np.max(ratio)),
        "cost_ratio_min": float(np.min(ratio)),
        "ours_iterations_mean": float(np.mean(sol.iterations)),
        "ours_converged_fraction": float(np.mean(sol.converged)),
        "reference_unconverged_warnings": warnings,
        "repeats": repeats,
        "reference_repeats": ref_repeats,
    }


def main(argv: list[str] | None = None) -> int:
    """CLI entry point (``dgp bench mpc``); returns the process exit status."""
    parser = argparse.ArgumentParser(prog="dgp bench mpc", description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="only K=64, N=40 with one reference solve")
    parser.add_argument("--json", type=Path, default=None, help="write the results as JSON to this path")
    parser.add_argument("--seed", type=int, default=0, help="problem generator seed")
    parser.add_argument(
        "--repeats", type=int, default=None, help="timed solves of ours (default 20, quick 10)"
    )
    parser.add_argument("--cases", type=_parse_cases, default=None, help=argparse.SUPPRESS)  # e.g. 4x10,8x20
    args = parser.parse_args(argv)

    cases = args.cases or (QUICK_CASES if args.quick else FULL_CASES)
    repeats = args.repeats or (10 if args.quick else 20)
    ref_repeats = 1 if (args.quick or args.cases) else max(1, min(3, repeats))
    base = ilqr.ILQRConfig()
    rng = np.random.default_rng(args.seed)
    load_start = os.getloadavg()[0]
    results = []
    print(
        f"{'K':>4} {'N':>3} {'ours ms':>9} {'threads ms':>10} {'ref ms':>10} {'speedup':>8} "
        f"{'ref 1thr ms':>11} {'speedup':>8} {'ratio med':>10} {'ratio max':>10}"
    )
    for k, n in cases:
        row = run_case(k, n, base, rng, repeats, ref_repeats)
        results.append(row)
        other = row.get("ours_parallel_ms", row.get("ours_serial_ms"))
        print(
            f"{k:>4} {n:>3} {row['ours_ms']:>9.3f} {other:>10.3f} {row['reference_ms']:>10.1f} "
            f"{row['speedup']:>8.0f} {row['reference_1thread_ms']:>11.1f} {row['speedup_vs_1thread']:>8.0f} "
            f"{row['cost_ratio_median']:>10.6f} {row['cost_ratio_max']:>10.6f}",
            flush=True,
        )
    machine = _machine(base)
    machine["load_average_1m_at_start"] = load_start
    report = {"cases": results, "machine": machine, "config": asdict(base), "seed": args.seed}
    write_report(report, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
