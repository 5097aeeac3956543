"""Measure the expert autopilot on the built-in suites (the simulator's acceptance check).

Runs every ``(route, seed)`` episode of the chosen suites with rendering off and prints,
per suite, the success rate, collisions, lane invasions per km, mean episode length and
the simulator's own step time (actor updates + events + observation, excluding the expert)::

    python -m clients.sim.evaluate_expert --seeds 3                 # the four unseen suites
    python -m clients.sim.evaluate_expert --suites town01 --routes 20 --json results/expert.json

The acceptance bar is a success rate of at least 95 % on every suite.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

__all__ = ["main", "run_episode", "run_suite"]


def run_episode(suite: str, route_index: int, seed: int) -> dict:
    """One expert episode; returns its outcome and timings."""
    from clients.sim.env import SimEnv
    from clients.sim.expert import Expert

    env = SimEnv(suite, route_index, seed, render=False)
    obs = env.reset()
    expert = Expert(env)
    sim_s = 0.0
    while True:
        control = expert.act(obs)
        t0 = time.perf_counter()
        obs, info = env.step(control)
        sim_s += time.perf_counter() - t0
        if info.done:
            break
    return {
        "suite": suite,
        "route": route_index,
        "seed": seed,
        "reason": info.reason,
        "steps": info.step,
        "distance_m": info.distance_m,
        "collisions": info.collisions,
        "lane_invasions": info.lane_invasions,
        "sim_step_ms": 1e3 * sim_s / max(info.step, 1),
    }


def run_suite(suite: str, seeds: int, routes: int | None = None) -> list[dict]:
    """All episodes of ``suite``: its fixed routes (or ``routes`` sampled ones for ``town01``) x ``seeds``."""
    from clients.sim.suites import num_routes

    n = num_routes(suite) or (routes or 10)
    if routes is not None:
        n = min(n, routes) if num_routes(suite) else routes
    return [run_episode(suite, r, s) for s in range(seeds) for r in range(n)]


def summarise(records: list[dict]) -> dict:
    """Success rate, infractions per km and means over a list of episode records."""
    km = sum(r["distance_m"] for r in records) / 1000.0
    return {
        "episodes": len(records),
        "success_rate": float(np.mean([r["reason"] == "success" for r in records])),
        "collisions": int(sum(r["collisions"] for r in records)),
        "lane_invasions": int(sum(r["lane_invasions"] for r in records)),
        "infractions_per_km": (sum(r["collisions"] + r["lane_invasions"] for r in records) / km)
        if km
        else 0.0,
        "mean_steps": float(np.mean([r["steps"] for r in records])),
        "sim_step_ms": float(np.mean([r["sim_step_ms"] for r in records])),
        "failures": [
            f"r{r['route']} s{r['seed']}: {r['reason']}" for r in records if r["reason"] != "success"
        ],
    }


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point; exit status 1 when a suite misses the 95 % bar."""
    from clients.sim.suites import UNSEEN_SUITES

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--suites", nargs="+", default=list(UNSEEN_SUITES))
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument(
        "--routes", type=int, default=None, help="limit routes per suite (town01: how many to sample)"
    )
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    out, ok = {}, True
    for suite in args.suites:
        t0 = time.time()
        records = run_suite(suite, args.seeds, args.routes)
        s = summarise(records)
        s["wall_s"] = time.time() - t0
        out[suite] = {"summary": s, "episodes": records}
        ok &= s["success_rate"] >= 0.95
        print(
            f"{suite:15s} success {100 * s['success_rate']:5.1f} % ({s['episodes']} episodes)  collisions {s['collisions']}"
            f"  invasions/km {s['infractions_per_km']:.2f}  mean steps {s['mean_steps']:.0f}"
            f"  sim step {s['sim_step_ms']:.2f} ms  wall {s['wall_s']:.0f} s  {' '.join(s['failures'])}",
            flush=True,
        )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1))
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
