"""Run one episode: reset the simulator, ask the agent each step, apply its command.

The runner never waits on the agent itself: remote agents enforce their own deadline and
answer with the fail-safe brake (``AgentStep.fail_safe``) when it passes; the runner counts
those steps. An exception raised by an agent ends the episode with ``termination="error"``
(recorded, not hidden) and the evaluation goes on with the next episode.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

import numpy as np

from clients.harness.agents import Agent, AgentStep, EpisodeContext
from clients.harness.metrics import EpisodeRecord, episode_key

__all__ = ["run_episode", "StepHook"]

log = logging.getLogger(__name__)

StepHook = Callable[[object, object, AgentStep], None]
"""Called after each agent answer with ``(env, obs, agent_step)`` (e.g. a video recorder)."""


def run_episode(
    suite: str,
    route_index: int,
    seed: int,
    agent: Agent,
    *,
    render: bool | None = None,
    max_steps: int | None = None,
    hook: StepHook | None = None,
    vehicle_id: str = "ego",
) -> EpisodeRecord:
    """Drive ``agent`` through episode ``(suite, route_index, seed)`` and return its record.

    Args:
        render: render camera frames (default: when the agent needs them or a hook is set).
        max_steps: step limit (default: the suite's, 1500).
        hook: per-step callback for recording.
    """
    from clients.sim.env import SimEnv

    if render is None:
        render = agent.needs_camera or hook is not None
    env = SimEnv(suite, route_index, seed, render=render, max_steps=max_steps)
    obs = env.reset()
    context = EpisodeContext(
        suite=suite,
        route_index=route_index,
        seed=seed,
        episode_id=episode_key(suite, route_index, seed),
        vehicle_id=vehicle_id,
    )
    agent.reset(env, context)
    latencies: list[float] = []
    misses = 0
    steps = 0
    termination = "timeout"
    info = None
    started = time.perf_counter()
    try:
        while True:
            answer = agent.act(obs)
            latencies.append(answer.latency_ms)
            misses += int(answer.fail_safe)
            if hook is not None:
                hook(env, obs, answer)
            obs, info = env.step(answer.control)
            steps += 1
            if info.done:
                termination = info.reason
                break
    except Exception:
        log.exception("episode %s/%d/%d ended by an agent error", suite, route_index, seed)
        termination = "error"
    lat = np.asarray(latencies) if latencies else np.zeros(1)
    measured = bool(np.any(lat > 0))
    return EpisodeRecord(
        suite=suite,
        route_index=route_index,
        seed=seed,
        agent=agent.name,
        success=termination == "success",
        termination=termination,
        collisions=info.collisions if info else 0,
        lane_invasions=info.lane_invasions if info else 0,
        distance_m=float(info.distance_m) if info else 0.0,
        steps=steps,
        deadline_misses=misses,
        wall_time_s=time.perf_counter() - started,
        latency_p50_ms=float(np.percentile(lat, 50)) if measured else None,
        latency_p99_ms=float(np.percentile(lat, 99)) if measured else None,
    )
