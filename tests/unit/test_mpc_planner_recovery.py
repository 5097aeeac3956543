"""Planner behaviours that keep the car from staying stopped for good: a fail-safe stop that
follows the route through a bend, admissibility that lets a car which has left the road plan
its way back, and creeping out of a stop once the ego has stood still for ``creep_after_s``."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.core.actuation import ActuationMap, ActuationParams
from services.core.bicycle import rollout
from services.core.occupancy import DEFAULT_SPEC, OccupancyGrid, rasterize_boxes
from services.core.spline import CubicSplinePath
from services.core.types import EgoState, Route
from services.mpc.planner import Planner, PlannerConfig, goal_set_from_frenet

AMAP = ActuationMap(ActuationParams())
STRAIGHT = Route(np.column_stack([np.arange(0.0, 80.0, 2.0), np.zeros(40)]), road_half_width_m=3.5)
RADIUS_M = 20.0
_angles = np.linspace(0.0, math.pi, 60)
LEFT_BEND = Route(  # a left-hand half circle of radius 20 m starting at the origin heading +x
    np.column_stack([RADIUS_M * np.sin(_angles), RADIUS_M * (1.0 - np.cos(_angles))]), road_half_width_m=3.5
)


def _planner(**overrides) -> Planner:
    return Planner(PlannerConfig(**overrides), actuation=AMAP)


def _everywhere() -> OccupancyGrid:
    return OccupancyGrid(spec=DEFAULT_SPEC, probs=np.ones(DEFAULT_SPEC.shape), pose=(0.0, 0.0, 0.0))


def _route_offset(route: Route, states: np.ndarray) -> np.ndarray:
    _, d = CubicSplinePath(route.waypoints_xy_m).to_frenet(states[..., :2].reshape(-1, 2))
    return np.abs(d)


# ---------------------------------------------------------------- fail-safe stop along the route


def test_the_fail_safe_stop_in_a_bend_steers_along_the_route_and_stays_on_the_road() -> None:
    planner = _planner()
    ego = EgoState(0.0, 0.0, 8.0, 0.0)
    goals = goal_set_from_frenet(LEFT_BEND, np.array([[16.0, 0.0, 8.0, 0.0]]), np.array([0.0]))
    plan = planner.plan(ego, LEFT_BEND, goals, _everywhere())
    assert plan.fail_safe
    # a left bend of radius R wants about atan(L / R) of left (positive) steering
    expected = math.atan(planner.config.ilqr.wheelbase_m / RADIUS_M)
    assert plan.stop_steer_rad == pytest.approx(expected, rel=0.35)
    _, accel, steer = planner.act(plan, ego.speed_mps)
    assert steer == plan.stop_steer_rad and accel == pytest.approx(-plan.stop_decel_mps2)
    # closed loop: the route-following stop stays near the route; a straight-wheeled one leaves the road
    path = CubicSplinePath(LEFT_BEND.waypoints_xy_m)
    followed = planner._stop_rollout(ego.as_array(), path, planner.config.fail_safe_decel_mps2)
    n, dt = planner.config.ilqr.horizon, planner.config.ilqr.dt_s
    straight_controls = np.zeros((1, 3 * n, 2))
    straight_controls[0, :, 0] = -planner.config.fail_safe_decel_mps2
    speeds = ego.speed_mps - planner.config.fail_safe_decel_mps2 * dt * np.arange(1, 3 * n + 1)
    straight_controls[0, speeds < 0.0, 0] = 0.0
    straight = rollout(ego.as_array(), straight_controls, planner.config.ilqr.wheelbase_m, dt)
    assert _route_offset(LEFT_BEND, followed).max() < 0.5
    assert followed[0, -1, 2] < ego.speed_mps  # it does slow down at the stop rate
    assert _route_offset(LEFT_BEND, straight).max() > LEFT_BEND.road_half_width_m


def test_on_a_straight_route_the_stop_keeps_the_wheels_straight() -> None:
    planner = _planner()
    ego = EgoState(0.0, 0.0, 6.0, 0.0)
    goals = goal_set_from_frenet(STRAIGHT, np.array([[12.0, 0.0, 6.0, 0.0]]), np.array([0.0]))
    plan = planner.plan(ego, STRAIGHT, goals, _everywhere())
    assert plan.fail_safe and plan.stop_steer_rad == pytest.approx(0.0, abs=1e-9)


# ---------------------------------------------------------------- recovery from off the road


def test_a_car_off_the_road_may_plan_back_but_not_further_off() -> None:
    planner = _planner(creep_after_s=0.0)
    ego = EgoState(0.0, 5.0, 4.0, 0.0)  # 5 m left of the route, road half width 3.5 m
    back = [8.0, 0.0, 4.0, 0.0]  # towards the route
    away = [8.0, 7.0, 4.0, 0.0]  # further off
    goals = goal_set_from_frenet(STRAIGHT, np.array([back, away]), np.array([0.0, 5.0]))
    plan = planner.plan(ego, STRAIGHT, goals)
    assert not plan.fail_safe
    assert plan.admissible.tolist() == [True, False]
    assert plan.chosen == 0
    # on the road the usual bound holds: a candidate that leaves the road is inadmissible
    on_road = planner.plan(EgoState(0.0, 0.0, 4.0, 0.0), STRAIGHT, goals)
    assert on_road.admissible.tolist() == [True, False]


# ---------------------------------------------------------------- creeping out of a stop

STAY = [0.5, 0.0, 0.0, 0.0]
GO = [4.0, 0.0, 4.0, 0.0]


def _stop_or_go(route: Route = STRAIGHT):
    # the goal model is sure the car should stay where it is (the inertia of imitation)
    return goal_set_from_frenet(route, np.array([STAY, GO]), np.array([5.0, -10.0]))


def test_a_stopped_car_creeps_off_after_creep_after_s_when_the_road_is_free() -> None:
    planner = _planner(creep_after_s=2.0)
    stopped = EgoState(0.0, 0.0, 0.0, 0.0)
    goals = _stop_or_go()
    chosen = []
    for k in range(60):  # 20 Hz observations: 3 s stopped
        plan = planner.plan(stopped, STRAIGHT, goals, time_s=10.0 + 0.05 * k)
        chosen.append((plan.chosen, plan.creeping))
    assert chosen[0] == (0, False) and chosen[30] == (0, False)  # 1.5 s: still the model's choice
    assert chosen[45] == (1, True) and chosen[-1] == (1, True)  # 2.25 s on: the most progress
    # it keeps creeping while slow, and hands back to the score above the release speed
    slow = planner.plan(EgoState(0.0, 0.0, 1.0, 0.0), STRAIGHT, goals, time_s=13.1)
    assert slow.creeping and slow.chosen == 1
    fast = planner.plan(EgoState(0.0, 0.0, 3.0, 0.0), STRAIGHT, goals, time_s=13.15)
    assert not fast.creeping and fast.chosen == 0
    # a new episode starts the timer again
    planner.reset()
    assert not planner.plan(stopped, STRAIGHT, goals, time_s=0.0).creeping


def test_a_crawl_counts_as_stopped_only_with_a_higher_creep_trigger_speed() -> None:
    """At 0.4 m/s (the goal flow's inertia holding the car in a crawl) the default timer never
    runs; with ``creep_trigger_speed_mps = 1`` the crawl creeps after ``creep_after_s``."""
    crawling = EgoState(0.0, 0.0, 0.4, 0.0)
    goals = _stop_or_go()
    default, crawl = _planner(creep_after_s=2.0), _planner(creep_after_s=2.0, creep_trigger_speed_mps=1.0)
    for k in range(60):
        plain = default.plan(crawling, STRAIGHT, goals, time_s=0.05 * k)
        eager = crawl.plan(crawling, STRAIGHT, goals, time_s=0.05 * k)
    assert not plain.creeping and plain.chosen == 0
    assert eager.creeping and eager.chosen == 1
    with pytest.raises(ValueError, match="must not exceed creep_release_speed_mps"):
        PlannerConfig(creep_trigger_speed_mps=3.0)


def test_without_time_stamps_each_call_counts_one_ilqr_step() -> None:
    planner = _planner(creep_after_s=1.0)  # 20 calls of 0.05 s
    stopped = EgoState(0.0, 0.0, 0.0, 0.0)
    flags = [planner.plan(stopped, STRAIGHT, _stop_or_go()).creeping for _ in range(25)]
    assert flags.index(True) == 19


def test_creeping_never_overrides_the_occupancy_or_runs_when_disabled() -> None:
    stopped = EgoState(0.0, 0.0, 0.0, 0.0)
    # a parked car 2.7 m ahead of the front bumper: the go candidate would hit it, the stay
    # candidate keeps the clearance and the front margin
    box = np.array([[8.5, 0.0, 0.0, 4.5, 2.0, 0.0, 1.0]])
    parked = rasterize_boxes(DEFAULT_SPEC, (0.0, 0.0, 0.0), [box] * len(DEFAULT_SPEC.times_s))
    planner = _planner(creep_after_s=0.5)
    for k in range(20):
        plan = planner.plan(stopped, STRAIGHT, _stop_or_go(), parked, time_s=0.05 * k)
    assert plan.creeping and plan.admissible.tolist() == [True, False] and plan.chosen == 0
    # everything occupied: the fail-safe hold, creeping or not
    held = planner.plan(stopped, STRAIGHT, _stop_or_go(), _everywhere(), time_s=1.05)
    assert held.fail_safe and not held.creeping
    off = _planner(creep_after_s=0.0)
    for k in range(200):
        plan = off.plan(stopped, STRAIGHT, _stop_or_go(), time_s=0.05 * k)
    assert not plan.creeping and plan.chosen == 0


@pytest.mark.parametrize(
    "field",
    [
        "stop_lookahead_min_m",
        "stop_lookahead_s",
        "stopped_speed_mps",
        "creep_after_s",
        "creep_release_speed_mps",
    ],
)
def test_negative_or_non_finite_settings_are_refused(field: str) -> None:
    for bad in (-1.0, math.nan):
        with pytest.raises(ValueError, match=field):
            PlannerConfig(**{field: bad})
