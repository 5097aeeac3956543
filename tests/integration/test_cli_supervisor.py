"""The ``dgp`` command and ``dgp up`` (the local stack supervisor) as real processes."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys

import pytest

from clients import cli
from services.runtime import bus
from services.runtime.liveliness import alive_instances
from tests.integration.conftest import (
    READY_TIMEOUT_S,
    client_settings,
    free_port,
    port_open,
    start_process,
    stop_process,
    tail,
    wait_for,
)


def run_dgp(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "clients.cli", *args], capture_output=True, text=True, timeout=60, check=False
    )


def test_help_lists_every_command():
    done = run_dgp("--help")
    assert done.returncode == 0
    for command in ("serve", "up", "bench", "eval", "collect", "trace", "train", "predict-goals"):
        assert command in done.stdout


def test_missing_target_is_a_clear_error_not_a_traceback():
    done = run_dgp("bench", "no-such-benchmark", "--quick")
    assert done.returncode == 2
    assert "dgp bench no-such-benchmark: no such target" in done.stderr
    assert "available:" in done.stderr and " mpc" in done.stderr  # it lists the real benchmarks
    assert "Traceback" not in done.stderr


def test_arguments_pass_through_to_the_target(capsys):
    assert cli.main(["serve", "mpc", "--help"]) == 0
    out = capsys.readouterr().out
    assert "dgp serve mpc" in out and "DGP_MPC_ZENOH_CONNECT" in out


def test_unknown_serve_target_is_a_usage_error(capsys):
    assert cli.main(["serve", "nonsense"]) == 2
    assert "invalid choice" in capsys.readouterr().err


def test_target_modules():
    assert cli.target_module("serve", "router") == "services.runtime.router"
    assert cli.target_module("serve", "goal-flow") == "services.goal_flow.service"
    assert cli.target_module("train", "goal-flow") == "training.goal_flow"
    assert cli.target_module("up") == "services.runtime.supervisor"
    assert cli.target_module("predict-goals") == "clients.http.cli"


def test_up_restarts_a_crashed_service_and_stops_everything_on_sigterm(tmp_path):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    log_path = tmp_path / "up.log"
    proc = start_process(["up", "--services", "mpc", "--listen", endpoint, "--stop-timeout", "10"], log_path)
    session = None
    try:
        wait_for(lambda: port_open(port), 30.0, "the router", log_path)
        session = bus.open_session(client_settings(endpoint))
        wait_for(lambda: alive_instances(session, "mpc"), READY_TIMEOUT_S, "mpc to be alive", log_path)
        first_pid = int(re.search(r"mpc: started, pid (\d+)", log_path.read_text()).group(1))

        os.kill(first_pid, signal.SIGKILL)  # a crash
        wait_for(lambda: "(restart 1)" in log_path.read_text(), 30.0, "the restart", log_path)
        second_pid = int(re.search(r"mpc: started, pid (\d+) \(restart 1\)", log_path.read_text()).group(1))
        assert second_pid != first_pid
        wait_for(
            lambda: any(inst.endswith(f"-{second_pid}") for _, inst in alive_instances(session, "mpc")),
            READY_TIMEOUT_S,
            "the restarted mpc to be alive",
            log_path,
        )
        session.close()
        session = None

        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0, tail(log_path)
        assert not port_open(port)
        with pytest.raises(ProcessLookupError):
            os.kill(second_pid, 0)
        text = log_path.read_text()
        assert "mpc: exited with status -9; restarting" in text
        assert "mpc: stopped (status 0)" in text and "router: stopped (status 0)" in text
    finally:
        if session is not None:
            session.close()
        stop_process(proc)


def test_up_kills_and_restarts_a_stopped_service_whose_token_is_gone(tmp_path):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    log_path = tmp_path / "up.log"
    proc = start_process(
        ["up", "--services", "mpc", "--listen", endpoint, "--unresponsive-restart", "2"], log_path
    )
    session = None
    try:
        wait_for(lambda: port_open(port), 30.0, "the router", log_path)
        session = bus.open_session(client_settings(endpoint))
        wait_for(lambda: alive_instances(session, "mpc"), READY_TIMEOUT_S, "mpc to be alive", log_path)
        first_pid = int(re.search(r"mpc: started, pid (\d+)", log_path.read_text()).group(1))
        os.kill(first_pid, signal.SIGSTOP)  # hung: the process runs on, but says nothing
        wait_for(lambda: "no liveliness token for" in log_path.read_text(), 30.0, "the kill", log_path)
        wait_for(lambda: "(restart 1)" in log_path.read_text(), 30.0, "the restart", log_path)
        second_pid = int(re.search(r"mpc: started, pid (\d+) \(restart 1\)", log_path.read_text()).group(1))
        wait_for(
            lambda: any(inst.endswith(f"-{second_pid}") for _, inst in alive_instances(session, "mpc")),
            READY_TIMEOUT_S,
            "the restarted mpc to be alive",
            log_path,
        )
        with pytest.raises(ProcessLookupError):
            os.kill(first_pid, 0)
        assert "mpc: exited with status -9; restarting" in log_path.read_text()
    finally:
        if session is not None:
            session.close()
        stop_process(proc)
