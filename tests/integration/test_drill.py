"""``dgp drill`` against real processes on a real router: SIGSTOP/SIGKILL timed through the
liveliness token, the spoof drill telling the truth about the open bus, and the command line."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from clients.drill.liveness import run_kill, run_stop
from clients.drill.spoof import run_spoof
from services.runtime import bus
from tests.integration.conftest import client_settings, start_service, stop_process


def test_stop_and_kill_drills_time_a_real_mpc(router_endpoint, zclient, tmp_path):
    proc = start_service("mpc", router_endpoint, tmp_path / "mpc.log", instance="drill-mpc")
    try:
        report = run_stop(zclient, "mpc", pid=proc.pid, hold_s=1.5)
        assert report.held, report.render()
        assert 0.0 < report.figures["token_gone_after_s"] <= 1.0
        killed = run_kill(zclient, "mpc", pid=proc.pid, restart_budget_s=3.0)
        assert killed.claims[0].held, killed.render()  # the token went with the process
        assert not killed.claims[1].held  # no supervisor here: nothing came back, and it says so
        assert proc.wait(5) == -9
    finally:
        stop_process(proc)


def test_the_spoof_drill_reports_that_the_open_bus_lets_anyone_publish(router_endpoint, zclient):
    spoofer = bus.open_session(client_settings(router_endpoint))
    try:
        report = run_spoof(zclient, spoofer, seconds=1.0)
    finally:
        spoofer.close()
    assert [c.held for c in report.claims] == [False, False], report.render()
    assert report.figures["controls_received"] > 0 and report.figures["fake_token_seen"]


def test_the_command_line_runs_a_drill_and_writes_json(tmp_path):
    out = tmp_path / "fuzz.json"
    done = subprocess.run(
        [sys.executable, "-m", "clients.cli", "drill", "fuzz", "--inputs", "30", "--json", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert "drill fuzz:" in done.stdout and "=> all held" in done.stdout
    assert json.loads(out.read_text())[0]["held"] is True
    bad = subprocess.run(
        [sys.executable, "-m", "clients.cli", "drill", "stop", "--router", "tcp/127.0.0.1:9"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert bad.returncode == 2 and "cannot reach the zenoh router" in bad.stderr


@pytest.mark.slow
def test_sigstop_of_the_mpc_mid_episode_is_an_infrastructure_failure_rerun_on_resume(
    router_endpoint, zclient, tmp_path
):
    from clients.drill.episode import run_episode_drill

    proc = start_service("mpc", router_endpoint, tmp_path / "mpc.log", instance="drill-episode-mpc")
    try:
        report = run_episode_drill(zclient, router_endpoint, pid=proc.pid, out=tmp_path / "eval")
        assert report.held, report.render()
        assert report.figures["first_termination"] == "infrastructure"
        assert report.figures["resumed_termination"] != "infrastructure"
    finally:
        stop_process(proc)
