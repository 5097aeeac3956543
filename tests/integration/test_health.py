"""Honest health on a real zenoh router: a hung compute withdraws the liveliness token and
progress restores it; a stopped (SIGSTOP) service drops off the bus within about a second
(its session's lease) and comes back on SIGCONT."""

from __future__ import annotations

import os
import signal
import threading
import time

from services.runtime.liveliness import alive_instances, wait_alive
from services.runtime.loop import Service
from services.runtime.settings import load_settings
from services.runtime.topics import GOALS
from tests.integration.conftest import start_service, stop_process, tail, wait_gone
from tests.unit.loop_helpers import goals_payload, hung_spec


def test_a_hung_compute_withdraws_the_token_and_progress_restores_it(router_endpoint, zclient):
    settings = load_settings(
        "hung",
        zenoh_connect=[router_endpoint],
        instance_id="hung-1",
        watchdog_stall_s=0.3,
        watchdog_exit_s=0.0,
    )
    release = threading.Event()
    service = Service(hung_spec(release), settings)
    try:
        service.start()
        assert wait_alive(zclient, "hung", "hung-1", timeout_s=10.0)
        deadline = time.monotonic() + 10.0
        while service.loop.busy_s() == 0.0 and time.monotonic() < deadline:  # the subscription propagates
            zclient.put(GOALS.key("ego"), goals_payload("ego"))
            time.sleep(0.05)
        t_busy = time.monotonic()
        assert wait_gone(zclient, "hung", "hung-1", timeout_s=5.0), "a hung service still looked alive"
        assert time.monotonic() - t_busy < 3.0
        assert service.metrics.value("dgp_watchdog_stalls_total") == 1.0
        release.set()
        assert wait_alive(zclient, "hung", "hung-1", timeout_s=5.0), "the token did not come back"
    finally:
        release.set()
        service.stop()
    assert wait_gone(zclient, "hung", "hung-1", timeout_s=5.0)


def test_a_stopped_service_drops_off_the_bus_within_its_lease_and_returns_on_sigcont(
    router_endpoint, zclient, tmp_path
):
    log_path = tmp_path / "mpc.log"
    proc = start_service("mpc", router_endpoint, log_path, instance="stopped-1")
    try:
        os.kill(proc.pid, signal.SIGSTOP)
        t0 = time.monotonic()
        assert wait_gone(zclient, "mpc", "stopped-1", timeout_s=10.0, poll_s=0.05), tail(log_path)
        gone_s = time.monotonic() - t0
        # the lease is 1 s; the query that sees the token gone takes up to 0.5 s more
        assert gone_s < 2.0, f"token gone only after {gone_s:.2f} s"
        os.kill(proc.pid, signal.SIGCONT)
        assert wait_alive(zclient, "mpc", "stopped-1", timeout_s=15.0), tail(log_path)
        assert ("mpc", "stopped-1") in alive_instances(zclient, "mpc")
    finally:
        os.kill(proc.pid, signal.SIGCONT)
        stop_process(proc)
