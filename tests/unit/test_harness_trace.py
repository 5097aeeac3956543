"""``dgp trace``: the in-process episode log of the DGP pipeline."""

from __future__ import annotations

import io
import json

import pytest

from clients.harness.trace import apply_planner_overrides, main, parse_planner_overrides, trace_episode
from services.mpc.planner import PlannerConfig


def test_planner_overrides_parse_float_fields_and_refuse_the_rest() -> None:
    assert parse_planner_overrides(["front_margin_m=0", "memory_near_m=8.5"]) == {
        "front_margin_m": 0.0,
        "memory_near_m": 8.5,
    }
    for bad in (["front_margin_m"], ["no_such_field=1"], ["warm_start=1"], ["front_margin_m=fast"]):
        with pytest.raises(ValueError, match="--planner"):
            parse_planner_overrides(bad)


def test_ilqr_overrides_reach_the_nested_solver_config_and_refuse_wrong_lengths() -> None:
    overrides = parse_planner_overrides(["ilqr.q_diag=10,10,1,3", "ilqr.tol=1e-5", "w_cost=0.2"])
    assert overrides == {"ilqr.q_diag": [10.0, 10.0, 1.0, 3.0], "ilqr.tol": 1e-5, "w_cost": 0.2}
    config = apply_planner_overrides(PlannerConfig(), overrides)
    assert config.ilqr.q_diag == (10.0, 10.0, 1.0, 3.0)
    assert config.ilqr.tol == 1e-5 and config.w_cost == 0.2
    assert config.ilqr.r_diag == PlannerConfig().ilqr.r_diag  # the rest untouched
    assert apply_planner_overrides(PlannerConfig(), None) == PlannerConfig()
    for bad in (["ilqr.q_diag=1,2"], ["ilqr.no_such=1"], ["ilqr.q_diag=a,b,c,d"], ["ilqr.parallel=1"]):
        with pytest.raises(ValueError, match="--planner"):
            parse_planner_overrides(bad)
    with pytest.raises(ValueError, match="q_diag"):  # the config's own check on the values
        apply_planner_overrides(PlannerConfig(), parse_planner_overrides(["ilqr.q_diag=1,1,1,-1"]))


def test_cli_refuses_a_route_out_of_range(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["--suite", "hills", "--route", "99", "--seed", "1"])
    assert "--route must be in" in capsys.readouterr().err


@pytest.mark.slow
def test_a_short_trace_logs_every_step_with_the_planner_view() -> None:
    out = io.StringIO()
    summary = trace_episode(
        "busy_town", 0, 3, max_steps=30, num_goals=16, planner_overrides={"front_margin_m": 0.5}, out=out
    )
    rows = [json.loads(line) for line in out.getvalue().splitlines()]
    assert summary["reason"] == "timeout" and summary["steps"] == 30 == len(rows)
    assert summary["collision_with"] == []
    assert [r["step"] for r in rows] == list(range(30))
    assert summary["planner_overrides"] == {"front_margin_m": 0.5}
    first = rows[0]
    for key in (
        "fail_safe",
        "creeping",
        "admissible",
        "chosen_clearance_m",
        "occupied_cells",
        "coasted_pedestrians",
        "gt_ahead_cells",
    ):
        assert key in first
    assert 0 <= first["admissible"] <= 16 + 3  # the samples and the route proposals
    assert len(first["occupied_cells"]) == 5
    assert summary["fail_safe_steps"] == sum(r["fail_safe"] for r in rows)
    assert summary["coasted_steps"] == sum(r["coasted_pedestrians"] > 0 for r in rows)
    held = [r for r in rows if r["speed_mps"] < 0.5]
    assert summary["held_blocked_steps"] == sum(r["gt_ahead_cells"] > 0 for r in held)
    assert summary["held_free_steps"] == len(held) - summary["held_blocked_steps"]
    assert summary["distance_m"] > 0.0  # it drove off


def test_the_trace_reads_the_goal_flow_checkpoint_from_the_services_environment(
    monkeypatch: pytest.MonkeyPatch, tmp_path
) -> None:
    from clients.harness.trace import trace_episode

    missing = tmp_path / "no_such_flow.safetensors"
    monkeypatch.setenv("DGP_GOAL_FLOW_CHECKPOINT", str(missing))
    with pytest.raises(ValueError, match="does not exist"):
        trace_episode("town01", 0, 0, max_steps=1)
