"""The CIL baseline without a bus: the head's shapes, ranges and checkpoints; the service's
decode -> act -> encode path (also through the transport-free loop); its wiring into the CLI,
``dgp up`` and the harness."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
import torch

from services.cil import service as cil_service
from services.cil.model import CilConfig, CilHead, command_from_output, read_checkpoint_info
from services.core.types import EgoState, Route
from services.runtime import codec
from services.runtime.errors import DecodeError
from services.runtime.loop import ServiceLoop
from services.runtime.topics import CONTROL, EMBEDDING, ERROR

DIM = 256
ROUTE = Route(np.column_stack([np.arange(0.0, 40.0, 2.0), np.zeros(20)]), road_half_width_m=3.5)


def _head(seed: int = 0, **config) -> CilHead:
    torch.manual_seed(seed)
    head = CilHead(CilConfig(**config))
    # a fitted-looking standardisation, so the round trip covers the buffers too
    x = torch.randn(64, head.config.embedding_dim)
    head.fit_normaliser(x, torch.rand(64) * 10.0, torch.full((64,), 9.0) + torch.rand(64))
    return head.eval()


def _embedding_msg(
    sequence: int = 5, dim: int = DIM, version: str = "perception-test", seed: int = 0
) -> bytes:
    header = codec.make_header("ego-1", episode_id="ep-1", sequence=sequence, sim_time_s=sequence * 0.05)
    values = np.random.default_rng(seed).standard_normal(dim).astype(np.float32)
    msg = codec.encode_embedding(
        header,
        values,
        ROUTE,
        EgoState(0.0, 0.0, 4.0, 0.0),
        model_version=version,
        target_speed_mps=9.0,
    )
    return msg.SerializeToString()


# ----------------------------------------------------------------------------------- model


def test_output_shape_and_range_and_the_split_command():
    head = _head(hidden=(32, 32))
    with torch.no_grad():
        out = head(torch.randn(17, DIM) * 50.0, torch.rand(17) * 20.0, torch.full((17,), 9.0))
    assert out.shape == (17, 2)
    assert bool((out.abs() <= 1.0).all())
    # one unbatched embedding and scalar speeds broadcast
    with torch.no_grad():
        assert head(torch.zeros(DIM), 3.0, 9.0).shape == (1, 2)
    c = command_from_output(-0.3, 0.6)
    assert (c.throttle, c.brake, c.steer) == pytest.approx((0.6, 0.0, -0.3))
    c = command_from_output(0.2, -0.25)
    assert (c.throttle, c.brake, c.steer) == pytest.approx((0.0, 0.25, 0.2))
    c = command_from_output(1.0000001, -1.0000001)  # rounding past the box is clipped
    assert c.steer == 1.0 and c.brake == 1.0
    with pytest.raises(ValueError, match=r"embedding must be \(B, 256\)"):
        head(torch.zeros(2, 255), 1.0, 1.0)


def test_normaliser_standardises_the_training_inputs():
    head = CilHead(CilConfig(embedding_dim=4, hidden=(8,)))
    m = torch.randn(200, 4) * 3.0 + 2.0
    v, v_ref = torch.rand(200) * 10.0, torch.full((200,), 9.0)
    head.fit_normaliser(m, v, v_ref)
    u = (head.features(m, v, v_ref) - head.input_mean) / head.input_std
    torch.testing.assert_close(u[:, :5].mean(0), torch.zeros(5), atol=1e-5, rtol=0)
    torch.testing.assert_close(u[:, :5].std(0, correction=0), torch.ones(5), atol=1e-4, rtol=0)
    # a constant feature (the target speed) keeps std >= min_std instead of dividing by zero
    assert float(head.input_std[-1]) == pytest.approx(head.config.min_std)


def test_save_load_round_trip_with_the_content_hash(tmp_path, monkeypatch):
    head = _head(seed=3, hidden=(64,))
    path = tmp_path / "cil.safetensors"
    version = head.save(path, perception_model_version="perception-abc")
    assert version == head.model_version and version.startswith("cil-")
    info = read_checkpoint_info(path)
    assert info["format"] == "dgp.cil" and info["perception_model_version"] == "perception-abc"
    assert info["weights_dtype"] == "float32" and info["config"]["hidden"] == [64]

    def no_pickle(*args, **kwargs):
        raise AssertionError("torch.load must not be used")

    monkeypatch.setattr(torch, "load", no_pickle)
    loaded = CilHead.load(path)
    assert loaded.config == head.config and loaded.model_version == version and not loaded.training
    x, v, r = torch.randn(8, DIM), torch.rand(8) * 10, torch.full((8,), 9.0)
    with torch.no_grad():
        assert torch.equal(loaded(x, v, r), head(x, v, r))

    half = tmp_path / "half.safetensors"
    assert head.save(half, half=True) != version
    small = CilHead.load(half)
    assert (
        small.input_mean.dtype == torch.float32 and read_checkpoint_info(half)["weights_dtype"] == "float16"
    )
    torch.testing.assert_close(small.input_std, head.input_std, atol=0, rtol=0)
    with torch.no_grad():
        torch.testing.assert_close(small(x, v, r), head(x, v, r), atol=5e-3, rtol=0)


def test_tampered_or_foreign_checkpoint_is_refused(tmp_path):
    from safetensors.torch import load_file, save_file

    path = tmp_path / "cil.safetensors"
    _head(hidden=(16,)).save(path)
    meta = read_checkpoint_info(path)
    tensors = load_file(str(path))
    tensors["mlp.0.bias"] = tensors["mlp.0.bias"] + 1e-3
    raw = {k: v for k, v in meta.items() if k != "config"} | {"config": json.dumps(meta["config"])}
    save_file(tensors, str(path), metadata=raw)
    with pytest.raises(ValueError, match="content hash"):
        CilHead.load(path)
    save_file(
        {"x": torch.zeros(2)}, str(tmp_path / "other.safetensors"), metadata={"format": "dgp.goal_flow"}
    )
    with pytest.raises(ValueError, match="not a cil checkpoint"):
        CilHead.load(tmp_path / "other.safetensors")


# ---------------------------------------------------------------------------------- service


@pytest.fixture
def policy(tmp_path) -> cil_service.CilPolicy:
    path = tmp_path / "cil.safetensors"
    _head(hidden=(32,)).save(path, perception_model_version="perception-test")
    return cil_service.load_policy(path)


def test_embedding_is_answered_by_a_control_with_the_same_sequence(policy):
    msg = codec.decode_embedding(_embedding_msg(sequence=41))
    control = policy.act(msg)
    [(topic, out)] = policy.encode(msg, control).items()
    assert topic is CONTROL
    decoded = codec.decode_control(out.SerializeToString())  # validates the ranges
    assert decoded.header.sequence == 41 and decoded.header.episode_id == "ep-1"
    assert decoded.header.vehicle_id == "ego-1" and not decoded.fail_safe
    assert 0.0 <= decoded.control.throttle <= 1.0 and 0.0 <= decoded.control.brake <= 1.0
    assert decoded.control.throttle * decoded.control.brake == 0.0
    assert -1.0 <= decoded.control.steer <= 1.0
    assert decoded.control.steer == pytest.approx(control.steer)
    # the same embedding gives the same command (no state, no sampling)
    assert policy.act(msg) == control


def test_the_loop_publishes_the_control_and_reports_a_bad_embedding_dim(policy):
    sent: list[tuple[str, str, bytes]] = []
    loop = ServiceLoop(cil_service.build_spec(policy), lambda t, k, p: sent.append((t.name, k, p)))
    loop.offer(EMBEDDING.key("ego-1"), _embedding_msg(sequence=7))
    assert loop.process_once()
    loop.offer(EMBEDDING.key("ego-1"), _embedding_msg(sequence=8, dim=128))
    assert loop.process_once()
    (_, key, payload), (_, err_key, err_payload) = sent
    assert key == CONTROL.key("ego-1") and codec.decode_control(payload).header.sequence == 7
    stages = [t.stage for t in codec.decode_control(payload).header.timings]
    assert stages[-3:] == ["cil/decode", "cil/compute", "cil/encode"]
    assert err_key == ERROR("cil").key("ego-1")
    error = codec.decode_error(err_payload)
    assert error.code == error.CODE_INVALID_ARGUMENT and "dim 128" in error.message


def test_bad_dim_is_a_decode_error_and_another_perception_warns_once(policy, caplog):
    with pytest.raises(DecodeError, match="expects 256"):
        policy.act(codec.decode_embedding(_embedding_msg(dim=255)))
    caplog.set_level(logging.WARNING, logger="dgp.cil")
    for seq in range(3):
        policy.act(codec.decode_embedding(_embedding_msg(sequence=seq, version="perception-other")))
    policy.act(codec.decode_embedding(_embedding_msg(version="perception-test")))
    warnings = [r for r in caplog.records if "perception-other" in r.getMessage()]
    assert len(warnings) == 1


def test_refuses_to_start_without_a_checkpoint(tmp_path, monkeypatch, caplog):
    missing = tmp_path / "none.safetensors"
    with pytest.raises(ValueError, match="no cil checkpoint"):
        cil_service.load_policy(missing)
    monkeypatch.setattr(cil_service, "DEFAULT_CHECKPOINT", missing)
    with pytest.raises(ValueError, match="dgp train cil"):
        cil_service.load_policy(None)
    monkeypatch.setenv("DGP_CIL_CHECKPOINT", str(missing))
    monkeypatch.setattr(torch, "set_num_threads", lambda n: None)  # keep this process's setting
    caplog.set_level(logging.ERROR, logger="dgp.cil")
    assert cil_service.main(["--connect", "tcp/127.0.0.1:1"]) == 1
    assert "cannot start" in caplog.text
    (tmp_path / "junk.safetensors").write_bytes(b"junk")
    with pytest.raises(ValueError, match="not a readable safetensors"):
        cil_service.load_policy(tmp_path / "junk.safetensors")


def test_default_checkpoint_is_beside_the_other_shipped_models():
    from services.goal_flow import service as goal_flow_service

    models = goal_flow_service.DEFAULT_CHECKPOINT.parent
    assert models / "cil.safetensors" == cil_service.DEFAULT_CHECKPOINT


# ----------------------------------------------------------------------------------- wiring


def test_cli_supervisor_and_harness_know_cil_but_dgp_up_does_not_start_it_by_default():
    from clients import cli
    from clients.harness.eval import AGENTS
    from clients.harness.factory import REMOTE_AGENT_SERVICES
    from clients.harness.remote import CilAgent, PipelineAgent
    from services.runtime import supervisor

    assert "cil" in cli.SERVE_TARGETS and "cil" in cli.TRAIN_TARGETS
    assert cli.target_module("serve", "cil") == "services.cil.service"
    assert cli.target_module("train", "cil") == "training.cil"
    assert "cil" in supervisor.ALL_SERVICES and "cil" not in supervisor.default_services()
    assert {"perception", "goal-flow", "mpc"} <= set(supervisor.default_services())
    assert "cil" in AGENTS and REMOTE_AGENT_SERVICES["cil"] == ("perception", "cil")
    assert issubclass(CilAgent, PipelineAgent) and CilAgent.name == "cil" and CilAgent.needs_camera
