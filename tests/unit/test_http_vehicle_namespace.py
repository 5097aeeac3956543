"""HTTP requests never share a bus vehicle's state: the gateway sends them as
``http.<vehicle_id>``, and the mpc keeps their planners in a pool of their own, so a request
with ``vehicle_id: "ego"`` cannot reset the live ego's planner and a flood of HTTP vehicle ids
cannot push it out of the planner cache."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image
from pydantic import ValidationError

from services.core.actuation import ActuationMap, ActuationParams
from services.gateway.pipeline import ImageSource, Pipeline
from services.gateway.schemas import PredictGoalsOptions
from services.gateway.settings import GatewaySettings
from services.mpc.service import VehiclePlanners
from services.runtime import codec
from services.runtime.codec import HTTP_VEHICLE_PREFIX


def _png() -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.zeros((144, 256, 3), np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def test_an_http_request_for_vehicle_ego_is_http_ego_on_the_bus() -> None:
    options = PredictGoalsOptions(
        waypoints=[[2.0 * k, 0.0] for k in range(10)], speed_mps=3.0, vehicle_id="ego"
    )
    obs = Pipeline(bus=None, settings=GatewaySettings()).observation(options, ImageSource(_png()), "ep-1")
    assert obs.header.vehicle_id == "http.ego" == HTTP_VEHICLE_PREFIX + "ego"
    assert codec.decode_observation(obs.SerializeToString()).header.vehicle_id == "http.ego"


def test_the_longest_http_vehicle_id_still_fits_the_bus_limit() -> None:
    room = codec.MAX_VEHICLE_ID_CHARS - len(HTTP_VEHICLE_PREFIX)
    options = PredictGoalsOptions(waypoints=[[0.0, 0.0], [5.0, 0.0]], speed_mps=0.0, vehicle_id="v" * room)
    obs = Pipeline(bus=None, settings=GatewaySettings()).observation(options, ImageSource(_png()), "ep")
    codec.decode_observation(obs.SerializeToString())  # within the bus's limit
    with pytest.raises(ValidationError, match="vehicle_id"):
        PredictGoalsOptions(waypoints=[[0.0, 0.0], [5.0, 0.0]], speed_mps=0.0, vehicle_id="v" * (room + 1))


def test_http_vehicles_neither_reset_nor_evict_the_bus_vehicles_planners() -> None:
    planners = VehiclePlanners(max_vehicles=2, max_http_vehicles=3, actuation=ActuationMap(ActuationParams()))
    ego = planners.get("ego", "episode-1")
    ego._stopped_s = 4.0  # state a reset would clear
    other = planners.get("car-2", "episode-1")
    for i in range(50):  # a flood of HTTP vehicles, each request a new episode
        planners.get(f"{HTTP_VEHICLE_PREFIX}v{i}", f"req-{i}")
        planners.get(f"{HTTP_VEHICLE_PREFIX}ego", f"req-{i}")
    assert planners.get("ego", "episode-1") is ego and ego._stopped_s == 4.0
    assert planners.get("car-2", "episode-1") is other
    assert len(planners) == 2 + 3
    assert planners.vehicles()[:2] == ["ego", "car-2"]
    # the bus pool still forgets its own least recently used vehicle beyond its size
    planners.get("car-3", "episode-1")
    assert "ego" not in planners.vehicles() and "car-2" in planners.vehicles()
    with pytest.raises(ValueError, match="pool sizes"):
        VehiclePlanners(max_http_vehicles=0)
