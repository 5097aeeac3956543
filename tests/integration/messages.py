"""Messages and subscriptions that several integration tests share: a goal-flow input
(:func:`embedding`), a perception input (:func:`observation`) and its service settings
(:data:`PERCEPTION_ENV`), and :func:`collect` (a subscriber that queues decoded samples)."""

from __future__ import annotations

import queue
from collections.abc import Callable

import numpy as np

from services.core.types import EgoState, Route
from services.runtime import codec

__all__ = ["DIM", "PERCEPTION_ENV", "ROUTE", "collect", "embedding", "observation"]

DIM = 256
ROUTE = Route(np.column_stack([np.arange(0.0, 60.0, 2.0), np.zeros(30)]), road_half_width_m=3.5)


def embedding(vehicle: str, sequence: int, values: np.ndarray | None = None) -> bytes:
    """A SceneEmbedding: random 256-d values (or ``values``), a straight route along +x, ego at 5 m/s."""
    rng = np.random.default_rng(sequence)
    vec = rng.standard_normal(DIM).astype(np.float32) if values is None else values
    header = codec.make_header(
        vehicle, episode_id="it-episode", sequence=sequence, sim_time_s=sequence * 0.05
    )
    ego = EgoState(0.0, 0.0, 5.0, 0.0, time_s=sequence * 0.05)
    return codec.encode_embedding(
        header, vec, ROUTE, ego, model_version="test-perception"
    ).SerializeToString()


def collect(session, key: str, decode: Callable[[bytes], object]) -> tuple[object, queue.Queue]:
    q: queue.Queue = queue.Queue()
    sub = session.declare_subscriber(key, lambda s: q.put(decode(s.payload.to_bytes())))
    return sub, q


PERCEPTION_ENV = {
    "DGP_PERCEPTION_PRECISION": "fp32",
    "DGP_PERCEPTION_COMPILE": "0",
    "DGP_PERCEPTION_CHECKPOINT": "none",  # the untrained network, deliberately
    "DGP_PERCEPTION_OCCUPANCY": "none",
}
"""Perception service settings of the integration tests: fp32, no compile, untrained network, no occupancy."""


def observation(
    obs, vehicle: str, sequence: int, image: np.ndarray | None = None, route: Route | None = None
):
    header = codec.make_header(vehicle, episode_id="it-episode", sequence=sequence, sim_time_s=obs.sim_time_s)
    history = [EgoState(*row) for row in obs.ego_history]
    return codec.encode_observation(
        header,
        obs.image if image is None else image,
        obs.camera,
        obs.route if route is None else route,
        obs.ego,
        history,
        target_speed_mps=obs.target_speed_mps,
    )
