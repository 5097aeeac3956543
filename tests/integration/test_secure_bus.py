"""The secured bus on a real router: mTLS keeps out a process without a certificate, and the
access-control list lets only the mpc's controls reach a harness and only the mpc declare its
liveliness token, while the pipeline itself (harness -> mpc -> harness) works as before."""

from __future__ import annotations

import queue
import time

import pytest
import zenoh

from services.core.types import NormalisedControl
from services.runtime import bus, codec
from services.runtime.liveliness import alive_instances, wait_alive
from services.runtime.security import make_certs
from services.runtime.topics import ALIVE, CONTROL, GOALS
from tests.integration.conftest import free_port, start_process, start_router, stop_process, tail
from tests.unit.loop_helpers import goals_payload


@pytest.fixture(scope="module")
def secure_router(tmp_path_factory):
    certs = tmp_path_factory.mktemp("certs")
    make_certs(certs)
    port = free_port()
    endpoint = f"tls/localhost:{port}"
    proc = start_router(endpoint, port, certs.parent / "secure-router.log", "--tls-dir", str(certs))
    yield endpoint, certs
    stop_process(proc)


def _session(endpoint: str, certs, role: str):
    return zenoh.open(bus.zenoh_config(mode="client", connect=[endpoint], tls_dir=certs, tls_role=role))


def test_a_client_without_a_certificate_cannot_open_a_session(secure_router):
    endpoint, _certs = secure_router
    with pytest.raises(zenoh.ZError):
        zenoh.open(bus.zenoh_config(mode="client", connect=[endpoint], connect_timeout_s=2.0))


def test_only_the_mpc_makes_a_control_reach_the_harness(secure_router, tmp_path):
    endpoint, certs = secure_router
    env = {
        "DGP_MPC_ZENOH_CONNECT": endpoint,
        "DGP_MPC_TLS_DIR": str(certs),
        "DGP_MPC_INSTANCE_ID": "secure-mpc",
    }
    log_path = tmp_path / "mpc.log"
    mpc = start_process(["serve", "mpc"], log_path, env)
    harness = _session(endpoint, certs, "harness")
    spoofer = _session(endpoint, certs, "drill")  # a valid certificate, but not the mpc's
    try:
        deadline = time.monotonic() + 180.0
        while not wait_alive(harness, "mpc", "secure-mpc", timeout_s=1.0):
            assert mpc.poll() is None and time.monotonic() < deadline, tail(log_path)
        got: queue.Queue = queue.Queue()
        sub = harness.declare_subscriber(
            CONTROL.key("sec"), lambda s: got.put(codec.decode_control(s.payload.to_bytes()))
        )
        fake = codec.encode_control(
            codec.make_header("sec", episode_id="spoof"), NormalisedControl(1.0, 0.0, 1.0)
        )
        answered = None
        deadline = time.monotonic() + 15.0
        while answered is None and time.monotonic() < deadline:
            harness.put(GOALS.key("sec"), goals_payload("sec"))  # the route-mpc baseline's own goals
            spoofer.put(CONTROL.key("sec"), fake.SerializeToString())
            try:
                while True:
                    msg = got.get(timeout=0.2)
                    assert msg.header.episode_id != "spoof", "a spoofed control reached the harness"
                    answered = msg
            except queue.Empty:
                continue
        assert answered is not None, "the mpc's control never arrived:\n" + tail(log_path)
        for _ in range(10):
            spoofer.put(CONTROL.key("sec"), fake.SerializeToString())
            time.sleep(0.02)
        time.sleep(0.3)
        while not got.empty():
            assert got.get().header.episode_id != "spoof"
        token = spoofer.liveliness().declare_token(ALIVE("mpc", "spoofed"))
        time.sleep(0.5)
        assert ("mpc", "spoofed") not in alive_instances(harness, "mpc")
        assert ("mpc", "secure-mpc") in alive_instances(harness, "mpc")
        token.undeclare()
        sub.undeclare()
    finally:
        spoofer.close()
        harness.close()
        stop_process(mpc)


def test_dgp_up_secure_runs_an_evaluation_and_the_spoof_drill_holds(tmp_path):
    from clients.drill.cli import main as drill_main
    from clients.harness.eval import main as eval_main
    from tests.integration.conftest import READY_TIMEOUT_S

    certs = tmp_path / "certs"
    port = free_port()
    endpoint = f"tls/localhost:{port}"
    log_path = tmp_path / "up.log"
    up = start_process(
        ["up", "--secure", "--certs", str(certs), "--services", "mpc", "--listen", endpoint], log_path
    )
    try:
        deadline = time.monotonic() + READY_TIMEOUT_S
        while "mpc: ready" not in log_path.read_text():
            assert up.poll() is None and time.monotonic() < deadline, tail(log_path)
            time.sleep(0.2)
        assert "made" in log_path.read_text() and (certs / "harness.pem").is_file()
        out = tmp_path / "eval"
        args = [
            "--suite",
            "hills",
            "--agent",
            "route-mpc",
            "--seeds",
            "1",
            "--routes",
            "0",
            "--max-steps",
            "40",
        ]
        args += [
            "--quiet",
            "--no-video",
            "--router",
            endpoint,
            "--tls-dir",
            str(certs),
            "--deadline-ms",
            "2000",
        ]
        assert eval_main([*args, "--out", str(out)]) == 0
        record = next((out / "episodes").glob("*.json")).read_text()
        assert '"deadline_misses": 0' in record
        assert drill_main(["spoof", "--router", endpoint, "--tls-dir", str(certs)]) == 0
    finally:
        stop_process(up)


def test_the_router_json5_for_the_official_image_enforces_the_same_rules(tmp_path):
    certs = tmp_path / "certs"
    port = free_port()
    make_certs(certs, ca_dir=tmp_path / "ca", group_readable=True, router_listen=f"tls/localhost:{port}")
    assert not (certs / "ca.key").exists() and (tmp_path / "ca" / "ca.key").exists()
    router = zenoh.open(zenoh.Config.from_file(str(certs / "router.json5")))
    try:
        endpoint = f"tls/localhost:{port}"
        harness, mpc, drill = (_session(endpoint, certs, role) for role in ("harness", "mpc", "drill"))
        got: list[bytes] = []
        sub = harness.declare_subscriber(CONTROL.key("v"), lambda s: got.append(s.payload.to_bytes()))
        time.sleep(0.5)
        for _ in range(5):
            mpc.put(CONTROL.key("v"), b"mpc")
            drill.put(CONTROL.key("v"), b"drill")
            time.sleep(0.05)
        time.sleep(0.3)
        assert got.count(b"mpc") == 5 and b"drill" not in got
        sub.undeclare()
        for s in (drill, mpc, harness):
            s.close()
    finally:
        router.close()
