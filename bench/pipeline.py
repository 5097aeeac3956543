"""``dgp bench pipeline``: observation -> control latency through the real services at 20 Hz.

Starts the local stack (or uses ``--router``), drives town01 episodes with a remote agent
(``dgp``: observation -> perception -> goal-flow -> mpc; ``route-mpc``: goal set -> mpc), one
request every 50 ms of wall time per vehicle, and reports the agent's round-trip latency and,
from the answering control's header, the median of every stage's timing (transport, queue,
decode, compute, encode per service). Models are whatever the services load (untrained ones say
so in their logs); latency does not depend on the weights.

``--vehicles 1,2,4,8`` repeats the measurement with N vehicles at once (one thread, simulator and
agent each, all on the same services): the services then serve N vehicles per 50 ms, and the
report gives, per N, the latency over all vehicles' requests, the deadline misses and the
throughput in vehicle-steps per second of wall time (N x 20 Hz when the stack keeps up).

``--reference-solver mpc-pytorch`` then drives one vehicle through a second local stack whose
mpc plans with the paper's solver (``DGP_MPC_SOLVER=mpc-pytorch``, :mod:`services.mpc.reference`)
and reports ``reference`` and the ratios of the end-to-end and mpc-compute medians.

Writes ``{"agent", "cpu", "perception_precision", "runs": [{"vehicles", "steps", "rate_hz",
"p50_ms", "p99_ms", "deadline_misses", "throughput_vehicle_steps_per_s",
"on_time_vehicle_steps_per_s", "stages_p50_ms"}]}``
plus the first run's fields at the top level. ``perception_precision`` is the path the
perception settings of this environment resolve to (what a local stack started from it takes).
"""

from __future__ import annotations

import argparse
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from bench.timing import write_report

__all__ = ["main", "run", "run_vehicles"]


def _drive(
    agent, vehicle_id: str, seed: int, steps: int, rate_hz: float, out: dict, start: threading.Barrier
) -> None:
    """One vehicle: ``20 + steps`` paced requests on town01 (the first 20 untimed warm-up)."""
    from clients.harness.agents import EpisodeContext
    from clients.sim.env import SimEnv
    from services.runtime.heap import settle_heap

    env = SimEnv("town01", seed % 8, seed, render=agent.needs_camera)
    obs = env.reset()
    agent.reset(
        env, EpisodeContext("town01", seed % 8, seed, episode_id=f"bench-{vehicle_id}", vehicle_id=vehicle_id)
    )
    latencies, misses = [], 0
    stages: dict[str, list[float]] = defaultdict(list)
    period = 1.0 / rate_hz
    settle_heap(f"bench {vehicle_id}")  # as dgp eval does: no full collection over the town mid-request
    start.wait()
    next_t = time.perf_counter()
    t_timed = None
    for step in range(steps + 20):
        if step == 20:
            t_timed = time.perf_counter()
        answer = agent.act(obs)
        if step >= 20:  # the first requests warm up caches and compiled paths
            latencies.append(answer.latency_ms)
            misses += int(answer.fail_safe)
            if agent.last_control is not None:
                for t in agent.last_control.header.timings:
                    stages[t.stage].append(t.duration_ms)
        obs, info = env.step(answer.control)
        if info.done:
            obs = env.reset()
        next_t += period
        time.sleep(max(0.0, next_t - time.perf_counter()))
    out.update(
        latencies=latencies, misses=misses, stages=stages, seconds=time.perf_counter() - (t_timed or 0.0)
    )


def run_vehicles(agents: list, steps: int, rate_hz: float, deadline_ms: float) -> dict:
    """``len(agents)`` vehicles at once, each ``steps`` timed paced requests; the summary."""
    results: list[dict] = [{} for _ in agents]
    barrier = threading.Barrier(len(agents))
    threads = [
        threading.Thread(
            target=_drive,
            args=(agent, f"bench-{i}", i, steps, rate_hz, results[i], barrier),
            name=f"bench-vehicle-{i}",
        )
        for i, agent in enumerate(agents)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    missing = [i for i, r in enumerate(results) if "latencies" not in r]
    if missing:
        raise RuntimeError(f"vehicles {missing} did not finish (see the log)")
    lat = np.concatenate([r["latencies"] for r in results])
    stages: dict[str, list[float]] = defaultdict(list)
    for r in results:
        for k, v in r["stages"].items():
            stages[k].extend(v)
    wall_s = max(r["seconds"] for r in results)
    return {
        "vehicles": len(agents),
        "steps": int(len(lat)),
        "rate_hz": rate_hz,
        "p50_ms": float(np.percentile(lat, 50)),
        "p99_ms": float(np.percentile(lat, 99)),
        "deadline_ms": deadline_ms,
        "deadline_misses": int(sum(r["misses"] for r in results)),
        "throughput_vehicle_steps_per_s": round(len(lat) / wall_s, 2),
        "on_time_vehicle_steps_per_s": round((len(lat) - sum(r["misses"] for r in results)) / wall_s, 2),
        "stages_p50_ms": {k: float(np.median(v)) for k, v in sorted(stages.items())},
    }


def run(
    agent_name: str = "dgp",
    steps: int = 400,
    rate_hz: float = 20.0,
    router: str | None = None,
    deadline_ms: float = 100.0,
    vehicles: tuple[int, ...] = (1,),
    reference_solver: str | None = None,
) -> dict:
    """Drive ``steps`` paced requests per vehicle through one stack for each vehicle count; with
    ``reference_solver``, then the same single-vehicle run through a second local stack whose mpc
    plans with that solver (``DGP_MPC_SOLVER``), and the ratio of the latencies."""
    from clients.harness.factory import make_agents
    from services.perception.cpu import cpu_flags, cpu_model
    from services.perception.inference import resolve_precision
    from services.perception.int8 import DEFAULT_CALIBRATION
    from services.perception.service import PerceptionSettings
    from services.runtime.settings import load_settings

    flags = cpu_flags() or frozenset()
    features = sorted(
        f for f in flags if f in {"avx2", "avx512f", "avx512_vnni", "avx512_bf16", "amx_bf16", "avx_vnni"}
    )
    settings = load_settings("perception", PerceptionSettings)
    precision, reason = resolve_precision(
        settings.precision, settings.int8_calibration or DEFAULT_CALIBRATION
    )
    runs = []
    ids = [f"bench-{i}" for i in range(max(vehicles))]
    with make_agents(agent_name, ids, router=router, deadline_ms=deadline_ms) as agents:
        for n in vehicles:
            runs.append(run_vehicles(agents[:n], steps, rate_hz, deadline_ms))
    report = {
        "agent": agent_name,
        "cpu": {"model": cpu_model(), "features": features},
        "perception_precision": {"path": precision, "reason": reason},
        **runs[0],
        "runs": runs,
    }
    if reference_solver:
        if router is not None:
            raise ValueError("--reference-solver starts its own stack: it cannot be used with --router")
        import os

        saved = os.environ.get("DGP_MPC_SOLVER")
        os.environ["DGP_MPC_SOLVER"] = reference_solver
        try:
            with make_agents(agent_name, ids[:1], deadline_ms=deadline_ms, start_timeout_s=180.0) as agents:
                reference = run_vehicles(agents, steps, rate_hz, deadline_ms)
        finally:
            if saved is None:
                os.environ.pop("DGP_MPC_SOLVER", None)
            else:
                os.environ["DGP_MPC_SOLVER"] = saved
        report["reference"] = {"solver": reference_solver, **reference}
        report["ratio_p50_reference_over_ours"] = round(reference["p50_ms"] / runs[0]["p50_ms"], 2)
        mpc_ours = runs[0]["stages_p50_ms"].get("mpc/compute")
        mpc_ref = reference["stages_p50_ms"].get("mpc/compute")
        if mpc_ours and mpc_ref:
            report["ratio_mpc_compute_p50_reference_over_ours"] = round(mpc_ref / mpc_ours, 2)
    return report


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="dgp bench pipeline", description=__doc__.split("\n\n")[0])
    p.add_argument("--agent", default="dgp", choices=("dgp", "route-mpc"))
    p.add_argument(
        "--steps", type=int, default=400, help="timed requests per vehicle (after 20 warm-up ones)"
    )
    p.add_argument("--rate-hz", type=float, default=20.0)
    p.add_argument("--deadline-ms", type=float, default=100.0)
    p.add_argument(
        "--vehicles",
        default="1",
        help="comma-separated vehicle counts, each measured in turn on the same stack (e.g. 1,2,4,8)",
    )
    p.add_argument(
        "--router", default=None, help="use this router and its services (default: start a local stack)"
    )
    p.add_argument(
        "--reference-solver",
        choices=("mpc-pytorch",),
        default=None,
        help="also run one vehicle through a second local stack whose mpc uses the paper's solver, "
        "and report the latency ratio",
    )
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    if args.reference_solver and args.router:
        p.error("--reference-solver starts its own stack; leave out --router")
    try:
        vehicles = tuple(int(v) for v in args.vehicles.split(","))
    except ValueError:
        p.error(f"--vehicles {args.vehicles!r}: comma-separated integers")
    if not vehicles or min(vehicles) < 1 or args.steps < 1:
        p.error("--vehicles counts and --steps must be >= 1")
    result = run(
        args.agent, args.steps, args.rate_hz, args.router, args.deadline_ms, vehicles, args.reference_solver
    )
    write_report(result, args.json, echo=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
