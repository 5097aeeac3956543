"""``dgp trace-suite``: many :func:`~clients.harness.trace.trace_episode` runs, in parallel, with a table.

An A/B of a planner setting or a model file needs the same episodes driven with and without it.
Through ``dgp eval`` that costs the whole bus and is perturbed by deadline misses on a slow CPU;
this drives every route of the chosen suites for ``--seeds`` seeds in process (``dgp trace``'s
pipeline: the services' own classes, no bus, no deadline), ``--jobs`` episodes at a time, one
process and one torch thread each. Each episode's summary is written to
``OUT/<suite>_r<route>_s<seed>.json``; a rerun skips the episodes already there (resume), and
refuses an ``OUT`` written with other settings. The settings are the ``--planner`` overrides,
``--max-steps``, ``--goals`` and the perception environment (``DGP_PERCEPTION_*``: precision,
occupancy file), recorded in ``OUT/settings.json``.

The table (printed, and written to ``OUT/summary.json``): per suite the success rate as mean ±
population std over the seeds (each seed's rate over that suite's routes), infractions/km
(:func:`clients.harness.metrics.infractions_per_km` of each seed, mean ± std: the definition of
``dgp eval``'s table), the collisions by the other party's kind and by motion, the lane
invasions, the timeouts and the other failures, and the fail-safe controls.

Example (seeds 50-51, two episodes at a time, then the same with a planner setting)::

    dgp trace-suite --seeds 2 --seed-start 50 --jobs 2 --out results/trace-s50
    dgp trace-suite --seeds 2 --seed-start 50 --jobs 2 --out results/trace-s50-m0 \\
        --planner front_margin_m=0
    DGP_PERCEPTION_OCCUPANCY=data/runs/occ/occupancy.safetensors \\
        dgp trace-suite --seeds 2 --seed-start 50 --out results/trace-s50-occ
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from clients.harness.trace import PlannerOverrides

__all__ = [
    "collision_mode",
    "die_with_parent",
    "episode_path",
    "main",
    "parse_episode",
    "plan_episodes",
    "summarise",
]

SUITE_GROUPS = {"carnovel-lite": ("abnormal_turns", "busy_town", "hills", "roundabouts")}
"""Names that stand for several suites."""


def plan_episodes(suites: Sequence[str], seeds: Sequence[int]) -> list[tuple[str, int, int]]:
    """Every ``(suite, route, seed)`` of ``suites`` x their routes x ``seeds``, seed-major (so
    that an interrupted run has whole seeds first)."""
    from clients.sim.suites import num_routes

    return [(s, r, seed) for seed in seeds for s in suites for r in range(num_routes(s))]


def parse_episode(text: str) -> tuple[str, int, int]:
    """``"busy_town:7:61"`` -> ``("busy_town", 7, 61)``; ``ValueError`` naming what is wrong."""
    from clients.sim.suites import SUITES, num_routes

    parts = text.split(":")
    if len(parts) != 3:
        raise ValueError(f"--episodes {text!r}: expected SUITE:ROUTE:SEED")
    suite, route, seed = parts
    if suite not in SUITES:
        raise ValueError(f"--episodes {text!r}: unknown suite {suite!r} (one of {sorted(SUITES)})")
    try:
        r, sd = int(route), int(seed)
    except ValueError:
        raise ValueError(f"--episodes {text!r}: ROUTE and SEED must be integers") from None
    if not 0 <= r < num_routes(suite):
        raise ValueError(f"--episodes {text!r}: route must be in [0, {num_routes(suite)})")
    return suite, r, sd


def episode_path(out: Path, suite: str, route: int, seed: int) -> Path:
    """Where the summary of one episode goes."""
    return out / f"{suite}_r{route:02d}_s{seed}.json"


def _settings(args: argparse.Namespace, overrides: PlannerOverrides) -> dict[str, Any]:
    env = {k: v for k, v in sorted(os.environ.items()) if k.startswith("DGP_PERCEPTION_")}
    return {"planner": overrides, "max_steps": args.max_steps, "goals": args.goals, "env": env}


def die_with_parent() -> None:
    """Worker initializer: on Linux, ask the kernel to send this process SIGTERM when its parent
    dies (``prctl(PR_SET_PDEATHSIG)``), so that a killed ``dgp trace-suite`` does not leave its
    workers driving episodes and writing summaries into ``--out`` (they once did, into the folder
    of a restarted run). Elsewhere, or if libc cannot be loaded, it does nothing."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes
    import signal

    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
    except OSError:
        return
    pr_set_pdeathsig = 1
    libc.prctl(pr_set_pdeathsig, int(signal.SIGTERM), 0, 0, 0)
    if os.getppid() == 1:  # the parent died before the call: nobody will send the signal
        os._exit(1)


def _run_one(job: tuple[str, int, int, int, int, PlannerOverrides, str]) -> dict[str, Any]:
    """Worker: trace one episode and write its summary atomically."""
    from clients.harness.metrics import atomic_write_json
    from clients.harness.trace import trace_episode

    suite, route, seed, max_steps, goals, overrides, out = job
    summary = trace_episode(
        suite, route, seed, max_steps=max_steps, num_goals=goals, planner_overrides=overrides
    )
    atomic_write_json(episode_path(Path(out), suite, route, seed), summary)
    return summary


MOVING_MPS = 0.5
"""Speed from which a party of a collision counts as moving [m/s]."""


def collision_mode(geometry: dict[str, Any] | None) -> str:
    """How a collision happened, from its geometry (:func:`clients.harness.diagnosis.collision_geometry`):
    ``"ego_stopped"`` (the ego below :data:`MOVING_MPS`: it was hit), ``"into_standing"`` (the ego
    moving, the other party not: it drove into it), ``"both_moving"``, or ``"unknown"`` (no
    geometry, e.g. a summary written before it was recorded)."""
    if not geometry:
        return "unknown"
    if float(geometry["ego_speed_mps"]) < MOVING_MPS:
        return "ego_stopped"
    if abs(float(geometry["other_speed_mps"])) < MOVING_MPS:
        return "into_standing"
    return "both_moving"


def summarise(summaries: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Per suite and over all: ``episodes``, ``successes``, ``success_mean`` / ``success_std``
    (population std over the seeds of each seed's success rate), ``collisions`` by the other
    party's kind (``collision_with``; ``"unknown"`` when empty), ``timeouts``, ``other`` failures
    by reason, ``fail_safe_steps``, ``held_blocked_steps`` / ``held_free_steps`` (steps below 0.5 m/s
    with / without ground truth in the corridor ahead; 0 for summaries written before these
    counts existed), ``held_mutual_steps`` (of the blocked ones, those while an NPC stood yielding
    to the ego), and ``collision_modes``: the collisions by motion, from the
    summaries' ``collision`` geometry (:func:`collision_mode`)."""

    from clients.harness.metrics import infractions_per_km

    def block(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
        by_seed: dict[int, list[dict[str, Any]]] = {}
        for r in rows:
            by_seed.setdefault(int(r["seed"]), []).append(r)
        rates = [float(np.mean([r["reason"] == "success" for r in v])) for _, v in sorted(by_seed.items())]
        per_km = [
            infractions_per_km(
                sum((r["reason"] == "collision") + len(r.get("lane_invasions") or []) for r in v),
                sum(float(r.get("distance_m", 0.0)) for r in v),
            )
            for _, v in sorted(by_seed.items())
        ]
        collisions: dict[str, int] = {}
        modes: dict[str, int] = {}
        other: dict[str, int] = {}
        for r in rows:
            if r["reason"] == "collision":
                for kind in r.get("collision_with") or ["unknown"]:
                    collisions[kind] = collisions.get(kind, 0) + 1
                mode = collision_mode(r.get("collision"))
                modes[mode] = modes.get(mode, 0) + 1
            elif r["reason"] not in ("success", "timeout"):
                other[r["reason"]] = other.get(r["reason"], 0) + 1
        return {
            "episodes": len(rows),
            "seeds": sorted(by_seed),
            "successes": sum(r["reason"] == "success" for r in rows),
            "success_mean": round(float(np.mean(rates)), 6) if rates else None,
            "success_std": round(float(np.std(rates)), 6) if rates else None,
            "collisions": dict(sorted(collisions.items())),
            "collision_episodes": sum(r["reason"] == "collision" for r in rows),
            "collision_modes": dict(sorted(modes.items())),
            "timeouts": sum(r["reason"] == "timeout" for r in rows),
            "other": dict(sorted(other.items())),
            "fail_safe_steps": int(sum(r.get("fail_safe_steps", 0) for r in rows)),
            "held_blocked_steps": int(sum(r.get("held_blocked_steps", 0) for r in rows)),
            "held_free_steps": int(sum(r.get("held_free_steps", 0) for r in rows)),
            "held_mutual_steps": int(sum(r.get("held_mutual_steps", 0) for r in rows)),
            "lane_invasions": int(sum(len(r.get("lane_invasions") or []) for r in rows)),
            "distance_km": round(sum(float(r.get("distance_m", 0.0)) for r in rows) / 1000.0, 3),
            "infractions_per_km_mean": round(float(np.mean(per_km)), 6) if per_km else None,
            "infractions_per_km_std": round(float(np.std(per_km)), 6) if per_km else None,
        }

    suites = sorted({r["suite"] for r in summaries})
    table = {s: block([r for r in summaries if r["suite"] == s]) for s in suites}
    table["all"] = block(summaries)
    return table


def format_table(table: dict[str, Any]) -> str:
    """The summary as a Markdown table."""
    lines = [
        "| suite | episodes | success (mean ± std over seeds) | infractions/km | collisions (by party) "
        "| collisions (by motion) | lane invasions | timeouts | other | fail-safe controls "
        "| held steps (blocked / free) | of the blocked: an NPC yields to the ego |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for suite, b in table.items():
        rate = (
            "—"
            if b["success_mean"] is None
            else f"{100 * b['success_mean']:.1f} ± {100 * b['success_std']:.1f} %"
        )
        coll = ", ".join(f"{n} {k}" for k, n in b["collisions"].items()) or "0"
        other = ", ".join(f"{n} {k}" for k, n in b["other"].items()) or "0"
        modes = ", ".join(f"{n} {k}" for k, n in b["collision_modes"].items()) or "0"
        per_km = (
            "—"
            if b.get("infractions_per_km_mean") is None
            else f"{b['infractions_per_km_mean']:.2f} ± {b['infractions_per_km_std']:.2f}"
        )
        lines.append(
            f"| {suite} | {b['episodes']} | {rate} | {per_km} | {b['collision_episodes']}: {coll} | {modes} "
            f"| {b.get('lane_invasions', 0)} | {b['timeouts']} | {other} | {b['fail_safe_steps']} "
            f"| {b.get('held_blocked_steps', 0)} / {b.get('held_free_steps', 0)} "
            f"| {b.get('held_mutual_steps', 0)} |"
        )
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    """The ``dgp trace-suite`` argument parser."""
    from clients.sim.suites import SUITES

    parser = argparse.ArgumentParser(
        prog="dgp trace-suite",
        description="Drive every route of the suites for several seeds with `dgp trace`'s in-process "
        "pipeline (no bus, no deadline), several episodes at a time; write one summary per episode and "
        "a success / failure table. Resumes. See clients/harness/trace_suite.py.",
    )
    parser.add_argument(
        "--suite",
        nargs="+",
        default=["carnovel-lite"],
        choices=sorted(SUITES) + sorted(SUITE_GROUPS),
        help="suites (default carnovel-lite: the four unseen ones)",
    )
    parser.add_argument("--seeds", type=int, default=1, help="seeds per route (default 1)")
    parser.add_argument("--seed-start", type=int, default=0, help="first seed (default 0)")
    parser.add_argument(
        "--jobs", type=int, default=2, help="episodes at a time, one process each (default 2)"
    )
    parser.add_argument("--out", type=Path, required=True, help="folder of the per-episode summaries")
    parser.add_argument("--max-steps", type=int, default=1500, help="step limit (default: 1500)")
    parser.add_argument("--goals", type=int, default=64, help="goal samples per step (default: 64)")
    parser.add_argument(
        "--planner",
        nargs="*",
        default=[],
        metavar="NAME=VALUE",
        help="override numeric PlannerConfig fields, or ILQRConfig ones as ilqr.NAME (tuples comma-separated: ilqr.q_diag=10,10,1,3)",
    )
    parser.add_argument(
        "--episodes",
        nargs="+",
        default=None,
        metavar="SUITE:ROUTE:SEED",
        help="drive only these episodes (e.g. busy_town:7:61), instead of every route of --suite for "
        "the --seeds; the table still covers the summaries of --suite in --out",
    )
    parser.add_argument(
        "--summarise-only", action="store_true", help="only print the table of the summaries in --out"
    )
    return parser


def _load(out: Path) -> list[dict[str, Any]]:
    rows = []
    for path in sorted(out.glob("*_r*_s*.json")):
        try:
            rows.append(json.loads(path.read_text()))
        except (OSError, json.JSONDecodeError) as exc:
            print(f"dgp trace-suite: skipping unreadable {path} ({exc})", file=sys.stderr)
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``dgp trace-suite``; returns the exit status."""
    from clients.harness.metrics import atomic_write_json
    from clients.harness.trace import parse_planner_overrides

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        overrides = parse_planner_overrides(args.planner)
    except ValueError as exc:
        parser.error(str(exc))
    if args.seeds < 1 or args.jobs < 1 or args.max_steps < 1 or args.goals < 1:
        parser.error("--seeds, --jobs, --max-steps and --goals must be positive")
    suites = list(dict.fromkeys(s for name in args.suite for s in SUITE_GROUPS.get(name, (name,))))
    named: list[tuple[str, int, int]] = []
    for item in args.episodes or []:
        try:
            named.append(parse_episode(item))
        except ValueError as exc:
            parser.error(str(exc))
    out: Path = args.out
    if not args.summarise_only:
        out.mkdir(parents=True, exist_ok=True)
        settings = _settings(args, overrides)
        settings_path = out / "settings.json"
        if settings_path.exists():
            stored = json.loads(settings_path.read_text())
            if stored != settings:
                print(
                    f"dgp trace-suite: {out} holds episodes of other settings ({stored}, now {settings}); "
                    "use another --out",
                    file=sys.stderr,
                )
                return 2
        else:
            atomic_write_json(settings_path, settings)
        seeds = range(args.seed_start, args.seed_start + args.seeds)
        wanted = plan_episodes(suites, seeds) if args.episodes is None else named
        todo = [e for e in wanted if not episode_path(out, *e).exists()]
        print(f"dgp trace-suite: {len(todo)} episodes to drive, {args.jobs} at a time", file=sys.stderr)
        jobs = [(s, r, seed, args.max_steps, args.goals, overrides, str(out)) for s, r, seed in todo]
        from tqdm import tqdm

        with ProcessPoolExecutor(
            max_workers=args.jobs, mp_context=get_context("spawn"), initializer=die_with_parent
        ) as pool:
            futures = [pool.submit(_run_one, job) for job in jobs]
            bar = tqdm(as_completed(futures), total=len(futures), unit="ep", dynamic_ncols=True)
            for future in bar:
                s = future.result()
                bar.set_postfix_str(f"{s['suite']} r{s['route']} s{s['seed']}: {s['reason']}")
    rows = [r for r in _load(out) if r["suite"] in suites]
    table = summarise(rows)
    if not args.summarise_only:
        atomic_write_json(out / "summary.json", table)
    print(format_table(table))
    return 0


if __name__ == "__main__":
    sys.exit(main())
