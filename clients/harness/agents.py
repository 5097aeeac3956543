"""Agents the harness can drive: in-process ones and remote ones over zenoh.

An agent turns an observation into a normalised command. Every agent answers through
:class:`AgentStep`, which also carries what it wants drawn in the report (goals and candidate
trajectories, world frame) and whether the command is the harness's fail-safe brake.

* :class:`ExpertAgent` — the privileged autopilot (:class:`clients.sim.expert.Expert`), in process.
* Remote agents (:mod:`clients.harness.remote`) publish on the bus and wait, with a deadline,
  for the control that answers their sequence number.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from services.core.types import NormalisedControl

__all__ = ["FAIL_SAFE", "AgentStep", "Agent", "ExpertAgent", "EpisodeContext"]

FAIL_SAFE = NormalisedControl(throttle=0.0, brake=1.0, steer=0.0)
"""The command applied when an agent misses its deadline: full brake, wheels straight."""


@dataclass(frozen=True)
class EpisodeContext:
    """What an agent learns at the start of an episode.

    ``episode_id`` is the episode's key (``hills__r00__s0000``) and a random suffix drawn per run
    (``-1f2e3d4c``): two runs of one episode (a rerun, another evaluation on the same router) never
    share an id, so the services reset their per-episode state and a harness never takes the
    other run's controls for its own."""

    suite: str
    route_index: int
    seed: int
    episode_id: str
    vehicle_id: str = "ego"


@dataclass(frozen=True)
class AgentStep:
    """One answer of an agent.

    Attributes:
        control: the command to apply.
        fail_safe: True when ``control`` is the harness's fail-safe brake (deadline missed).
        latency_ms: time from sending the request to having the answer [ms] (0 in process).
        goals_xy_m: ``(K, 2)`` goal positions to draw, or None.
        trajectories_xy_m: ``(K, N + 1, 2)`` candidate paths to draw, or None.
        chosen: index of the chosen candidate in ``trajectories_xy_m`` (-1 if none).
        goal_log_prob: ``(K,)`` log-density of each goal in ``goals_xy_m`` (natural log), or
            None; clips colour the goals by it.
        service_fail_safe: True when the services themselves answered with a fail-safe control
            (``Control.fail_safe``: a controlled stop when they cannot plan safely).
    """

    control: NormalisedControl
    fail_safe: bool = False
    latency_ms: float = 0.0
    goals_xy_m: np.ndarray | None = None
    trajectories_xy_m: np.ndarray | None = None
    chosen: int = -1
    goal_log_prob: np.ndarray | None = None
    service_fail_safe: bool = False


class Agent(Protocol):
    """The interface the episode runner drives."""

    name: str
    needs_camera: bool

    def reset(self, env, context: EpisodeContext) -> None:
        """Start an episode in ``env`` (a :class:`clients.sim.env.SimEnv`, already reset)."""

    def act(self, obs) -> AgentStep:
        """Answer one observation (:class:`clients.sim.env.Obs`)."""

    def close(self) -> None:
        """Release resources (sessions, subscriptions)."""


class ExpertAgent:
    """The privileged expert autopilot as an agent (upper bound in every table)."""

    name = "expert"
    needs_camera = False

    def __init__(self, noise_std: float = 0.0, seed: int = 0) -> None:
        self.noise_std = noise_std
        self.seed = seed
        self._expert = None

    def reset(self, env, context: EpisodeContext) -> None:
        from clients.sim.expert import Expert

        self._expert = Expert(env, noise_std=self.noise_std, seed=self.seed + context.seed)

    def act(self, obs) -> AgentStep:
        if self._expert is None:
            raise RuntimeError("ExpertAgent.act before reset")
        return AgentStep(control=self._expert.act(obs))

    def close(self) -> None:
        self._expert = None
