"""The topics registry: keys, wildcards, vehicle parsing, QoS."""

from __future__ import annotations

import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from protos.dgp.v1 import control_pb2, error_pb2, goals_pb2
from services.runtime import topics
from services.runtime.topics import ALIVE, CONTROL, EMBEDDING, ERROR, GOALS, OBS, PLAN, RPC, STREAMS

ids = st.from_regex(r"[A-Za-z0-9][A-Za-z0-9_.\-]{0,20}", fullmatch=True)


def test_stream_keys_follow_the_design():
    assert OBS.key("car-1") == "dgp/v1/car-1/obs"
    assert EMBEDDING.key("car-1") == "dgp/v1/car-1/embedding"
    assert GOALS.key("car-1") == "dgp/v1/car-1/goals"
    assert PLAN.key("car-1") == "dgp/v1/car-1/plan"
    assert CONTROL.key("car-1") == "dgp/v1/car-1/control"
    assert ERROR("mpc").key("car-1") == "dgp/v1/car-1/error/mpc"
    assert RPC("mpc").key == "dgp/v1/rpc/mpc"
    assert ALIVE("goal-flow", "h-1") == "dgp/v1/alive/goal-flow/h-1"
    assert set(STREAMS) == {"obs", "embedding", "goals", "plan", "control"}


def test_message_types_and_qos():
    assert GOALS.message is goals_pb2.GoalSet and CONTROL.message is control_pb2.Control
    assert ERROR("mpc").message is error_pb2.Error
    for topic in STREAMS.values():
        assert topic.latest_only and topic.congestion_control == zenoh.CongestionControl.DROP
        assert topic.rate_hz == 20.0
    err = ERROR("mpc")
    assert not err.latest_only and err.congestion_control == zenoh.CongestionControl.BLOCK
    assert CONTROL.priority == zenoh.Priority.REAL_TIME
    assert RPC("mpc").request is goals_pb2.GoalSet and RPC("mpc").reply is control_pb2.PlannerOutput


@settings(deadline=None)
@given(vehicle=ids)
def test_vehicle_round_trips_through_every_key(vehicle):
    for topic in [*STREAMS.values(), ERROR("mpc")]:
        key = topic.key(vehicle)
        assert topic.vehicle_of(key) == vehicle
        assert zenoh.KeyExpr(topic.wildcard()).intersects(key)
        assert zenoh.KeyExpr(topic.wildcard(vehicle)).intersects(key)
        assert topic.matches(key)


def test_keys_of_one_topic_are_not_keys_of_another():
    assert not CONTROL.matches(GOALS.key("a"))
    assert not zenoh.KeyExpr(CONTROL.wildcard()).intersects(ERROR("mpc").key("a"))
    with pytest.raises(ValueError, match="not a 'control' key"):
        CONTROL.vehicle_of("dgp/v1/a/b/control")
    with pytest.raises(ValueError):
        CONTROL.vehicle_of("dgp/v2/a/control")


@pytest.mark.parametrize("bad", ["", "a/b", "*", "**", "a*", "$x", "a?b", "#", "_lead", "-x", "a b"])
def test_invalid_ids_are_refused(bad):
    with pytest.raises(ValueError):
        CONTROL.key(bad)
    with pytest.raises(ValueError):
        ERROR(bad)


def test_alive_keys_parse_and_wildcards_match():
    key = ALIVE("mpc", "host-7")
    assert ALIVE.parse(key) == ("mpc", "host-7")
    assert zenoh.KeyExpr(ALIVE.wildcard("mpc")).intersects(key)
    assert zenoh.KeyExpr(ALIVE.wildcard()).intersects(key)
    assert not zenoh.KeyExpr(ALIVE.wildcard("perception")).intersects(key)
    with pytest.raises(ValueError):
        ALIVE.parse("dgp/v1/alive/mpc")
    assert zenoh.KeyExpr(ERROR.wildcard()).intersects(ERROR("goal-flow").key("v"))
    assert zenoh.KeyExpr(ERROR.wildcard(service="mpc")).intersects(ERROR("mpc").key("v"))


def test_topics_hash_by_template():
    assert ERROR("mpc") == ERROR("mpc") and hash(ERROR("mpc")) == hash(ERROR("mpc"))
    assert ERROR("mpc") != ERROR("perception")
    assert {CONTROL: 1}[topics.STREAMS["control"]] == 1


def test_publisher_options_are_accepted_by_zenoh():
    opts = CONTROL.publisher_options()
    assert set(opts) == {"congestion_control", "priority", "express"}
