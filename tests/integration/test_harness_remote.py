"""The harness's remote agents over a real router: the deadline / fail-safe path and the
classical route-MPC closed loop through the real mpc service."""

from __future__ import annotations

import numpy as np
import pytest

from clients.harness.agents import FAIL_SAFE
from clients.harness.episode import run_episode
from clients.harness.remote import PipelineAgent, RouteMpcAgent, route_goals
from services.core.types import EgoState, Route


def test_agent_that_never_answers_gets_the_fail_safe_brake(zclient):
    # No perception service is running: nobody answers the observations.
    agent = PipelineAgent(zclient, vehicle_id="nobody-home", deadline_ms=20.0)
    agent.warmup_steps = 0  # nobody would answer the warm-up either
    try:
        record = run_episode("hills", 0, 0, agent, max_steps=12)
    finally:
        agent.close()
    assert record.steps == 12
    assert record.deadline_misses == 12
    assert record.termination == "timeout"
    assert record.distance_m < 0.05  # braked from standstill the whole time
    assert record.latency_p50_ms >= 20.0


def test_route_mpc_closes_the_loop_through_the_mpc_service(zclient, mpc_service):
    agent = RouteMpcAgent(zclient, vehicle_id="it-route-mpc", deadline_ms=1000.0)
    try:
        record = run_episode("hills", 0, 0, agent, max_steps=120)
        stages = {t.stage for t in agent.last_control.header.timings}
        # the plan is published after the control, and the agent draws the one of the same step
        assert agent.last_plan.header.sequence == agent.last_control.header.sequence
    finally:
        agent.close()
    assert {"mpc/transport", "mpc/decode", "mpc/compute", "mpc/encode"} <= stages
    assert record.termination == "timeout"
    assert record.deadline_misses == 0
    assert record.collisions == 0 and record.lane_invasions == 0
    assert record.distance_m > 15.0  # it drove: 6 s from standstill towards the target speed


def test_the_first_episode_is_preceded_by_a_warm_up_under_its_own_episode_id(zclient, mpc_service):
    from services.runtime import codec, topics

    seen: list[tuple[str, int]] = []

    def on_goals(sample) -> None:
        header = codec.decode_goal_set(bytes(sample.payload)).header
        seen.append((header.episode_id, header.sequence))

    vehicle = "it-warm-up"
    sub = zclient.declare_subscriber(topics.GOALS.key(vehicle), on_goals)
    agent = RouteMpcAgent(zclient, vehicle_id=vehicle, deadline_ms=1000.0)
    try:
        first = run_episode("hills", 0, 0, agent, max_steps=5)
        second = run_episode("hills", 1, 0, agent, max_steps=5)
    finally:
        agent.close()
        sub.undeclare()
    warm = [s for s in seen if s[0] == RouteMpcAgent.WARMUP_EPISODE_ID]
    assert warm == [(RouteMpcAgent.WARMUP_EPISODE_ID, k) for k in range(1, agent.warmup_steps + 1)]
    assert seen[: len(warm)] == warm  # before anything of the first episode, and only then
    assert len(seen) == len(warm) + first.steps + second.steps
    assert first.deadline_misses == 0 and second.deadline_misses == 0


def test_route_goals_follow_the_route_ahead():
    route = Route(np.column_stack([np.linspace(0, 40, 21), np.zeros(21)]))
    goals = route_goals(EgoState(0.0, 0.0, 5.0, 0.0), route, target_speed_mps=8.0, horizon_s=2.0)
    nominal = int(np.argmax(goals.log_prob))
    s, d, v, dyaw = goals.frenet[nominal]
    assert d == 0.0 and dyaw == 0.0
    assert v == pytest.approx(8.0)  # within 2 s at 2 m/s^2 from 5 m/s
    assert s == pytest.approx(2.0 * (5.0 + 8.0) / 2)
    np.testing.assert_allclose(goals.cartesian[nominal, :2], [s, 0.0], atol=1e-6)
    assert FAIL_SAFE.brake == 1.0 and FAIL_SAFE.throttle == 0.0


def test_parallel_eval_drives_two_vehicles_through_one_mpc_as_a_serial_run_does(
    zclient, mpc_service, router_endpoint, tmp_path
):
    """``dgp eval --parallel 2``: two episodes at once as vehicles ``it-par-0`` / ``it-par-1`` of
    the same mpc service; each gets its own controls (no deadline miss: a vehicle answered with
    another's control would drive another route), and the records equal the serial run's except
    for the timing fields."""
    import json

    from clients.harness.eval import main

    args = ["--suite", "hills", "--agent", "route-mpc", "--seeds", "1", "--routes", "0", "1"]
    args += ["--max-steps", "60", "--quiet", "--no-video", "--router", router_endpoint]
    args += ["--deadline-ms", "2000", "--vehicle", "it-par"]
    assert main([*args, "--out", str(tmp_path / "serial")]) == 0
    assert main([*args, "--out", str(tmp_path / "parallel"), "--parallel", "2"]) == 0
    timing = ("wall_time_s", "latency_p50_ms", "latency_p99_ms", "latency_max_ms", "stage_ms")

    def records(folder):
        rows = {}
        for path in sorted((folder / "episodes").glob("*.json")):
            row = json.loads(path.read_text())
            assert row["deadline_misses"] == 0
            assert row["model_versions"] == {"goal-flow": "route-goals"}  # read off the bus
            rows[path.name] = {k: v for k, v in row.items() if k not in timing}
        return rows

    serial, parallel = records(tmp_path / "serial"), records(tmp_path / "parallel")
    assert len(serial) == 2 and serial.keys() == parallel.keys()
    for name in serial:
        for key in serial[name]:
            assert serial[name][key] == parallel[name][key], (name, key)


def test_bench_pipeline_measures_one_and_two_vehicles_on_one_stack(zclient, mpc_service, router_endpoint):
    from bench.pipeline import run

    report = run(
        "route-mpc", steps=10, rate_hz=20.0, router=router_endpoint, deadline_ms=2000.0, vehicles=(1, 2)
    )
    assert [r["vehicles"] for r in report["runs"]] == [1, 2]
    one, two = report["runs"]
    assert one["steps"] == 10 and two["steps"] == 20  # every vehicle's timed requests
    assert one["deadline_misses"] == 0 and two["deadline_misses"] == 0
    # paced at 20 Hz per vehicle: two vehicles do about twice the vehicle-steps per second
    assert 12.0 < one["throughput_vehicle_steps_per_s"] <= 21.0
    assert 24.0 < two["throughput_vehicle_steps_per_s"] <= 42.0
    assert two["on_time_vehicle_steps_per_s"] == two["throughput_vehicle_steps_per_s"]  # no misses
    assert "mpc/compute" in two["stages_p50_ms"] and report["p50_ms"] == one["p50_ms"]
    assert report["perception_precision"]["path"] in ("bf16", "int8", "fp32")
    assert isinstance(report["cpu"]["features"], list)


@pytest.mark.slow
def test_bench_pipeline_reference_solver_runs_a_second_stack_with_the_papers_solver():
    from bench.pipeline import run

    report = run("route-mpc", steps=8, rate_hz=20.0, deadline_ms=5000.0, reference_solver="mpc-pytorch")
    ref = report["reference"]
    assert ref["solver"] == "mpc-pytorch" and ref["steps"] == 8 and ref["deadline_misses"] == 0
    assert ref["stages_p50_ms"]["mpc/compute"] > 0.0
    assert report["ratio_mpc_compute_p50_reference_over_ours"] == pytest.approx(
        ref["stages_p50_ms"]["mpc/compute"] / report["stages_p50_ms"]["mpc/compute"], rel=0.01
    )
