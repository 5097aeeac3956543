"""The drills that need a supervisor or two harnesses, against real processes: the router killed
under ``dgp up``, the mpc SIGKILLed mid-episode under ``dgp up``, and two evaluations at once on
one router."""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys

import pytest

from clients.drill.router import listening_pid
from services.runtime import bus
from services.runtime.liveliness import alive_instances
from tests.integration.conftest import (
    READY_TIMEOUT_S,
    client_settings,
    free_port,
    port_open,
    start_process,
    start_service,
    stop_process,
    wait_for,
)


def test_listening_pid_finds_the_process_that_listens_on_a_port():
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        port = server.getsockname()[1]
        assert listening_pid(port) == os.getpid()
    with pytest.raises(LookupError, match="nothing listens"):
        listening_pid(port)


def test_listening_pid_is_not_thrown_off_by_descriptors_closing_while_it_looks() -> None:
    import threading

    stop = threading.Event()

    def churn() -> None:  # another thread opening and closing files, as a busy process does
        while not stop.is_set():
            for fd in [os.open(os.devnull, os.O_RDONLY) for _ in range(50)]:
                os.close(fd)

    worker = threading.Thread(target=churn, daemon=True)
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        worker.start()
        try:
            found = [listening_pid(server.getsockname()[1]) for _ in range(100)]
        finally:
            stop.set()
            worker.join()
    assert found == [os.getpid()] * 100


def _up_mpc(tmp_path, *extra: str):
    """``dgp up --services mpc`` on a free port: ``(process, endpoint, log path)``, once the mpc is alive."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    log_path = tmp_path / "up.log"
    proc = start_process(["up", "--services", "mpc", "--listen", endpoint, *extra], log_path)
    wait_for(lambda: port_open(port), 30.0, "the router", log_path)
    session = bus.open_session(client_settings(endpoint))
    try:
        wait_for(lambda: alive_instances(session, "mpc"), READY_TIMEOUT_S, "mpc to be alive", log_path)
    finally:
        session.close()
    return proc, endpoint, log_path


def test_the_router_drill_kills_the_router_under_dgp_up_and_everything_comes_back(tmp_path):
    proc, endpoint, log_path = _up_mpc(tmp_path)
    try:
        first_router = int(re.search(r"router: started, pid (\d+)", log_path.read_text()).group(1))
        out = tmp_path / "router.json"
        done = subprocess.run(
            [
                sys.executable,
                "-m",
                "clients.cli",
                "drill",
                "router",
                "--router",
                endpoint,
                "--json",
                str(out),
            ],
            capture_output=True,
            text=True,
            timeout=120,
            check=False,
        )
        assert done.returncode == 0, done.stdout + done.stderr + log_path.read_text()[-3000:]
        report = json.loads(out.read_text())[0]
        assert [c["held"] for c in report["claims"]] == [True, True, True]
        figures = report["figures"]
        assert (
            0.0
            <= figures["router_down_after_s"]
            < figures["router_back_after_s"]
            <= figures["services_back_after_s"]
        )
        assert figures["router_back_after_s"] >= 1.0  # dgp up restarts after a 1 s back-off
        assert figures["plan_answered_after_s"] is not None
        text = log_path.read_text()
        assert "router: exited with status -9; restarting" in text
        # the mpc was not restarted: its client session reconnected to the new router by itself
        assert figures["reconnected_same_instances"] == 1 and "mpc: exited" not in text
        with pytest.raises(ProcessLookupError):
            os.kill(first_router, 0)
    finally:
        stop_process(proc)


@pytest.mark.slow
def test_sigkill_of_the_mpc_mid_episode_under_dgp_up_is_rerun_on_resume(tmp_path):
    from clients.drill.episode import run_episode_drill

    proc, endpoint, log_path = _up_mpc(tmp_path)
    session = bus.open_session(client_settings(endpoint))
    try:
        report = run_episode_drill(session, endpoint, signal_name="kill", out=tmp_path / "eval")
        assert report.held, report.render() + log_path.read_text()[-3000:]
        # a restart within 40 steps lets the episode go on (its misses on the record), a slower one
        # ends it as an infrastructure failure: the drill accepts either and says which it was
        assert report.figures["first_fail_safe_steps"] > 0
        assert report.figures["new_instance_alive_after_s"] is not None
        assert report.figures["resumed_termination"] != "infrastructure"
        assert "mpc: exited with status -9; restarting" in log_path.read_text()
    finally:
        session.close()
        stop_process(proc)


@pytest.mark.slow
def test_two_evaluations_on_one_router_drive_the_same_episode_alike(router_endpoint, tmp_path):
    from clients.drill.twin import run_twin_evals

    mpc = start_service("mpc", router_endpoint, tmp_path / "mpc.log", instance="drill-twin-mpc")
    try:
        report = run_twin_evals(router_endpoint, out=tmp_path / "twin")
        assert report.held, report.render()
        first, second = report.figures["outcomes"]
        assert first == second and first["steps"] > 0
    finally:
        stop_process(mpc)
