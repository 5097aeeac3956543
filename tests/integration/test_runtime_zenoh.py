"""The service shell on a real zenoh router: QoS/encoding, vehicle filter, metrics, liveliness."""

from __future__ import annotations

import contextlib
import dataclasses
import queue
import subprocess
import sys
import threading
import time
import urllib.request

import numpy as np

from services.core.types import NormalisedControl
from services.runtime import codec
from services.runtime.liveliness import watch_alive
from services.runtime.loop import Service, ServiceSpec
from services.runtime.settings import load_settings
from services.runtime.topics import CONTROL, GOALS
from tests.integration.conftest import free_port, wait_gone
from tests.unit.loop_helpers import goals_payload


def echo_spec() -> ServiceSpec:
    """Answers a goal set with throttle = K / 10."""
    return ServiceSpec(
        name="echo",
        input=GOALS,
        outputs=(CONTROL,),
        decode=codec.decode_goal_set,
        compute=lambda inp: len(inp.goals),
        encode=lambda inp, k: {CONTROL: codec.encode_control(inp.header, NormalisedControl(k / 10, 0, 0))},
    )


def test_service_serves_its_vehicle_with_protobuf_encoding_and_metrics(router_endpoint, zclient):
    port = free_port()
    settings = load_settings(
        "echo", zenoh_connect=[router_endpoint], vehicle="ego-a", instance_id="echo-1", metrics_port=port
    )
    events: list[tuple[str, str, bool]] = []
    seen = threading.Event()
    watcher = watch_alive(zclient, lambda *e: (events.append(e), seen.set()), service="echo")
    got: queue.Queue = queue.Queue()
    sub = zclient.declare_subscriber(
        CONTROL.wildcard(), lambda s: got.put((str(s.key_expr), str(s.encoding)))
    )
    service = Service(echo_spec(), settings)
    try:
        service.start()
        assert seen.wait(5.0) and events[0] == ("echo", "echo-1", True)
        deadline = time.monotonic() + 10.0
        key = None
        while key is None and time.monotonic() < deadline:
            zclient.put(GOALS.key("ego-b"), goals_payload("ego-b"))  # not this service's vehicle
            zclient.put(GOALS.key("ego-a"), goals_payload("ego-a", k=4))
            try:
                key, encoding = got.get(timeout=0.2)
            except queue.Empty:
                continue
        assert key == CONTROL.key("ego-a")
        assert encoding == "application/protobuf;dgp.v1.Control"
        time.sleep(0.3)
        assert all(k == CONTROL.key("ego-a") for k, _ in list(got.queue))
        text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
        assert 'dgp_messages_processed_total{service="echo",source="stream"}' in text
        assert 'dgp_stage_seconds_bucket{le="0.001",service="echo",stage="compute"}' in text
    finally:
        service.stop()
        sub.undeclare()
    assert wait_gone(zclient, "echo", "echo-1", timeout_s=5.0)
    watcher.undeclare()
    assert ("echo", "echo-1", False) in events


def test_health_check_command(router_endpoint, zclient):
    def health(*extra: str) -> int:
        cmd = [sys.executable, "-m", "services.runtime.liveliness", "echo", "--connect", router_endpoint]
        return subprocess.run([*cmd, *extra], capture_output=True, timeout=30, check=False).returncode

    assert health() == 1
    settings = load_settings("echo", zenoh_connect=[router_endpoint], instance_id="echo-hc")
    with Service(echo_spec(), settings):
        assert health() == 0
        assert health("--instance", "other") == 1
    dead = f"tcp/127.0.0.1:{free_port()}"
    assert (
        subprocess.run(
            [
                sys.executable,
                "-m",
                "services.runtime.liveliness",
                "echo",
                "--connect",
                dead,
                "--timeout",
                "0.5",
            ],
            capture_output=True,
            timeout=30,
            check=False,
        ).returncode
        == 2
    )


def test_latest_only_under_a_burst_drops_but_answers_the_newest(router_endpoint, zclient):
    """A slow compute and a burst of 20 goal sets: the last one is always answered."""

    def slow(inp):
        time.sleep(0.05)
        return len(inp.goals)

    spec = dataclasses.replace(echo_spec(), compute=slow)
    settings = load_settings("echo", zenoh_connect=[router_endpoint], instance_id="echo-burst")
    answered: queue.Queue = queue.Queue()
    sub = zclient.declare_subscriber(
        CONTROL.key("ego-burst"),
        lambda s: answered.put(codec.decode_control(s.payload.to_bytes()).header.sequence),
    )
    with Service(spec, settings) as service:
        time.sleep(0.5)  # let the subscription reach the router
        for seq in range(20):
            zclient.put(GOALS.key("ego-burst"), goals_payload("ego-burst", seq))
        deadline = time.monotonic() + 10.0
        seqs: list[int] = []
        while 19 not in seqs and time.monotonic() < deadline:
            with contextlib.suppress(queue.Empty):
                seqs.append(answered.get(timeout=0.2))
        dropped = service.metrics.value("dgp_messages_dropped_total", source="stream")
        received = service.metrics.value("dgp_messages_received_total", source="stream")
    sub.undeclare()
    assert seqs and seqs[-1] == 19
    assert np.all(np.diff(seqs) > 0)  # never an older answer after a newer one
    assert len(seqs) < 20 and dropped >= 1 and received == dropped + len(seqs)
