"""``dgp bench sim``: simulator steps per second with the camera on, in a busy scene.

Times :meth:`clients.sim.env.SimEnv.step` (actor updates, events, observation and the camera
frame) on a ``busy_town`` route, the ego driven by the expert (the expert's own time is
excluded). One process, so one core does the work.

Writes ``{"steps_per_s", "step_ms_p50", "step_ms_p99", "vehicles", "pedestrians", "camera",
"render", "steps"}``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from bench.timing import write_report

__all__ = ["main", "run"]


def run(
    suite: str = "busy_town", route_index: int = 0, seed: int = 0, steps: int = 600, render: bool = True
) -> dict:
    """Step one episode for ``steps`` steps (restarting it if it ends) and time each step."""
    from clients.sim.env import SimEnv
    from clients.sim.expert import Expert

    env = SimEnv(suite, route_index, seed, render=render)
    obs = env.reset()
    expert = Expert(env)
    pv = env.privileged()
    vehicles, pedestrians = int(pv.traffic.n), int(pv.pedestrians.n)
    for _ in range(20):  # warm-up: compile kernels, fill caches
        obs, info = env.step(expert.act(obs))
    times = []
    for _ in range(steps):
        control = expert.act(obs)
        t0 = time.perf_counter()
        obs, info = env.step(control)
        times.append(time.perf_counter() - t0)
        if info.done:
            obs = env.reset()
            expert = Expert(env)
    t = np.asarray(times)
    cam = env.camera
    return {
        "steps_per_s": float(len(t) / t.sum()),
        "step_ms_p50": float(np.percentile(t, 50) * 1e3),
        "step_ms_p99": float(np.percentile(t, 99) * 1e3),
        "vehicles": vehicles,
        "pedestrians": pedestrians,
        "camera": f"{cam.height_px}x{cam.width_px}" if render else "off",
        "render": render,
        "steps": int(len(t)),
        "suite": suite,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="dgp bench sim", description=__doc__.split("\n\n")[0])
    p.add_argument("--json", type=Path, default=None, help="write the result here")
    p.add_argument("--steps", type=int, default=600, help="timed steps")
    p.add_argument("--suite", default="busy_town")
    p.add_argument("--route", type=int, default=0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-render", action="store_true", help="camera off (actors and events only)")
    args = p.parse_args(argv)
    result = run(args.suite, args.route, args.seed, args.steps, render=not args.no_render)
    write_report(result, args.json, echo=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
