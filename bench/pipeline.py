"""``dgp bench pipeline``: observation -> control latency through the real services at 20 Hz.

Starts the local stack (or uses ``--router``), drives a town01 episode with a remote agent
(``dgp``: observation -> perception -> goal-flow -> mpc; ``route-mpc``: goal set -> mpc), one
request every 50 ms of wall time, and reports the agent's round-trip latency and, from the
answering control's header, the median of every stage's timing (transport, queue, decode,
compute, encode per service). Models are whatever the services load (untrained ones say so in
their logs); latency does not depend on the weights.

Writes ``{"agent", "steps", "rate_hz", "p50_ms", "p99_ms", "deadline_misses", "stages_p50_ms"}``.
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from bench.timing import write_report

__all__ = ["main", "run"]


def run(
    agent_name: str = "dgp",
    steps: int = 400,
    rate_hz: float = 20.0,
    router: str | None = None,
    deadline_ms: float = 100.0,
) -> dict:
    """Drive ``steps`` paced requests through the stack and summarise the latencies."""
    from clients.harness.agents import EpisodeContext
    from clients.harness.factory import make_agent
    from clients.sim.env import SimEnv

    latencies, misses = [], 0
    stages: dict[str, list[float]] = defaultdict(list)
    with make_agent(agent_name, router=router, deadline_ms=deadline_ms, vehicle_id="bench") as agent:
        env = SimEnv("town01", 0, 0, render=agent.needs_camera)
        obs = env.reset()
        agent.reset(env, EpisodeContext("town01", 0, 0, episode_id="bench-pipeline", vehicle_id="bench"))
        period = 1.0 / rate_hz
        next_t = time.perf_counter()
        for step in range(steps + 20):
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
    lat = np.asarray(latencies)
    return {
        "agent": agent_name,
        "steps": int(len(lat)),
        "rate_hz": rate_hz,
        "p50_ms": float(np.percentile(lat, 50)),
        "p99_ms": float(np.percentile(lat, 99)),
        "deadline_ms": deadline_ms,
        "deadline_misses": misses,
        "stages_p50_ms": {k: float(np.median(v)) for k, v in sorted(stages.items())},
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="dgp bench pipeline", description=__doc__.split("\n\n")[0])
    p.add_argument("--agent", default="dgp", choices=("dgp", "route-mpc"))
    p.add_argument("--steps", type=int, default=400, help="timed requests (after 20 warm-up ones)")
    p.add_argument("--rate-hz", type=float, default=20.0)
    p.add_argument("--deadline-ms", type=float, default=100.0)
    p.add_argument(
        "--router", default=None, help="use this router and its services (default: start a local stack)"
    )
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    result = run(args.agent, args.steps, args.rate_hz, args.router, args.deadline_ms)
    write_report(result, args.json, echo=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
