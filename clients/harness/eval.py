"""``dgp eval``: CARNOVEL-lite evaluation of an agent on the built-in simulator.

Runs every (route, seed) episode of the chosen suites, writes one record per episode as it
finishes (``DIR/episodes/*.json``, with its diagnosis: failure step, cause, collision
geometry, stuck intervals, fail-safe streaks; a rerun skips finished episodes), then
``DIR/results.json``, ``DIR/summary.png``, ``DIR/report.md`` (results, failure causes, one line
per failed episode, deadline misses and latency), one GIF per suite
(``DIR/videos/<suite>.gif``, the first episode run of the suite in this invocation) and a clip
of the 6 s before the failure of every failed episode (``DIR/clips/<key>.gif``: the last 6 s, or the
stop and 5 s of standing when the car stopped for good), and prints the paper-style table.
``--parallel N`` drives N episodes at once as N vehicles (``<vehicle>-0`` ..) of the same
services, each lock-stepped to its own simulator; the records are those of a serial run up to
the non-determinism of remote agents (README, "Reproducibility").
``--no-video`` skips the GIFs and clips (report.md is still written); ``--report-only`` only
rewrites report.md from the episodes already in ``--out``.

Examples::

    dgp eval --suite carnovel-lite --agent expert --seeds 3 --out results/expert
    dgp eval --suite hills --agent route-mpc --seeds 1            # starts a local stack
    dgp eval --suite busy_town --agent route-mpc --router tcp/127.0.0.1:7447
    dgp eval --suite hills --agent cil --seeds 1                  # perception + cil services
    dgp eval --report-only --out results/expert                  # report.md, no episodes run
    dgp eval --agent dgp --seeds 3 --parallel 2                  # two episodes at a time, as two
                                                                 # vehicles of one stack
"""

from __future__ import annotations

import argparse
import json
import logging
import queue
import secrets
import signal
import sys
import threading
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from clients.harness.metrics import (
    EpisodeRecord,
    EpisodeStore,
    atomic_write_json,
    episode_key,
    format_table,
    summarise,
)
from clients.harness.report import write_report
from clients.harness.run_config import RunConfigError, check_model_versions, check_run_config

if TYPE_CHECKING:
    from clients.harness.agents import Agent
    from clients.harness.recorder import EpisodeRecorder

__all__ = ["main", "CARNOVEL_LITE", "AGENTS", "episode_plan"]

CARNOVEL_LITE = ("abnormal_turns", "busy_town", "hills", "roundabouts")
"""The unseen test suites of CARNOVEL-lite."""

AGENTS = {
    "expert": "privileged autopilot, in process (the upper bound)",
    "route-mpc": "goals from the route ahead at the target speed, planned by the mpc service over zenoh (no perception)",
    "cil": "conditional-imitation baseline over zenoh: observation -> perception -> cil (command regressed from the embedding) -> control",
    "dgp": "the full pipeline over zenoh: observation -> perception -> goal-flow -> mpc -> control",
}

log = logging.getLogger("dgp.eval")


def episode_plan(
    suites: list[str], seeds: int, seed_start: int, routes: list[int] | None
) -> list[tuple[str, int, int]]:
    """All ``(suite, route_index, seed)`` episodes, suite by suite, seed-major within a suite."""
    from clients.sim.suites import num_routes

    plan = []
    for suite in suites:
        n = num_routes(suite)
        indices = range(n) if routes is None else [r for r in routes if 0 <= r < n]
        for seed in range(seed_start, seed_start + seeds):
            plan.extend((suite, r, seed) for r in indices)
    return plan


def _parse(argv: list[str] | None) -> argparse.Namespace:
    from clients.sim.suites import SUITE_NAMES

    p = argparse.ArgumentParser(
        prog="dgp eval",
        description=__doc__.split("\n\n")[0],
        epilog="Agents: "
        + "; ".join(f"{k}: {v}" for k, v in AGENTS.items())
        + ".\n\nWrites to --out: episodes/<key>.json (one per episode, with its diagnosis), results.json,"
        " summary.png, report.md (results, failure causes, failed episodes, deadline misses and latency),"
        " videos/<suite>.gif and clips/<key>.gif (the 6 s before each failure).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    choices = ["carnovel-lite", *[s for s in SUITE_NAMES if s != "town01"]]
    p.add_argument(
        "--suite", default="carnovel-lite", choices=choices, help="a suite, or carnovel-lite for all four"
    )
    p.add_argument("--agent", default="expert", choices=sorted(AGENTS), help="agent to evaluate")
    p.add_argument("--seeds", type=int, default=3, help="seeds per route (M in 'M x N scenes')")
    p.add_argument("--seed-start", type=int, default=0, help="first seed")
    p.add_argument("--routes", type=int, nargs="*", default=None, help="only these route indices")
    p.add_argument("--out", type=Path, default=None, help="output folder (default results/eval-<agent>)")
    p.add_argument("--max-steps", type=int, default=None, help="step limit per episode (default: 1500)")
    p.add_argument(
        "--no-video",
        action="store_true",
        help="skip the per-suite GIFs and the failure clips (clips/<key>.gif)",
    )
    p.add_argument(
        "--report-only",
        action="store_true",
        help="only (re)write report.md from the episodes already in --out (for the agent of its"
        " results.json); runs nothing",
    )
    p.add_argument("--fresh", action="store_true", help="ignore finished episodes in --out and rerun them")
    p.add_argument(
        "--router",
        default=None,
        help="zenoh router endpoint for remote agents (default: start a local stack)",
    )
    p.add_argument("--deadline-ms", type=float, default=100.0, help="control deadline of remote agents [ms]")
    p.add_argument(
        "--tls-dir",
        default=None,
        metavar="DIR",
        help="the router is the secured bus (dgp up --secure): connect with the harness certificate "
        "of this dgp certs folder (with --router tls/...)",
    )
    p.add_argument(
        "--vehicle",
        default=None,
        help="vehicle id used on the bus (with --parallel N: <vehicle>-0 .. <vehicle>-<N-1>); default "
        "ego-<6 random hex digits>, so that two evaluations on one router never share a vehicle",
    )
    p.add_argument(
        "--parallel",
        type=int,
        default=1,
        help="episodes driven at once, as that many vehicles of the same services (default 1)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    if args.seeds < 1:
        p.error("--seeds must be >= 1")
    if args.parallel < 1:
        p.error("--parallel must be >= 1")
    if args.out is None:
        args.out = Path("results") / f"eval-{args.agent}"
    if args.vehicle is None:
        args.vehicle = f"ego-{secrets.token_hex(3)}"
    return args


def _write_results(out: Path, agent: str, records: list[EpisodeRecord]) -> dict:
    summaries = summarise(records)
    results = {
        "agent": agent,
        "suites": {
            name: {
                "success_rate": s.success_rate,
                "success_rate_std": s.success_rate_std,
                "infractions_per_km": s.infractions_per_km,
                "infractions_per_km_std": s.infractions_per_km_std,
                "distance_m": s.distance_m,
                "distance_m_std": s.distance_m_std,
                "episodes": s.episodes,
                "seeds": s.seeds,
                "collisions": s.collisions,
                "lane_invasions": s.lane_invasions,
                "deadline_misses": s.deadline_misses,
            }
            for name, s in summaries.items()
        },
    }
    atomic_write_json(out / "results.json", results)
    _plot(out / "summary.png", agent, summaries)
    return results


def _plot(path: Path, agent: str, summaries) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(summaries)
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.5))
    panels = (
        (
            "Success (%)",
            [100 * summaries[n].success_rate for n in names],
            [100 * summaries[n].success_rate_std for n in names],
        ),
        (
            "Infractions / km",
            [summaries[n].infractions_per_km for n in names],
            [summaries[n].infractions_per_km_std for n in names],
        ),
        (
            "Distance (m)",
            [summaries[n].distance_m for n in names],
            [summaries[n].distance_m_std for n in names],
        ),
    )
    for ax, (title, values, stds) in zip(axes, panels, strict=True):
        ax.bar(names, values, yerr=stds, capsize=3, color="#4a7ab5")
        ax.set_title(title)
        ax.tick_params(axis="x", rotation=30)
    fig.suptitle(f"CARNOVEL-lite — {agent} (mean ± std over seeds)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _report_only(args: argparse.Namespace) -> int:
    """``--report-only``: report.md from the episodes stored in ``--out``."""
    if not (args.out / "episodes").is_dir():
        print(f"dgp eval: {args.out} has no episodes/ folder", file=sys.stderr)
        return 1
    try:
        path = write_report(args.out)
    except ValueError as exc:
        print(f"dgp eval: {exc}", file=sys.stderr)
        return 1
    print(f"report: {path}")
    return 0


_Episode = tuple[str, int, int]
"""One planned episode: ``(suite, route_index, seed)``."""


def main(argv: list[str] | None = None) -> int:
    args = _parse(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if args.report_only:
        return _report_only(args)
    from tqdm import tqdm

    from clients.harness.factory import make_agents
    from services.runtime.bus import BusError

    suites = list(CARNOVEL_LITE) if args.suite == "carnovel-lite" else [args.suite]
    plan = episode_plan(suites, args.seeds, args.seed_start, args.routes)
    store = EpisodeStore(args.out)
    try:
        check_run_config(
            args.out,
            {"agent": args.agent, "deadline_ms": args.deadline_ms, "max_steps": args.max_steps},
            fresh=args.fresh,
        )
    except RunConfigError as exc:
        print(f"dgp eval: {exc}", file=sys.stderr)
        return 2
    todo = _episodes_to_do(args, plan, store)
    driver = _EpisodeDriver(args.out, store, max_steps=args.max_steps, video=not args.no_video)
    parallel = min(args.parallel, max(len(todo), 1))
    vehicles = [args.vehicle] if parallel == 1 else [f"{args.vehicle}-{i}" for i in range(parallel)]
    previous_sigterm = _sigterm_as_interrupt()
    try:
        with make_agents(
            args.agent, vehicles, router=args.router, deadline_ms=args.deadline_ms, tls_dir=args.tls_dir
        ) as agents:
            _settle_heap(todo, render=agents[0].needs_camera or driver.video)
            bar = tqdm(total=len(todo), unit="ep", disable=args.quiet, dynamic_ncols=True)
            if parallel == 1:
                _drive_serially(driver, agents[0], vehicles[0], todo, bar)
            else:
                _drive_in_parallel(driver, agents, vehicles, todo, bar)
            bar.close()
    except (RunConfigError, BusError) as exc:
        print(f"dgp eval: {exc}", file=sys.stderr)
        return 2
    finally:
        if previous_sigterm is not None:
            signal.signal(signal.SIGTERM, previous_sigterm)
    return _write_outputs(args, plan, store)


def _settle_heap(todo: list[_Episode], *, render: bool) -> None:
    """Build the town (and, with ``render``, the rasters) of every suite in ``todo`` once, then
    collect and freeze the heap (:func:`services.runtime.heap.settle_heap`): the towns are cached
    for the process, and a full garbage collection walking them (45-65 ms here) while a control
    is on its way would be a deadline miss. Episodes then allocate little the collector tracks."""
    from clients.sim.env import SimEnv
    from services.runtime.heap import settle_heap

    first: dict[str, tuple[int, int]] = {}
    for suite, route, seed in todo:
        first.setdefault(suite, (route, seed))
    for suite, (route, seed) in first.items():
        SimEnv(suite, route, seed, render=render, max_steps=1).reset()
    settle_heap("dgp eval")


def _sigterm_as_interrupt() -> Any:
    """Make SIGTERM raise KeyboardInterrupt (as Ctrl-C does), so that a terminated eval unwinds
    and stops the local stack it started; the previous handler, or ``None`` off the main thread
    (where no handler can be set: the drills call :func:`main` from threads)."""
    if threading.current_thread() is not threading.main_thread():
        return None

    def interrupt(_signum: int, _frame: Any) -> None:
        raise KeyboardInterrupt("SIGTERM")

    return signal.signal(signal.SIGTERM, interrupt)


def _episodes_to_do(args: argparse.Namespace, plan: list[_Episode], store: EpisodeStore) -> list[_Episode]:
    """The planned episodes not yet finished in ``--out`` (all of them with ``--fresh``); prints the counts."""
    done = set() if args.fresh else {(r.suite, r.route_index, r.seed) for r in store.load_all(args.agent)}
    todo = [e for e in plan if e not in done]
    print(
        f"dgp eval: agent {args.agent}, {len(plan)} episodes ({len(plan) - len(todo)} already done) -> {args.out}"
    )
    return todo


@dataclass
class _EpisodeDriver:
    """Drives single episodes and stores each record, per-suite GIF and failure clip (shared by threads)."""

    out: Path
    store: EpisodeStore
    max_steps: int | None
    video: bool
    recorded: set[str] = field(default_factory=set)
    """Suites whose GIF an episode has claimed."""
    lock: threading.Lock = field(default_factory=threading.Lock)

    def drive(self, agent: Agent, vehicle_id: str, suite: str, route: int, seed: int) -> EpisodeRecord:
        """One episode with one agent; the per-suite GIF goes to the first episode of a suite."""
        from clients.harness.episode import Hooks, run_episode

        clip_path = self.out / "clips" / f"{episode_key(suite, route, seed)}.gif"
        clip_path.unlink(missing_ok=True)  # a stale clip of an earlier run of this episode
        recorder, clip = self._recorders(suite)
        record = run_episode(
            suite,
            route,
            seed,
            agent,
            max_steps=self.max_steps,
            hook=Hooks(recorder, clip) if clip is not None else None,
            vehicle_id=vehicle_id,
        )
        with self.lock:
            check_model_versions(self.out, record.model_versions)  # raises: nothing mixed is stored
        self.store.write(record)
        if recorder is not None and recorder.save_gif(self.out / "videos" / f"{suite}.gif") is None:
            with self.lock:
                self.recorded.discard(suite)
        if clip is not None and not record.success:
            clip.save_gif(clip_path, failure_step=record.failure_step)
        return record

    def _recorders(self, suite: str) -> tuple[EpisodeRecorder | None, EpisodeRecorder | None]:
        """``(suite GIF recorder, failure clip)``: the GIF only for the suite's first episode, none without video."""
        from clients.harness.recorder import EpisodeRecorder

        recorder = clip = None
        if self.video:
            clip = EpisodeRecorder.clip()
            with self.lock:
                if suite not in self.recorded:
                    self.recorded.add(suite)  # claimed; released if the GIF is not written
                    recorder = EpisodeRecorder()
        return recorder, clip


def _advance(bar, record: EpisodeRecord) -> None:
    """Advance the progress bar by one finished episode, showing its termination and distance [km]."""
    bar.set_postfix(last=record.termination, km=f"{record.distance_m / 1000:.2f}")
    bar.update()


def _drive_serially(driver: _EpisodeDriver, agent: Agent, vehicle_id: str, todo: list[_Episode], bar) -> None:
    """Drive the ``todo`` episodes one after the other with one agent."""
    for suite, route, seed in todo:
        bar.set_description(f"{suite} r{route} s{seed}")
        _advance(bar, driver.drive(agent, vehicle_id, suite, route, seed))


def _drive_in_parallel(
    driver: _EpisodeDriver, agents: list[Agent], vehicles: list[str], todo: list[_Episode], bar
) -> None:
    """Drive the ``todo`` episodes on one thread per agent; a RunConfigError cancels the ones not started."""
    free: queue.Queue = queue.Queue()
    for pair in zip(agents, vehicles, strict=True):
        free.put(pair)

    def job(suite: str, route: int, seed: int) -> EpisodeRecord:
        """One episode with the next free ``(agent, vehicle)`` pair, given back afterwards."""
        agent, vehicle_id = free.get()
        try:
            return driver.drive(agent, vehicle_id, suite, route, seed)
        finally:
            free.put((agent, vehicle_id))

    with ThreadPoolExecutor(max_workers=len(vehicles), thread_name_prefix="episode") as pool:
        futures = {pool.submit(job, *e): e for e in todo}
        for future in as_completed(futures):
            suite, route, seed = futures[future]
            try:
                record = future.result()
            except RunConfigError:
                for pending in futures:
                    pending.cancel()
                raise
            bar.set_description(f"{suite} r{route} s{seed}")
            _advance(bar, record)


def _write_outputs(args: argparse.Namespace, plan: list[_Episode], store: EpisodeStore) -> int:
    """results.json, summary.png and report.md of the planned episodes in ``--out``, and the table; exit code."""
    wanted = {(s, r, sd) for s, r, sd in plan}
    stored = [
        r
        for r in store.load_all(agent=args.agent, infrastructure=True)
        if (r.suite, r.route_index, r.seed) in wanted
    ]
    records = [r for r in stored if r.counted]
    broken = [r.key for r in stored if not r.counted]
    if broken:
        _warn_uncounted(broken)
    if not records:
        print("dgp eval: no episodes finished", file=sys.stderr)
        return 1
    results = _write_results(args.out, args.agent, records)
    report = write_report(args.out, args.agent, records)
    print(format_table(args.agent, summarise(records)))
    print(f"results: {args.out / 'results.json'}; report: {report}")
    log.debug(json.dumps(results))
    return 0


def _warn_uncounted(broken: list[str]) -> None:
    """Tell (on stderr) which episodes an infrastructure failure ended, so they are not counted."""
    from clients.harness.episode import INFRASTRUCTURE_STREAK_STEPS

    print(
        f"dgp eval: {len(broken)} episode(s) ended by an infrastructure failure (no control for "
        f"{INFRASTRUCTURE_STREAK_STEPS} steps in a row: a service down or hung) and are not "
        f"counted; run the same command again to drive them: "
        f"{', '.join(broken[:10])}{' ...' if len(broken) > 10 else ''}",
        file=sys.stderr,
    )


if __name__ == "__main__":
    raise SystemExit(main())
