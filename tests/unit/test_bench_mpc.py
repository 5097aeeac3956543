"""The mpc benchmark CLI runs end to end on a tiny hidden case and writes its JSON report."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from bench import mpc as bench_mpc


def test_bench_main_writes_report(tmp_path: Path) -> None:
    out = tmp_path / "mpc.json"
    assert bench_mpc.main(["--json", str(out), "--cases", "4x10", "--repeats", "2", "--seed", "1"]) == 0
    report = json.loads(out.read_text())
    (case,) = report["cases"]
    assert (case["K"], case["N"]) == (4, 10)
    for key in ("ours_ms", "reference_ms", "speedup", "cost_ratio_median", "cost_ratio_max"):
        assert np.isfinite(case[key]) and case[key] > 0
    assert case["speedup"] == case["reference_ms"] / case["ours_ms"]
    # both solvers reach the same optimum on these small problems
    assert abs(case["cost_ratio_median"] - 1.0) < 1e-3
    assert report["machine"]["torch_num_threads"] >= 1


def test_problem_generator_is_realistic() -> None:
    rng = np.random.default_rng(0)
    x0, goals = bench_mpc.make_problems(200, 40, 0.05, rng)
    assert x0.shape == goals.shape == (200, 4)
    assert np.all((x0[:, 2] >= 0) & (x0[:, 2] <= 12)) and np.all((goals[:, 2] >= 0) & (goals[:, 2] <= 15))
    dist = np.linalg.norm(goals[:, :2] - x0[:, :2], axis=1)
    mean_speed = 0.5 * (x0[:, 2] + goals[:, 2])
    assert np.all(dist <= 1.25 * mean_speed * 2.0 + 4.0)  # about 2 s ahead, plus lateral offsets
    assert np.all(np.abs(x0[:, 3]) <= np.pi) and np.all(np.abs(goals[:, 3]) <= np.pi)


def test_the_planner_plans_with_the_papers_solver_as_with_ours() -> None:
    """PlannerConfig(solver="mpc-pytorch"): the same candidates (states and costs on our dynamics)
    as our iLQR on easy problems, so the pipeline bench's reference differs only in the solver."""
    import numpy as np
    import pytest

    from services.core.types import EgoState, Route
    from services.mpc.planner import Planner, PlannerConfig, goal_set_from_frenet

    route = Route(np.column_stack([np.arange(0.0, 60.0, 2.0), np.zeros(30)]), road_half_width_m=3.5)
    goals = goal_set_from_frenet(
        route, np.array([[13.0, 0.0, 6.5, 0.0], [10.0, 0.5, 3.5, 0.0]]), np.array([0.0, -1.0])
    )
    ego = EgoState(0.0, 0.0, 6.0, 0.0)
    ours = Planner(PlannerConfig()).plan(ego, route, goals)
    paper = Planner(PlannerConfig(solver="mpc-pytorch")).plan(ego, route, goals)
    np.testing.assert_allclose(paper.states, ours.states, atol=0.05)
    np.testing.assert_allclose(paper.costs, ours.costs, rtol=0.02, atol=1e-3)
    assert paper.chosen == ours.chosen
    with pytest.raises(ValueError, match="solver"):
        PlannerConfig(solver="casadi")
