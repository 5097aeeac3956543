"""The real mpc service over a real zenoh router, as separate processes."""

from __future__ import annotations

import os

import numpy as np
import pytest

from protos.dgp.v1 import error_pb2
from services.core.types import EgoState, GoalSet, Route
from services.runtime import codec
from services.runtime.liveliness import alive_instances
from services.runtime.topics import CONTROL, ERROR, GOALS, PLAN, RPC
from tests.integration.conftest import (
    client_settings,
    publish_until,
    start_service,
    stop_process,
    tail,
    wait_gone,
)
from tests.integration.messages import collect

K_GOALS = 6


def goal_set(vehicle: str, sequence: int, episode: str = "it-episode") -> bytes:
    """A straight route along +x, ego at 5 m/s, K goals 15 m ahead near the centre line."""
    route = Route(np.column_stack([np.arange(0.0, 60.0, 2.0), np.zeros(30)]), road_half_width_m=3.5)
    d = np.linspace(-0.5, 0.5, K_GOALS)
    frenet = np.column_stack([np.full(K_GOALS, 15.0), d, np.full(K_GOALS, 7.0), np.zeros(K_GOALS)])
    cart = np.column_stack([np.full(K_GOALS, 15.0), d, np.full(K_GOALS, 7.0), np.zeros(K_GOALS)])
    goals = GoalSet(frenet=frenet, cartesian=cart, log_prob=-np.abs(d))
    header = codec.make_header(vehicle, episode_id=episode, sequence=sequence, sim_time_s=sequence * 0.05)
    ego = EgoState(0.0, 0.0, 5.0, 0.0, time_s=sequence * 0.05)
    return codec.encode_goal_set(
        header, goals, route, ego, model_version="test", horizon_s=2.0
    ).SerializeToString()


def test_goal_set_is_answered_by_control_and_plan_for_the_same_sequence(mpc_service, zclient):
    vehicle = "it-ego-1"
    ctrl_sub, controls = collect(zclient, CONTROL.key(vehicle), codec.decode_control)
    plan_sub, plans = collect(zclient, PLAN.key(vehicle), codec.decode_plan)
    try:
        out = publish_until(
            zclient, GOALS.key(vehicle), goal_set(vehicle, 17), controls, lambda m: m.header.sequence == 17
        )
        plan = plans.get(timeout=5.0)
    finally:
        ctrl_sub.undeclare()
        plan_sub.undeclare()
    assert out.header.vehicle_id == vehicle and out.header.episode_id == "it-episode"
    assert not out.fail_safe
    # Goals ahead, faster than the ego, on the centre line: accelerate, (almost) no steering.
    assert out.accel_mps2 > 0.0 and out.control.throttle > 0.0 and out.control.brake == 0.0
    assert abs(out.steer_rad) < 0.05
    stages = [t.stage for t in out.header.timings]
    assert {"mpc/decode", "mpc/compute", "mpc/encode"} <= set(stages)
    assert plan.header.sequence == 17
    assert plan.plan.states.shape[0] == K_GOALS and plan.plan.admissible[plan.plan.chosen]
    first = plan.plan.controls[plan.plan.chosen, 0]
    assert first[0] == pytest.approx(out.accel_mps2, abs=1e-5)


def test_malformed_payload_yields_an_error_and_the_service_keeps_serving(mpc_service, zclient):
    vehicle = "it-ego-2"
    err_sub, errors = collect(zclient, ERROR("mpc").key(vehicle), codec.decode_error)
    ctrl_sub, controls = collect(zclient, CONTROL.key(vehicle), codec.decode_control)
    try:
        err = publish_until(zclient, GOALS.key(vehicle), b"\xff\xfe not protobuf", errors, lambda m: True)
        assert err.code == error_pb2.Error.CODE_MALFORMED
        assert err.service == "mpc" and err.key_expr == GOALS.key(vehicle)
        assert err.header.vehicle_id == vehicle

        bad = codec.parse(codec.goals_pb2.GoalSet, goal_set(vehicle, 3))
        bad.ego.speed_mps = float("inf")
        # the first payload went out every 0.1 s until answered: late answers to it may still queue
        invalid = error_pb2.Error.CODE_INVALID_ARGUMENT
        err = publish_until(
            zclient,
            GOALS.key(vehicle),
            bad.SerializeToString(),
            errors,
            lambda m: m.code != error_pb2.Error.CODE_MALFORMED,
        )
        assert err.code == invalid and "ego.speed_mps" in err.message
        assert err.header.sequence == 0  # the header is reported only for decodable inputs

        out = publish_until(
            zclient, GOALS.key(vehicle), goal_set(vehicle, 4), controls, lambda m: m.header.sequence == 4
        )
        assert out.control.throttle > 0.0
    finally:
        err_sub.undeclare()
        ctrl_sub.undeclare()
    assert mpc_service.poll() is None


def test_rpc_replies_planner_output_or_an_error(mpc_service, zclient):
    replies = list(zclient.get(RPC("mpc").key, payload=goal_set("it-rpc", 9), timeout=10.0))
    assert len(replies) == 1 and replies[0].ok is not None
    control, plan = codec.decode_planner_output(replies[0].ok.payload.to_bytes())
    assert control.header.sequence == 9 and plan.header.sequence == 9
    assert control.control.throttle > 0.0
    assert plan.plan.states.shape[0] == K_GOALS

    replies = list(zclient.get(RPC("mpc").key, payload=b"garbage", timeout=10.0))
    assert len(replies) == 1 and replies[0].err is not None
    err = codec.decode_error(replies[0].err.payload.to_bytes())
    assert err.code == error_pb2.Error.CODE_MALFORMED and err.service == "mpc"


def test_liveliness_token_appears_on_start_and_vanishes_on_stop(router_endpoint, tmp_path):
    from services.runtime import bus

    instance = f"it-live-{os.getpid()}"
    log_path = tmp_path / "mpc-live.log"
    proc = start_service("mpc", router_endpoint, log_path, instance=instance)  # waits for the token
    session = bus.open_session(client_settings(router_endpoint))
    try:
        assert ("mpc", instance) in alive_instances(session, "mpc")
        status = stop_process(proc)
        assert status == 0, tail(log_path)
        assert wait_gone(session, "mpc", instance, timeout_s=10.0)
    finally:
        stop_process(proc)
        session.close()
    assert "mpc starting" in log_path.read_text()
