"""Shared test helpers for the transport-free service loop: a goal-set payload, a fake
transport that records publications, a tiny mpc-like loop and a service whose compute hangs."""

from __future__ import annotations

import threading

import numpy as np

from services.core.types import EgoState, GoalSet, NormalisedControl, Route
from services.runtime import codec
from services.runtime.loop import ServiceLoop, ServiceSpec
from services.runtime.metrics import ServiceMetrics
from services.runtime.topics import CONTROL, GOALS

__all__ = ["Recorder", "goals_payload", "hung_spec", "make_loop"]


def goals_payload(vehicle: str = "ego-1", sequence: int = 0, k: int = 3, episode: str = "ep-1") -> bytes:
    route = Route(np.c_[np.arange(10) * 2.0, np.zeros(10)])
    frenet = np.c_[np.linspace(10, 20, k), np.zeros(k), np.full(k, 5.0), np.zeros(k)]
    cart = np.c_[frenet[:, 0], np.zeros(k), frenet[:, 2], np.zeros(k)]
    goals = GoalSet(frenet=frenet, cartesian=cart, log_prob=np.zeros(k))
    header = codec.make_header(vehicle, episode_id=episode, sequence=sequence, sim_time_s=sequence * 0.05)
    return codec.encode_goal_set(header, goals, route, EgoState(0.0, 0.0, 5.0, 0.0)).SerializeToString()


class Recorder:
    """A fake transport: records every publication."""

    def __init__(self) -> None:
        self.sent: list[tuple[str, str, bytes]] = []
        self.event = threading.Event()

    def __call__(self, topic, key, payload) -> None:
        self.sent.append((topic.name, key, payload))
        self.event.set()

    def on(self, name: str) -> list[tuple[str, bytes]]:
        return [(k, p) for n, k, p in self.sent if n == name]


def make_loop(compute=None, **kwargs):
    """A service that answers a goal set with a control whose throttle is K / 10."""
    seen: list[int] = []

    def default_compute(inp: codec.GoalSetMessage) -> int:
        seen.append(inp.header.sequence)
        return len(inp.goals)

    spec = ServiceSpec(
        name="mpc",
        input=GOALS,
        outputs=(CONTROL,),
        decode=codec.decode_goal_set,
        compute=compute or default_compute,
        encode=lambda inp, k: {
            CONTROL: codec.encode_control(inp.header, NormalisedControl(k / 10, 0.0, 0.0))
        },
    )
    recorder = Recorder()
    metrics = ServiceMetrics("mpc")
    return ServiceLoop(spec, recorder, metrics, **kwargs), recorder, metrics, seen


def hung_spec(release: threading.Event, timeout_s: float = 30.0) -> ServiceSpec:
    """A service whose compute blocks until ``release`` is set (at most ``timeout_s``)."""
    return ServiceSpec(
        name="hung",
        input=GOALS,
        outputs=(CONTROL,),
        decode=codec.decode_goal_set,
        compute=lambda inp: (release.wait(timeout_s), len(inp.goals))[1],
        encode=lambda inp, k: {CONTROL: codec.encode_control(inp.header, NormalisedControl(k / 10, 0, 0))},
    )
