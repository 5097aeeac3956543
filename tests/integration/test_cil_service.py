"""The real cil service over a real zenoh router, as a separate process (a freshly initialised
head saved as a checkpoint): an EMBEDDING is answered by a CONTROL with its sequence number, the
RPC replies, bad input becomes an error, and without a checkpoint the service refuses to start."""

from __future__ import annotations

import os
import subprocess
from collections.abc import Iterator

import numpy as np
import pytest

from protos.dgp.v1 import error_pb2
from services.runtime import codec
from services.runtime.topics import CONTROL, EMBEDDING, ERROR, RPC
from tests.integration.conftest import publish_until, start_process, start_service, stop_process, tail
from tests.integration.messages import DIM, collect, embedding


@pytest.fixture(scope="module")
def cil_service(router_endpoint: str, tmp_path_factory: pytest.TempPathFactory) -> Iterator[subprocess.Popen]:
    import torch

    from services.cil.model import CilConfig, CilHead

    log_dir = tmp_path_factory.mktemp("cil")
    log_path = log_dir / "cil.log"
    checkpoint = log_dir / "cil.safetensors"
    torch.manual_seed(0)
    CilHead(CilConfig(hidden=(32,))).save(checkpoint, perception_model_version="test-perception")
    env = {"DGP_CIL_CHECKPOINT": str(checkpoint)}
    proc = start_service("cil", router_endpoint, log_path, instance=f"it-cil-{os.getpid()}", extra_env=env)
    yield proc
    assert proc.poll() is None, f"cil died during the tests:\n{tail(log_path)}"
    stop_process(proc)


def _check_control(msg: codec.ControlMessage, sequence: int, vehicle: str) -> None:
    assert msg.header.sequence == sequence and msg.header.vehicle_id == vehicle
    assert msg.header.episode_id == "it-episode" and not msg.fail_safe
    c = msg.control
    assert 0.0 <= c.throttle <= 1.0 and 0.0 <= c.brake <= 1.0 and -1.0 <= c.steer <= 1.0
    assert c.throttle * c.brake == 0.0
    assert {"cil/decode", "cil/compute", "cil/encode"} <= {t.stage for t in msg.header.timings}


def test_embedding_is_answered_by_a_control_for_the_same_sequence(cil_service, zclient):
    vehicle = "it-cil-1"
    sub, controls = collect(zclient, CONTROL.key(vehicle), codec.decode_control)
    try:
        out = publish_until(
            zclient,
            EMBEDDING.key(vehicle),
            embedding(vehicle, 21),
            controls,
            lambda m: m.header.sequence == 21,
        )
    finally:
        sub.undeclare()
    _check_control(out, 21, vehicle)


def test_rpc_and_bad_input(cil_service, zclient):
    replies = list(zclient.get(RPC("cil").key, payload=embedding("it-cil-rpc", 9), timeout=10.0))
    assert len(replies) == 1 and replies[0].ok is not None
    _check_control(codec.decode_control(replies[0].ok.payload.to_bytes()), 9, "it-cil-rpc")

    vehicle = "it-cil-2"
    err_sub, errors = collect(zclient, ERROR("cil").key(vehicle), codec.decode_error)
    try:
        short = embedding(vehicle, 5, values=np.zeros(DIM - 56, np.float32))
        err = publish_until(zclient, EMBEDDING.key(vehicle), short, errors, lambda m: True)
    finally:
        err_sub.undeclare()
    assert err.code == error_pb2.Error.CODE_INVALID_ARGUMENT and err.service == "cil"
    assert "dim 200" in err.message and err.header.sequence == 5
    assert cil_service.poll() is None


def test_refuses_to_start_without_a_checkpoint(router_endpoint, tmp_path):
    env = {"DGP_CIL_ZENOH_CONNECT": router_endpoint, "DGP_CIL_CHECKPOINT": str(tmp_path / "none.safetensors")}
    proc = start_process(["serve", "cil"], tmp_path / "cil.log", env)
    try:
        assert proc.wait(60) == 1
    finally:
        stop_process(proc)
    text = (tmp_path / "cil.log").read_text()
    assert "no cil checkpoint" in text and "dgp train cil" in text
