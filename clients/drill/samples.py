"""Valid wire messages of every kind, made with the codec's own encoders: the seeds the fuzz
drill mutates and the base the bomb drills tamper with."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

__all__ = ["valid_messages", "PAYLOAD_DECODERS"]


def _decoders() -> dict[str, Callable[[bytes], Any]]:
    from services.runtime import codec

    return {
        "Observation": codec.decode_observation,
        "SceneEmbedding": codec.decode_embedding,
        "GoalSet": codec.decode_goal_set,
        "Plan": codec.decode_plan,
        "Control": codec.decode_control,
        "PlannerOutput": codec.decode_planner_output,
        "OccupancyGrid": codec.decode_occupancy,
        "Error": codec.decode_error,
    }


PAYLOAD_DECODERS: Callable[[], dict[str, Callable[[bytes], Any]]] = _decoders
"""``{message name: decoder}`` of every message a service or harness takes off the wire."""


def valid_messages() -> dict[str, Any]:
    """One valid protobuf message per name of :data:`PAYLOAD_DECODERS` (a plan from a real solve)."""
    from clients.sim.scene import CameraInfo
    from services.core.occupancy import OccupancyGrid, OccupancySpec
    from services.core.types import EgoState, NormalisedControl, Route
    from services.mpc.planner import Planner, PlannerConfig, goal_set_from_frenet
    from services.runtime import codec
    from services.runtime import errors as dgp_errors

    header = codec.make_header("drill", episode_id="fuzz", sequence=1, sim_time_s=1.0)
    route = Route(np.column_stack([np.arange(0.0, 40.0, 2.0), np.zeros(20)]), road_half_width_m=1.75)
    ego = EgoState(0.0, 0.0, 3.0, 0.0, 1.0)
    camera = CameraInfo()
    image = np.full((camera.height_px, camera.width_px, 3), 90, np.uint8)
    spec = OccupancySpec(x_max_m=20.0, y_min_m=-10.0, y_max_m=10.0, resolution_m=1.0, times_s=(0.0, 1.0))
    grid = OccupancyGrid(spec, np.zeros((2, spec.nx, spec.ny), np.float32), (0.0, 0.0, 0.0))
    goals = goal_set_from_frenet(route, np.array([[10.0, 0.0, 3.0, 0.0], [12.0, 0.5, 4.0, 0.0]]))
    plan = Planner(PlannerConfig()).plan(ego, route, goals)
    control = codec.encode_control(header, NormalisedControl(0.2, 0.0, 0.1), accel_mps2=0.5)
    plan_msg = codec.encode_plan(header, plan)
    return {
        "Observation": codec.encode_observation(
            header, image, camera, route, ego, [ego], target_speed_mps=5.0
        ),
        "SceneEmbedding": codec.encode_embedding(
            header, np.zeros(64, np.float32), route, ego, [ego], model_version="drill", occupancy=grid
        ),
        "GoalSet": codec.encode_goal_set(header, goals, route, ego, model_version="drill", horizon_s=2.0),
        "Plan": plan_msg,
        "Control": control,
        "PlannerOutput": codec.encode_planner_output(control, plan_msg),
        "OccupancyGrid": codec.encode_occupancy(grid, model_version="drill"),
        "Error": dgp_errors.make_error(
            "drill", dgp_errors.error_code_of(ValueError("drill")), "drill", header=header
        ),
    }
