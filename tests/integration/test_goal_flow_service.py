"""The real goal-flow service over a real zenoh router, as separate processes (untrained flow)."""

from __future__ import annotations

import os
import subprocess
from collections.abc import Iterator

import numpy as np
import pytest

from protos.dgp.v1 import error_pb2
from services.core.frenet import frenet_to_states
from services.core.spline import CubicSplinePath
from services.runtime import codec
from services.runtime.topics import CONTROL, EMBEDDING, ERROR, GOALS, RPC
from tests.integration.conftest import publish_until, start_service, stop_process, tail
from tests.integration.messages import DIM, ROUTE, collect, embedding

K_GOALS = 12


def nan_embedding(vehicle: str, sequence: int) -> bytes:
    """A SceneEmbedding whose values contain NaN (the encoder keeps them; the decoder must refuse)."""
    msg = codec.parse(codec.embedding_pb2.SceneEmbedding, embedding(vehicle, sequence))
    msg.values[3] = float("nan")
    return msg.SerializeToString()


@pytest.fixture(scope="module")
def goal_flow_service(
    router_endpoint: str, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[tuple[subprocess.Popen, object]]:
    from services.goal_flow.model import GoalFlow, GoalFlowConfig

    log_dir = tmp_path_factory.mktemp("goal-flow")
    log_path = log_dir / "goal-flow.log"
    # A freshly initialised flow saved as a checkpoint: exercises the checkpoint path and keeps
    # the test independent of whatever models/goal_flow.safetensors holds (no horizon metadata -> 40).
    checkpoint = log_dir / "goal_flow.safetensors"
    version = GoalFlow(GoalFlowConfig()).save(checkpoint)
    env = {
        "DGP_GOAL_FLOW_NUM_GOALS": str(K_GOALS),
        "DGP_GOAL_FLOW_CHECKPOINT": str(checkpoint),
        "DGP_GOAL_FLOW_SEED": "0",
    }
    proc = start_service(
        "goal-flow", router_endpoint, log_path, instance=f"it-gf-{os.getpid()}", extra_env=env
    )
    proc.model_version = version  # type: ignore[attr-defined]
    yield proc, log_path
    assert proc.poll() is None, f"goal-flow died during the tests:\n{tail(log_path)}"
    stop_process(proc)


def _check_goal_set(msg: codec.GoalSetMessage, sequence: int, vehicle: str) -> None:
    assert msg.header.sequence == sequence and msg.header.vehicle_id == vehicle
    assert msg.header.episode_id == "it-episode"
    assert len(msg.goals) == K_GOALS
    assert msg.horizon_s == pytest.approx(40 * 0.05)
    assert msg.model_version.startswith("goal-flow-maf-")
    np.testing.assert_allclose(msg.route.waypoints_xy_m, ROUTE.waypoints_xy_m)
    assert msg.ego.speed_mps == pytest.approx(5.0)
    # Cartesian goals are the Frenet goals placed on this message's route.
    expected = frenet_to_states(CubicSplinePath(ROUTE.waypoints_xy_m), msg.goals.frenet)
    np.testing.assert_allclose(msg.goals.cartesian, expected, atol=1e-6)
    assert np.all(np.isfinite(msg.goals.log_prob))
    assert np.unique(msg.goals.frenet[:, 0]).size == K_GOALS  # samples, not one repeated value


def test_embedding_is_answered_by_goals_for_the_same_sequence(goal_flow_service, zclient):
    vehicle = "it-gf-1"
    sub, goal_sets = collect(zclient, GOALS.key(vehicle), codec.decode_goal_set)
    try:
        out = publish_until(
            zclient,
            EMBEDDING.key(vehicle),
            embedding(vehicle, 21),
            goal_sets,
            lambda m: m.header.sequence == 21,
        )
    finally:
        sub.undeclare()
    _check_goal_set(out, 21, vehicle)
    stages = {t.stage for t in out.header.timings}
    assert {"goal-flow/decode", "goal-flow/compute", "goal-flow/encode"} <= stages
    assert out.model_version == goal_flow_service[0].model_version


def test_bad_embeddings_yield_errors_and_the_service_keeps_serving(goal_flow_service, zclient):
    vehicle = "it-gf-2"
    err_sub, errors = collect(zclient, ERROR("goal-flow").key(vehicle), codec.decode_error)
    sub, goal_sets = collect(zclient, GOALS.key(vehicle), codec.decode_goal_set)
    try:
        short = embedding(vehicle, 5, values=np.zeros(DIM - 56, np.float32))
        err = publish_until(zclient, EMBEDDING.key(vehicle), short, errors, lambda m: True)
        assert err.code == error_pb2.Error.CODE_INVALID_ARGUMENT
        assert err.service == "goal-flow" and "dim 200" in err.message
        assert err.header.sequence == 5

        err = publish_until(
            zclient, EMBEDDING.key(vehicle), nan_embedding(vehicle, 6), errors, lambda m: True
        )
        assert err.code == error_pb2.Error.CODE_INVALID_ARGUMENT and "values" in err.message

        out = publish_until(
            zclient,
            EMBEDDING.key(vehicle),
            embedding(vehicle, 7),
            goal_sets,
            lambda m: m.header.sequence == 7,
        )
        _check_goal_set(out, 7, vehicle)
    finally:
        err_sub.undeclare()
        sub.undeclare()
    assert goal_flow_service[0].poll() is None


def test_rpc_replies_a_goal_set_or_an_error(goal_flow_service, zclient):
    replies = list(zclient.get(RPC("goal-flow").key, payload=embedding("it-gf-rpc", 9), timeout=10.0))
    assert len(replies) == 1 and replies[0].ok is not None
    _check_goal_set(codec.decode_goal_set(replies[0].ok.payload.to_bytes()), 9, "it-gf-rpc")

    replies = list(zclient.get(RPC("goal-flow").key, payload=b"garbage", timeout=10.0))
    assert len(replies) == 1 and replies[0].err is not None
    err = codec.decode_error(replies[0].err.payload.to_bytes())
    assert err.code == error_pb2.Error.CODE_MALFORMED and err.service == "goal-flow"


def test_goal_flow_and_mpc_together_turn_an_embedding_into_a_control(goal_flow_service, mpc_service, zclient):
    vehicle = "it-gf-mpc"
    sub, controls = collect(zclient, CONTROL.key(vehicle), codec.decode_control)
    try:
        out = publish_until(
            zclient,
            EMBEDDING.key(vehicle),
            embedding(vehicle, 33),
            controls,
            lambda m: m.header.sequence == 33,
        )
    finally:
        sub.undeclare()
    assert out.header.vehicle_id == vehicle
    stages = {t.stage for t in out.header.timings}
    assert {"goal-flow/compute", "mpc/compute"} <= stages  # the control went through both services
    assert np.isfinite([out.accel_mps2, out.steer_rad]).all()
