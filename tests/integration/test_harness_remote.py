"""The harness's remote agents over a real router: the deadline / fail-safe path and the
classical route-MPC closed loop through the real mpc service."""

from __future__ import annotations

import numpy as np
import pytest

from clients.harness.agents import FAIL_SAFE
from clients.harness.episode import run_episode
from clients.harness.remote import PipelineAgent, RouteMpcAgent, route_goals
from services.core.types import EgoState, Route


def test_agent_that_never_answers_gets_the_fail_safe_brake(zclient):
    # No perception service is running: nobody answers the observations.
    agent = PipelineAgent(zclient, vehicle_id="nobody-home", deadline_ms=20.0)
    try:
        record = run_episode("hills", 0, 0, agent, max_steps=12)
    finally:
        agent.close()
    assert record.steps == 12
    assert record.deadline_misses == 12
    assert record.termination == "timeout"
    assert record.distance_m < 0.05  # braked from standstill the whole time
    assert record.latency_p50_ms >= 20.0


def test_route_mpc_closes_the_loop_through_the_mpc_service(zclient, mpc_service):
    agent = RouteMpcAgent(zclient, vehicle_id="it-route-mpc", deadline_ms=1000.0)
    try:
        record = run_episode("hills", 0, 0, agent, max_steps=120)
        stages = {t.stage for t in agent.last_control.header.timings}
    finally:
        agent.close()
    assert {"mpc/transport", "mpc/decode", "mpc/compute", "mpc/encode"} <= stages
    assert record.termination == "timeout"
    assert record.deadline_misses == 0
    assert record.collisions == 0 and record.lane_invasions == 0
    assert record.distance_m > 15.0  # it drove: 6 s from standstill towards the target speed


def test_route_goals_follow_the_route_ahead():
    route = Route(np.column_stack([np.linspace(0, 40, 21), np.zeros(21)]))
    goals = route_goals(EgoState(0.0, 0.0, 5.0, 0.0), route, target_speed_mps=8.0, horizon_s=2.0)
    nominal = int(np.argmax(goals.log_prob))
    s, d, v, dyaw = goals.frenet[nominal]
    assert d == 0.0 and dyaw == 0.0
    assert v == pytest.approx(8.0)  # within 2 s at 2 m/s^2 from 5 m/s
    assert s == pytest.approx(2.0 * (5.0 + 8.0) / 2)
    np.testing.assert_allclose(goals.cartesian[nominal, :2], [s, 0.0], atol=1e-6)
    assert FAIL_SAFE.brake == 1.0 and FAIL_SAFE.throttle == 0.0
