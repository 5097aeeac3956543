"""The real perception service over a real zenoh router, as separate processes (fp32, eager)."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from protos.dgp.v1 import error_pb2
from services.runtime import codec
from services.runtime.topics import EMBEDDING, ERROR, OBS, RPC
from tests.integration.conftest import publish_until, start_service, stop_process, tail
from tests.integration.messages import PERCEPTION_ENV, collect, observation


@pytest.fixture(scope="module")
def sim_obs():
    from clients.sim.env import SimEnv

    return SimEnv("town01", 0, 0).reset()


@pytest.fixture(scope="module")
def perception_service(
    router_endpoint: str, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[tuple[subprocess.Popen, Path]]:
    workdir = tmp_path_factory.mktemp("perception")
    log_path = workdir / "perception.log"
    proc = start_service(
        "perception", router_endpoint, log_path, instance=f"it-{os.getpid()}", extra_env=PERCEPTION_ENV
    )
    yield proc, log_path
    assert proc.poll() is None, f"perception died during the tests:\n{tail(log_path)}"
    stop_process(proc)


def test_observation_is_answered_by_an_embedding_for_the_same_sequence(perception_service, zclient, sim_obs):
    vehicle = "it-perc-1"
    sub, embeddings = collect(zclient, EMBEDDING.key(vehicle), codec.decode_embedding)
    try:
        payload = observation(sim_obs, vehicle, 41).SerializeToString()
        out = publish_until(zclient, OBS.key(vehicle), payload, embeddings, lambda m: m.header.sequence == 41)
    finally:
        sub.undeclare()
    assert out.values.shape == (256,) and np.isfinite(out.values).all() and np.abs(out.values).sum() > 0
    assert out.model_version == "untrained"
    assert out.header.vehicle_id == vehicle and out.header.episode_id == "it-episode"
    np.testing.assert_allclose(out.route.waypoints_xy_m, sim_obs.waypoints_xy_m, atol=1e-4)
    assert out.ego.x_m == pytest.approx(sim_obs.ego.x_m) and out.ego.yaw_rad == pytest.approx(
        sim_obs.ego.yaw_rad
    )
    assert len(out.history) == len(sim_obs.ego_history)
    assert {"perception/decode", "perception/compute", "perception/encode"} <= {
        t.stage for t in out.header.timings
    }
    _, log_path = perception_service
    text = log_path.read_text()
    assert "UNTRAINED" in text and "precision fp32" in text and "NOT compiled" in text


def test_bad_observation_yields_an_error_and_the_service_keeps_serving(perception_service, zclient, sim_obs):
    vehicle = "it-perc-2"
    err_sub, errors = collect(zclient, ERROR("perception").key(vehicle), codec.decode_error)
    emb_sub, embeddings = collect(zclient, EMBEDDING.key(vehicle), codec.decode_embedding)
    try:
        small = np.ascontiguousarray(sim_obs.image[::2, ::2])
        cam = sim_obs.camera
        half = dataclasses.replace(cam, width_px=small.shape[1], height_px=small.shape[0])
        header = codec.make_header(vehicle, episode_id="it-episode", sequence=5)
        bad = codec.encode_observation(header, small, half, sim_obs.route, sim_obs.ego).SerializeToString()
        err = publish_until(zclient, OBS.key(vehicle), bad, errors, lambda e: e.header.sequence == 5)
        assert err.code == error_pb2.Error.CODE_INVALID_ARGUMENT
        assert "perception model expects 256x144" in err.message
        # a NaN in the route is refused as well
        nan_obs = observation(sim_obs, vehicle, 6)
        nan_obs.route.x_m[3] = float("nan")
        err = publish_until(
            zclient, OBS.key(vehicle), nan_obs.SerializeToString(), errors, lambda e: "route" in e.message
        )
        assert err.code == error_pb2.Error.CODE_INVALID_ARGUMENT and "not finite" in err.message
        assert err.service == "perception" and err.key_expr == OBS.key(vehicle)
        # so is an observation without camera info
        no_cam = observation(sim_obs, vehicle, 8)
        no_cam.camera.ClearField("info")
        err = publish_until(
            zclient,
            OBS.key(vehicle),
            no_cam.SerializeToString(),
            errors,
            lambda e: "camera.info" in e.message,
        )
        assert err.code == error_pb2.Error.CODE_INVALID_ARGUMENT
        good = observation(sim_obs, vehicle, 7).SerializeToString()
        out = publish_until(zclient, OBS.key(vehicle), good, embeddings, lambda m: m.header.sequence == 7)
        assert np.isfinite(out.values).all()
        assert perception_service[0].poll() is None
    finally:
        err_sub.undeclare()
        emb_sub.undeclare()


def test_rpc_answers_with_a_scene_embedding(perception_service, zclient, sim_obs):
    payload = observation(sim_obs, "it-perc-3", 9).SerializeToString()
    replies = list(zclient.get(RPC("perception").key, payload=payload, timeout=30.0))
    assert len(replies) == 1 and replies[0].ok is not None
    out = codec.decode_embedding(replies[0].ok.payload.to_bytes())
    assert out.header.sequence == 9 and out.values.shape == (256,) and np.isfinite(out.values).all()


def test_checkpointed_service_matches_local_inference_in_the_vehicle_frame(
    router_endpoint, zclient, sim_obs, tmp_path
):
    import torch

    from services.perception.inference import PerceptionRuntime
    from services.perception.model import PerceptionConfig, PerceptionNet
    from services.perception.waypoints import waypoints_to_vehicle

    torch.manual_seed(3)
    ckpt = tmp_path / "perception.safetensors"
    version = PerceptionNet(PerceptionConfig()).save(ckpt)
    log_path = tmp_path / "perception-ckpt.log"
    env = {**PERCEPTION_ENV, "DGP_PERCEPTION_CHECKPOINT": str(ckpt)}
    proc = start_service(
        "perception", router_endpoint, log_path, instance=f"it-ckpt-{os.getpid()}", extra_env=env
    )
    try:
        payload = observation(sim_obs, "it-perc-4", 12).SerializeToString()
        # the module's untrained perception may answer the same queryable: ask every instance, and
        # ask again until the new instance's queryable has reached the router (its liveliness
        # token can arrive before its queryable's declaration does)
        deadline = time.monotonic() + 30.0
        while True:
            replies = list(
                zclient.get(
                    RPC("perception").key, payload=payload, timeout=30.0, target=zenoh.QueryTarget.ALL
                )
            )
            answers = [codec.decode_embedding(r.ok.payload.to_bytes()) for r in replies if r.ok is not None]
            mine = [a for a in answers if a.model_version == version]
            if mine or time.monotonic() > deadline:
                break
            time.sleep(0.5)
        assert len(mine) == 1, [a.model_version for a in answers]
        out = mine[0]
    finally:
        stop_process(proc)
    assert out.model_version == version and version in log_path.read_text()

    local = PerceptionRuntime.from_checkpoint(ckpt, precision="fp32", compile=False)
    ego = sim_obs.ego
    wp_vehicle = waypoints_to_vehicle(
        sim_obs.waypoints_xy_m, np.array([ego.x_m, ego.y_m]), ego.yaw_rad
    ).numpy()
    speeds = (ego.speed_mps, sim_obs.target_speed_mps)
    expected = local.embed_one(np.array(sim_obs.image), sim_obs.camera, wp_vehicle, *speeds)
    np.testing.assert_allclose(out.values, expected, rtol=1e-5, atol=1e-6)
    # the world-frame route gives another embedding (an untrained net is only weakly sensitive to
    # the route channel, so compare with the service-vs-local difference): the frame matters
    world = local.embed_one(np.array(sim_obs.image), sim_obs.camera, sim_obs.waypoints_xy_m, *speeds)
    assert np.abs(world - expected).max() > 20.0 * max(np.abs(out.values - expected).max(), 1e-7)
