"""Run one episode: reset the simulator, ask the agent each step, apply its command.

The runner never waits on the agent itself: remote agents enforce their own deadline and
answer with the fail-safe brake (``AgentStep.fail_safe``) when it passes; the runner counts
those steps. An exception raised by an agent ends the episode with ``termination="error"``
(recorded, not hidden) and the evaluation goes on with the next episode.

Infrastructure failures. When the agent missed its deadline on ``infrastructure_streak_steps``
consecutive steps (:data:`INFRASTRUCTURE_STREAK_STEPS`, 2 s: no control at all, a service is
down, hung or unreachable), the episode ends there with ``termination="infrastructure"``. Such
a record says nothing about the agent's driving: :class:`clients.harness.metrics.EpisodeStore`
does not count it as done, so a resumed evaluation drives the episode again, and summaries leave
it out. Shorter runs of misses (an overloaded CPU) stay part of the episode and its diagnosis
(cause ``fail_safe`` when they dominate the failure).

Every episode is diagnosed as it runs (:class:`clients.harness.diagnosis.EpisodeDiagnosis`,
fed each step from the simulator's privileged state, which never reaches the agent): the
record carries the failure step, a primary cause, the collision geometry, lane-invasion
details, stuck intervals and fail-safe streaks.

Hooks: ``hook(env, obs, agent_step)`` is called after each agent answer, before the step is
applied; a hook with an ``on_end(env, obs)`` method is also called once when the episode ends
(with the final observation). A hook whose ``needs_camera`` attribute is False renders what it
needs itself, so it does not turn on per-step camera rendering.
"""

from __future__ import annotations

import logging
import secrets
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from clients.harness.agents import Agent, AgentStep, EpisodeContext
from clients.harness.diagnosis import EpisodeDiagnosis
from clients.harness.metrics import INFRASTRUCTURE, EpisodeRecord, episode_key

if TYPE_CHECKING:
    from clients.sim.env import Obs, SimEnv, StepInfo

INFRASTRUCTURE_STREAK_STEPS = 40
"""Consecutive deadline misses (2 s at 20 Hz) that end an episode as an infrastructure failure."""

__all__ = ["run_episode", "StepHook", "Hooks"]

log = logging.getLogger(__name__)

StepHook = Callable[[object, object, AgentStep], None]
"""Called after each agent answer with ``(env, obs, agent_step)`` (e.g. a video recorder)."""


class Hooks:
    """Several hooks called in order as one (``needs_camera`` if any of them needs it)."""

    def __init__(self, *hooks: StepHook | None) -> None:
        self.hooks = [h for h in hooks if h is not None]
        self.needs_camera = any(getattr(h, "needs_camera", True) for h in self.hooks)

    def __call__(self, env, obs, answer: AgentStep) -> None:
        for h in self.hooks:
            h(env, obs, answer)

    def on_end(self, env, obs) -> None:
        for h in self.hooks:
            end = getattr(h, "on_end", None)
            if end is not None:
                end(env, obs)


@dataclass
class _Progress:
    """An episode so far: latest observation and step info, steps, latencies [ms], deadline misses, streak."""

    obs: Obs
    info: StepInfo | None = None
    steps: int = 0
    misses: int = 0
    streak: int = 0
    latencies: list[float] = field(default_factory=list)

    def count_answer(self, answer: AgentStep) -> None:
        """Count one agent answer: its latency [ms], and whether it missed the deadline (fail-safe)."""
        self.latencies.append(answer.latency_ms)
        self.misses += int(answer.fail_safe)
        self.streak = self.streak + 1 if answer.fail_safe else 0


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
    infrastructure_streak_steps: int = INFRASTRUCTURE_STREAK_STEPS,
) -> EpisodeRecord:
    """Drive ``agent`` through episode ``(suite, route_index, seed)`` and return its record.

    Args:
        render: render camera frames every step (default: when the agent needs them, or the
            hook does: one without ``needs_camera = False``).
        max_steps: step limit (default: the suite's, 1500).
        hook: per-step callback for recording.
        infrastructure_streak_steps: consecutive deadline misses that end the episode as an
            infrastructure failure (module docstring).
    """
    from clients.sim.env import SimEnv

    if render is None:
        render = agent.needs_camera or (hook is not None and getattr(hook, "needs_camera", True))
    env = SimEnv(suite, route_index, seed, render=render, max_steps=max_steps)
    progress = _Progress(obs=env.reset())
    agent.reset(env, _context(suite, route_index, seed, vehicle_id))
    diagnosis = EpisodeDiagnosis()
    started = time.perf_counter()
    try:
        termination = _drive(
            env, agent, hook, diagnosis, progress, infrastructure_streak_steps, suite, route_index, seed
        )
    except Exception:
        log.exception("episode %s/%d/%d ended by an agent error", suite, route_index, seed)
        termination = "error"
    _end_hook(hook, env, progress.obs, suite, route_index, seed)
    return _record(suite, route_index, seed, agent, termination, progress, diagnosis, started)


def _context(suite: str, route_index: int, seed: int, vehicle_id: str) -> EpisodeContext:
    """The agent's context of one episode, with a fresh episode id (the key and 8 random hex digits)."""
    return EpisodeContext(
        suite=suite,
        route_index=route_index,
        seed=seed,
        episode_id=f"{episode_key(suite, route_index, seed)}-{secrets.token_hex(4)}",
        vehicle_id=vehicle_id,
    )


def _drive(
    env: SimEnv,
    agent: Agent,
    hook: StepHook | None,
    diagnosis: EpisodeDiagnosis,
    progress: _Progress,
    infrastructure_streak_steps: int,
    suite: str,
    route_index: int,
    seed: int,
) -> str:
    """Step the episode until it is done or the agent misses too many deadlines; returns the termination."""
    while True:
        answer = agent.act(progress.obs)
        progress.count_answer(answer)
        if hook is not None:
            hook(env, progress.obs, answer)
        next_obs, progress.info = env.step(answer.control)
        diagnosis.observe(env, progress.obs, answer, progress.info)
        progress.obs = next_obs
        progress.steps += 1
        if progress.info.done:
            return progress.info.reason
        if progress.streak >= infrastructure_streak_steps:
            log.warning(
                "episode %s/%d/%d: no control for %d steps in a row; ended as an infrastructure "
                "failure (not counted; a resumed evaluation drives it again)",
                suite,
                route_index,
                seed,
                progress.streak,
            )
            return INFRASTRUCTURE


def _end_hook(hook: StepHook | None, env: SimEnv, obs: Obs, suite: str, route_index: int, seed: int) -> None:
    """Call the hook's ``on_end(env, obs)`` if it has one, logging (not raising) its failure."""
    on_end = getattr(hook, "on_end", None)
    if on_end is not None:
        try:
            on_end(env, obs)
        except Exception:
            log.exception("episode %s/%d/%d: the hook's on_end failed", suite, route_index, seed)


def _record(
    suite: str,
    route_index: int,
    seed: int,
    agent: Agent,
    termination: str,
    progress: _Progress,
    diagnosis: EpisodeDiagnosis,
    started: float,
) -> EpisodeRecord:
    """The episode's record; ``started`` is the ``time.perf_counter()`` [s] at which driving began."""
    info = progress.info
    lat = np.asarray(progress.latencies) if progress.latencies else np.zeros(1)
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
        steps=progress.steps,
        deadline_misses=progress.misses,
        wall_time_s=time.perf_counter() - started,
        latency_p50_ms=float(np.percentile(lat, 50)) if measured else None,
        latency_p99_ms=float(np.percentile(lat, 99)) if measured else None,
        route_progress=float(info.route_progress) if info else None,
        model_versions=dict(getattr(agent, "model_versions", {}) or {}),
        **diagnosis.result(termination, progress.steps),
    )
