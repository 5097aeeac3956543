"""Planner: choice rule (likelihood, cost, road admissibility, clearance), warm start, act()."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from services.core.actuation import ActuationMap, ActuationParams
from services.core.spline import CubicSplinePath
from services.core.types import EgoState, GoalSet, Route
from services.mpc.planner import Planner, PlannerConfig, goal_set_from_frenet

STRAIGHT = Route(np.column_stack([np.arange(0.0, 48.0, 2.0), np.zeros(24)]), road_half_width_m=3.5)
EGO = EgoState(x_m=0.0, y_m=0.0, speed_mps=6.0, yaw_rad=0.0)


def _goals(route: Route, frenet: list[list[float]], log_prob: list[float]) -> GoalSet:
    return goal_set_from_frenet(route, np.array(frenet), np.array(log_prob))


def test_prefers_the_likely_goal_among_admissible_ones() -> None:
    goals = _goals(STRAIGHT, [[13.0, 1.0, 6.5, 0.0], [13.0, -1.0, 6.5, 0.0]], [-3.0, 1.0])
    plan = Planner().plan(EGO, STRAIGHT, goals)
    assert plan.admissible.all()
    assert plan.chosen == 1
    # same likelihood: the cheaper, closer-to-the-centre candidate wins
    goals = _goals(STRAIGHT, [[13.0, 0.2, 6.0, 0.0], [13.0, -2.5, 6.0, 0.0]], [0.0, 0.0])
    plan = Planner().plan(EGO, STRAIGHT, goals)
    assert plan.costs[0] < plan.costs[1] and plan.chosen == 0
    assert plan.scores.shape == (2,) and plan.scores[0] > plan.scores[1]


def test_off_road_goal_is_rejected_even_when_most_likely() -> None:
    goals = _goals(STRAIGHT, [[13.0, 7.0, 6.0, 0.0], [13.0, 0.0, 6.0, 0.0]], [5.0, -5.0])
    plan = Planner().plan(EGO, STRAIGHT, goals)
    assert plan.admissible.tolist() == [False, True]
    assert plan.max_route_offset_m[0] > 3.5 >= plan.max_route_offset_m[1]
    assert plan.chosen == 1


def test_no_admissible_candidate_picks_least_offset() -> None:
    goals = _goals(
        STRAIGHT, [[13.0, 9.0, 6.0, 0.0], [13.0, -5.0, 6.0, 0.0], [13.0, 12.0, 6.0, 0.0]], [3, 0, 9]
    )
    plan = Planner().plan(EGO, STRAIGHT, goals)
    assert not plan.admissible.any()
    assert plan.chosen == int(np.argmin(plan.max_route_offset_m)) == 1


def test_offsets_are_measured_along_a_curved_route() -> None:
    radius = 30.0
    theta = np.linspace(0.0, 1.4, 22)
    curve = Route(
        np.column_stack([radius * np.sin(theta), radius * (1 - np.cos(theta))]), road_half_width_m=3.0
    )
    ego = EgoState(0.0, 0.0, 8.0, 0.0)
    goals = _goals(curve, [[16.0, 0.5, 8.0, 0.0], [16.0, -4.5, 8.0, 0.0]], [0.0, 2.0])
    plan = Planner().plan(ego, curve, goals)
    assert plan.admissible.tolist() == [True, False]
    assert plan.chosen == 0
    # the reported offset is the true offset from the arc (within the spline's accuracy)
    end = plan.states[0, -1, :2]
    assert plan.max_route_offset_m[0] >= abs(np.hypot(end[0], end[1] - radius) - radius) - 1e-3


def test_clearance_hook_rejects_colliding_candidates() -> None:
    obstacle = np.array([13.0, 1.0])

    def clearance(states: np.ndarray) -> np.ndarray:
        return np.linalg.norm(states[..., :2] - obstacle, axis=-1).min(axis=-1)

    goals = _goals(STRAIGHT, [[13.0, 1.0, 6.0, 0.0], [13.0, -2.0, 6.0, 0.0]], [2.0, 0.0])
    free = Planner().plan(EGO, STRAIGHT, goals)
    assert free.chosen == 0
    config = PlannerConfig(clearance_fn=clearance, min_clearance_m=2.0)
    plan = Planner(config).plan(EGO, STRAIGHT, goals)
    assert plan.admissible.tolist() == [False, True] and plan.chosen == 1


def test_warm_start_shifts_previous_plan_and_reset_clears_it() -> None:
    planner = Planner()
    goals = _goals(STRAIGHT, [[14.0, 1.0, 7.0, 0.05], [14.0, -1.0, 7.0, -0.05]], [0.0, 0.0])
    assert planner.warm_start_controls() is None
    first = planner.plan(EGO, STRAIGHT, goals)
    guess = planner.warm_start_controls()
    chosen_u = first.controls[first.chosen]
    np.testing.assert_array_equal(guess[:-1], chosen_u[1:])
    np.testing.assert_array_equal(guess[-1], chosen_u[-1])
    # one step later, same goals: the shifted guess is near-optimal
    nxt = EgoState.from_array(first.states[first.chosen, 1])
    second = planner.plan(nxt, STRAIGHT, goals)
    cold = Planner().plan(nxt, STRAIGHT, goals)
    assert second.iterations < cold.iterations
    np.testing.assert_allclose(second.costs, cold.costs, rtol=1e-3)
    planner.reset()
    assert planner.warm_start_controls() is None


def test_act_maps_first_control_to_normalised_range() -> None:
    amap = ActuationMap(ActuationParams())
    planner = Planner(actuation=amap)
    for frenet in ([25.0, 1.0, 12.0, 0.1], [5.0, -1.0, 0.5, -0.1]):  # accelerate-left, brake-right
        plan = planner.plan(EGO, STRAIGHT, _goals(STRAIGHT, [frenet], [0.0]))
        cmd, accel, steer = planner.act(plan, EGO.speed_mps)
        assert (accel, steer) == tuple(plan.controls[plan.chosen, 0])
        assert 0.0 <= cmd.throttle <= 1.0 and 0.0 <= cmd.brake <= 1.0 and -1.0 <= cmd.steer <= 1.0
        assert cmd.throttle == 0.0 or cmd.brake == 0.0
        back_accel, back_steer = amap.to_physical(cmd, EGO.speed_mps)
        assert back_steer == pytest.approx(steer) and back_accel == pytest.approx(accel)
        if accel > 0:
            assert cmd.throttle > 0 and cmd.steer > 0
        else:
            assert cmd.brake > 0 and cmd.steer < 0


def test_default_actuation_map_is_loaded_lazily() -> None:
    planner = Planner()
    planner.warmup()
    assert planner.warm_start_controls() is None  # warm-up leaves no warm start behind
    plan = planner.plan(EGO, STRAIGHT, _goals(STRAIGHT, [[12.0, 0.0, 6.0, 0.0]], [0.0]))
    cmd, _, _ = planner.act(plan, 6.0)
    assert isinstance(planner.actuation, ActuationMap) and 0.0 <= cmd.throttle <= 1.0


def test_goal_set_from_frenet_matches_spline() -> None:
    goals = goal_set_from_frenet(STRAIGHT, np.array([[10.0, 2.0, 5.0, 0.3]]))
    np.testing.assert_allclose(goals.cartesian[0], [10.0, 2.0, 5.0, 0.3], atol=1e-6)
    assert goals.log_prob.tolist() == [0.0]
    path = CubicSplinePath(STRAIGHT.waypoints_xy_m)
    assert path.to_frenet(goals.cartesian[0, :2])[1] == pytest.approx(2.0, abs=1e-6)


def test_plan_fields_and_bad_input() -> None:
    cfg = PlannerConfig()
    plan = Planner(cfg).plan(EGO, STRAIGHT, _goals(STRAIGHT, [[12.0, 0.0, 6.0, 0.0]] * 3, [0.0] * 3))
    n = cfg.ilqr.horizon
    assert plan.states.shape == (3, n + 1, 4) and plan.controls.shape == (3, n, 2)
    assert plan.dt_s == cfg.ilqr.dt_s and plan.converged and plan.solve_time_ms > 0
    assert plan.chosen_trajectory.states.shape == (n + 1, 4)
    empty = GoalSet(frenet=np.zeros((0, 4)), cartesian=np.zeros((0, 4)), log_prob=np.zeros(0))
    with pytest.raises(ValueError):
        Planner().plan(EGO, STRAIGHT, empty)
    with pytest.raises(ValueError):
        Planner().plan(EgoState(0.0, np.nan, 1.0, 0.0), STRAIGHT, _goals(STRAIGHT, [[5.0, 0, 1, 0]], [0.0]))
    with pytest.raises(ValueError, match="log-prob"):
        Planner().plan(EGO, STRAIGHT, _goals(STRAIGHT, [[5.0, 0, 1, 0]], [np.nan]))
    with pytest.raises(ValueError):
        PlannerConfig(w_cost=-1.0)
    with pytest.raises(ValueError):
        replace(cfg, road_half_width_m=0.0)


def test_the_lane_reference_runs_from_the_ego_to_each_goal_along_the_route() -> None:
    """``Planner.lane_reference``: state 0 at the ego, state N at the goal, points on the route's
    normals (offset linearly from the ego's to the goal's lateral offset), unit normals, and
    never going back along the route, also for a goal that stops short of where the ego could be."""
    from services.mpc.ilqr import ILQRConfig

    bend = Route(
        np.column_stack([np.linspace(0.0, 40.0, 41), 0.01 * np.linspace(0.0, 40.0, 41) ** 2]),
        road_half_width_m=1.75,
    )
    planner = Planner(PlannerConfig(ilqr=ILQRConfig(w_lane_per_m2=0.5)))
    path = CubicSplinePath(bend.waypoints_xy_m)
    ego = EgoState.from_array(np.concatenate([path.from_frenet(2.0, 0.4), [6.0, float(path.heading(2.0))]]))
    goals = _goals(bend, [[16.0, -0.5, 6.0, 0.0], [4.0, 0.0, 0.0, 0.0]], [0.0, 0.0])
    lane = planner.lane_reference(ego.as_array(), goals, path)
    n = planner.config.ilqr.horizon
    assert lane.shape == (2, n + 1, 4)
    np.testing.assert_allclose(lane[:, 0, :2], np.broadcast_to(ego.as_array()[:2], (2, 2)), atol=1e-6)
    np.testing.assert_allclose(lane[:, -1, :2], goals.cartesian[:, :2], atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(lane[..., 2:], axis=-1), 1.0, atol=1e-12)
    s, d = path.to_frenet(lane[..., :2])
    assert np.all(np.diff(s, axis=1) >= -1e-9)  # the braking goal's schedule holds, never reverses
    tangent = path.tangent(s)
    np.testing.assert_allclose(np.einsum("kni,kni->kn", tangent, lane[..., 2:]), 0.0, atol=1e-9)
    frac = (s[0] - s[0, 0]) / (s[0, -1] - s[0, 0])
    np.testing.assert_allclose(d[0], 0.4 + (-0.5 - 0.4) * frac, atol=1e-6)


def test_the_lane_cost_reaches_the_planner_and_both_solvers() -> None:
    """With the running lane cost on, the candidates keep nearer the route than without, and the
    paper's solver (mpc.pytorch) plans the same candidates with it (the cost is the same problem)."""
    from services.mpc.ilqr import ILQRConfig

    phi = np.linspace(0.0, np.pi / 2, 14)[1:]
    route = Route(
        np.vstack(
            [
                np.column_stack([np.arange(-10.0, 12.0, 1.0), np.zeros(22)]),
                np.column_stack([12.0 + 8.0 * np.sin(phi), 8.0 * (1.0 - np.cos(phi))]),
            ]
        ),
        road_half_width_m=1.75,
    )
    ego = EgoState(4.0, 0.0, 8.0, 0.0)
    goals = _goals(route, [[24.0, 0.0, 5.0, 0.0]], [0.0])  # 2 m into the bend, 10 m ahead
    on = PlannerConfig(ilqr=ILQRConfig(w_lane_per_m2=0.5))
    off = PlannerConfig(ilqr=ILQRConfig(w_lane_per_m2=0.0))
    with_lane = Planner(on).plan(ego, route, goals)
    without = Planner(off).plan(ego, route, goals)
    assert with_lane.max_route_offset_m[0] < 0.5 * without.max_route_offset_m[0]
    paper = Planner(replace(on, solver="mpc-pytorch")).plan(ego, route, goals)
    np.testing.assert_allclose(paper.states, with_lane.states, atol=0.05)
    np.testing.assert_allclose(paper.costs, with_lane.costs, rtol=0.02, atol=1e-3)
