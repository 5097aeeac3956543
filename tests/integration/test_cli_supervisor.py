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


def _pid_gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    with open(f"/proc/{pid}/stat", encoding="ascii") as stat:  # a zombie: exited, not yet reaped
        return stat.read().rsplit(")", 1)[1].split()[0] == "Z"


def test_up_stops_everything_when_the_parent_named_by_exit_with_parent_is_gone(tmp_path):
    parent = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
    port = free_port()
    log_path = tmp_path / "up.log"
    proc = start_process(
        [
            "up",
            "--services",
            "mpc",
            "--listen",
            f"tcp/127.0.0.1:{port}",
            "--exit-with-parent",
            str(parent.pid),
        ],
        log_path,
    )
    try:
        wait_for(lambda: "mpc: ready" in log_path.read_text(), READY_TIMEOUT_S, "mpc to be ready", log_path)
        mpc_pid = int(re.search(r"mpc: started, pid (\d+)", log_path.read_text()).group(1))
        assert proc.poll() is None  # the parent lives: dgp up supervises on
        parent.kill()
        parent.wait()
        assert proc.wait(30) == 0, tail(log_path)
        assert f"parent process {parent.pid} is gone; stopping" in log_path.read_text()
        assert not port_open(port)
        assert _pid_gone(mpc_pid)
    finally:
        parent.kill()
        stop_process(proc)


@pytest.mark.slow
def test_a_terminated_eval_leaves_no_local_stack_behind(tmp_path):
    """``dgp eval`` without ``--router`` starts ``dgp up`` in its own session; SIGTERM of the eval
    (and even SIGKILL, through ``--exit-with-parent``) must stop it."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        log_path = tmp_path / f"eval-{sig.name}.log"
        out = tmp_path / f"eval-{sig.name}"
        args = ["eval", "--suite", "hills", "--seeds", "3", "--agent", "route-mpc", "--out", str(out)]
        proc = start_process([*args, "--no-video"], log_path)
        try:
            wait_for(lambda p=log_path: "warm-up" in p.read_text(), READY_TIMEOUT_S, "the stack", log_path)
            ups = subprocess.run(
                ["pgrep", "-f", f"clients.cli up .*--exit-with-parent {proc.pid}"],
                capture_output=True,
                text=True,
                check=False,
            ).stdout.split()
            assert len(ups) == 1, (ups, tail(log_path))
            proc.send_signal(sig)
            proc.wait(30)
            up_pid = int(ups[0])
            wait_for(lambda p=up_pid: _pid_gone(p), 30.0, f"dgp up to stop after {sig.name}", log_path)
        finally:
            stop_process(proc)
