"""Settings, the zenoh config factory, metrics and error mapping (no network)."""

from __future__ import annotations

import json

import pytest
from pydantic import ValidationError

from protos.dgp.v1 import error_pb2
from services.runtime import bus, errors
from services.runtime.metrics import ServiceMetrics
from services.runtime.settings import DEFAULT_ROUTER_ENDPOINT, ServiceSettings, env_prefix, load_settings


def test_env_prefix_per_service():
    assert env_prefix("mpc") == "DGP_MPC_"
    assert env_prefix("goal-flow") == "DGP_GOAL_FLOW_"


def test_defaults_are_a_localhost_client():
    s = load_settings("mpc")
    assert s.zenoh_mode == "client" and s.zenoh_connect == [DEFAULT_ROUTER_ENDPOINT]
    assert DEFAULT_ROUTER_ENDPOINT == "tcp/127.0.0.1:7447"
    assert s.vehicle == "*" and s.metrics_port == 0 and s.log_level == "INFO"
    assert s.instance_id


def test_environment_is_read_under_the_service_prefix_only(monkeypatch):
    monkeypatch.setenv("DGP_MPC_ZENOH_CONNECT", "tcp/router:7447, tcp/10.0.0.2:7447")
    monkeypatch.setenv("DGP_MPC_LOG_LEVEL", "debug")
    monkeypatch.setenv("DGP_MPC_METRICS_PORT", "9102")
    monkeypatch.setenv("DGP_PERCEPTION_VEHICLE", "ego-9")
    mpc = load_settings("mpc")
    assert mpc.zenoh_connect == ["tcp/router:7447", "tcp/10.0.0.2:7447"]
    assert mpc.log_level == "DEBUG" and mpc.metrics_port == 9102 and mpc.vehicle == "*"
    assert load_settings("perception").vehicle == "ego-9"
    assert load_settings("mpc", vehicle="ego-1").vehicle == "ego-1"  # explicit overrides win


@pytest.mark.parametrize(
    "override",
    [
        {"zenoh_connect": "127.0.0.1:7447"},
        {"zenoh_mode": "server"},
        {"vehicle": "a/b"},
        {"instance_id": "x*"},
        {"metrics_port": 70000},
        {"log_level": "LOUD"},
    ],
)
def test_bad_settings_are_refused(override):
    with pytest.raises(ValidationError):
        load_settings("mpc", **override)


def test_subclasses_add_fields():
    class MySettings(ServiceSettings):
        samples: int = 64

    s = load_settings("goal-flow", MySettings, samples=8)
    assert isinstance(s, MySettings) and s.samples == 8


def test_zenoh_config_has_explicit_endpoints_and_no_multicast():
    c = bus.config_from_settings(
        load_settings("mpc", zenoh_connect="tcp/10.1.1.1:7447"), connect_timeout_s=2.5
    )
    get = lambda config, key: json.loads(config.get_json(key))  # noqa: E731
    assert get(c, "mode") == "client"
    assert get(c, "connect/endpoints") == ["tcp/10.1.1.1:7447"]
    assert get(c, "connect/timeout_ms") == 2500
    assert get(c, "scouting/multicast/enabled") is False
    router = bus.zenoh_config(mode="router")
    assert get(router, "listen/endpoints") == [DEFAULT_ROUTER_ENDPOINT]
    assert get(router, "connect/exit_on_failure") is False
    with pytest.raises(bus.BusError, match="connect endpoint"):
        bus.zenoh_config(mode="client", connect=[])


def test_metrics_registries_are_independent():
    a, b = ServiceMetrics("mpc"), ServiceMetrics("mpc")
    a.received("stream")
    a.dropped("stream", 2)
    a.error("malformed")
    a.stage("compute", 0.003)
    assert a.value("dgp_messages_received_total", source="stream") == 1
    assert a.value("dgp_messages_dropped_total", source="stream") == 2
    assert a.value("dgp_errors_total", code="malformed") == 1
    assert a.value("dgp_stage_seconds_count", stage="compute") == 1
    assert b.value("dgp_messages_received_total", source="stream") == 0


def test_exceptions_map_to_error_codes():
    assert errors.error_code_of(errors.DecodeError("x", malformed=True)) == error_pb2.Error.CODE_MALFORMED
    assert errors.error_code_of(errors.DecodeError("x")) == error_pb2.Error.CODE_INVALID_ARGUMENT
    assert errors.error_code_of(errors.OverloadedError("x")) == error_pb2.Error.CODE_OVERLOADED
    assert errors.error_code_of(KeyError("x")) == error_pb2.Error.CODE_INTERNAL
    assert errors.code_name(error_pb2.Error.CODE_INVALID_ARGUMENT) == "invalid_argument"
    err = errors.make_error("mpc", error_pb2.Error.CODE_MALFORMED, "bad", vehicle_id="v", key_expr="k")
    assert err.header.vehicle_id == "v" and err.header.schema_version == 1 and err.header.send_time_unix_s > 0


def test_each_services_settings_class_reads_its_own_prefix_when_built_directly(monkeypatch) -> None:
    """``PerceptionSettings()`` (as dgp trace and the benches build it) reads DGP_PERCEPTION_*, not
    the base class's DGP_SERVICE_*: a bug once made dgp trace ignore DGP_PERCEPTION_OCCUPANCY."""
    from services.cil.service import CilSettings
    from services.gateway.settings import GatewaySettings
    from services.goal_flow.service import GoalFlowSettings
    from services.mpc.service import MpcSettings
    from services.perception.service import PerceptionSettings

    monkeypatch.setenv("DGP_PERCEPTION_OCCUPANCY", "none")
    monkeypatch.setenv("DGP_MPC_MIN_CLEARANCE_M", "0.7")
    monkeypatch.setenv("DGP_GOAL_FLOW_NUM_GOALS", "5")
    monkeypatch.setenv("DGP_CIL_LOG_LEVEL", "DEBUG")
    monkeypatch.setenv("DGP_GATEWAY_LOG_LEVEL", "WARNING")
    assert PerceptionSettings().occupancy == "none"
    assert MpcSettings().min_clearance_m == 0.7
    monkeypatch.setenv("DGP_MPC_ACCEL_GAIN_PER_S", "1.5")
    assert MpcSettings().planner_config().accel_gain_per_s == 1.5  # the setting reaches the planner
    monkeypatch.setenv("DGP_MPC_W_LANE_PER_M2", "0")  # the paper's terminal-only objective
    assert MpcSettings().planner_config().ilqr.w_lane_per_m2 == 0.0
    assert MpcSettings().planner_config().still_scene_s == 3.0  # on by default in the service
    monkeypatch.setenv("DGP_MPC_STILL_SCENE_S", "0")
    assert MpcSettings().planner_config().still_scene_s == 0.0
    from services.perception.service import vehicle_tracks

    assert vehicle_tracks(PerceptionSettings()).settings.coast_s == 2.0  # tracks on by default
    monkeypatch.setenv("DGP_PERCEPTION_PEDESTRIAN_COAST_S", "0")
    assert vehicle_tracks(PerceptionSettings()) is None
    assert GoalFlowSettings().num_goals == 5
    assert CilSettings().log_level == "DEBUG"
    assert GatewaySettings().log_level == "WARNING"


def test_every_torch_service_reads_its_threads_as_torch_threads_and_the_old_name_is_refused(
    monkeypatch, capsys
):
    """One name for one setting: ``DGP_<SVC>_TORCH_THREADS`` in perception, goal flow and cil; the
    perception service's old ``DGP_PERCEPTION_THREADS`` stops it with the new name instead of
    being ignored."""
    from services.cil.service import CilSettings
    from services.goal_flow.service import GoalFlowSettings
    from services.perception import service as perception_service

    for prefix, cls in (
        ("DGP_PERCEPTION_", perception_service.PerceptionSettings),
        ("DGP_GOAL_FLOW_", GoalFlowSettings),
        ("DGP_CIL_", CilSettings),
    ):
        monkeypatch.setenv(f"{prefix}TORCH_THREADS", "2")
        assert cls().torch_threads == 2
    monkeypatch.setenv("DGP_PERCEPTION_THREADS", "2")
    assert perception_service.main([]) == 2
    assert "DGP_PERCEPTION_THREADS was renamed DGP_PERCEPTION_TORCH_THREADS" in capsys.readouterr().err


def test_perception_reads_its_int8_threads_and_side_thread_and_refuses_zero_threads(monkeypatch, capsys):
    """``DGP_PERCEPTION_INT8_THREADS`` (default 2) and ``DGP_PERCEPTION_SIDE_THREAD`` (default on)
    reach the settings; zero int8 threads stops the service with the reason."""
    from services.perception import service as perception_service

    defaults = perception_service.PerceptionSettings()
    assert defaults.int8_threads == 2 and defaults.side_thread is True
    monkeypatch.setenv("DGP_PERCEPTION_SIDE_THREAD", "0")
    monkeypatch.setenv("DGP_PERCEPTION_INT8_THREADS", "1")
    changed = perception_service.PerceptionSettings()
    assert changed.int8_threads == 1 and changed.side_thread is False
    monkeypatch.setenv("DGP_PERCEPTION_INT8_THREADS", "0")
    assert perception_service.main([]) == 2
    assert "int8_threads must be >= 1" in capsys.readouterr().err
