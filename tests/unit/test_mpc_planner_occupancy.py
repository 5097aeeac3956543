"""Planner with predicted occupancy: clearance admissibility, the progress term, the fail-safe
stop (controlled, or emergency when the controlled stop is not clear) and the hold at standstill."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.core.actuation import ActuationMap, ActuationParams
from services.core.occupancy import DEFAULT_SPEC, EgoFootprint, OccupancyGrid, rasterize_boxes
from services.core.types import EgoState, NormalisedControl, Route
from services.mpc.ilqr import ILQRConfig
from services.mpc.planner import Planner, PlannerConfig, goal_set_from_frenet

STRAIGHT = Route(np.column_stack([np.arange(0.0, 60.0, 2.0), np.zeros(30)]), road_half_width_m=3.5)
EGO = EgoState(x_m=0.0, y_m=0.0, speed_mps=6.0, yaw_rad=0.0)
AMAP = ActuationMap(ActuationParams())


def _planner(config: PlannerConfig | None = None) -> Planner:
    return Planner(config, actuation=AMAP)


def _clearance(occupancy: OccupancyGrid, states: np.ndarray, dt_s: float) -> np.ndarray:
    """The planner's clearance rule from the grid itself: the footprint's, and that of the disc
    reaching ``front_margin_m`` past the front bumper."""
    cfg = PlannerConfig()
    radius = cfg.body_half_width_m
    front = EgoFootprint(offsets_m=(cfg.body_front_m + cfg.front_margin_m - radius,), radius_m=radius)
    return np.minimum(occupancy.clearance(states, dt_s), occupancy.clearance(states, dt_s, footprint=front))


def _goals(frenet: list[list[float]], log_prob: list[float]):
    return goal_set_from_frenet(STRAIGHT, np.array(frenet), np.array(log_prob))


def _parked_car(x_m: float, y_m: float = 0.0, pose=(0.0, 0.0, 0.0)) -> OccupancyGrid:
    """A stopped 4.5 m x 2 m car centred at world (x_m, y_m), in every time channel."""
    box = np.array([[x_m, y_m, 0.0, 4.5, 2.0, 0.0, 1.0]])
    return rasterize_boxes(DEFAULT_SPEC, pose, [box] * len(DEFAULT_SPEC.times_s))


def _everywhere() -> OccupancyGrid:
    return OccupancyGrid(spec=DEFAULT_SPEC, probs=np.ones(DEFAULT_SPEC.shape), pose=(0.0, 0.0, 0.0))


FAST_TO_STOP = [[13.0, 0.0, 6.5, 0.0], [10.0, 0.0, 3.5, 0.0], [8.0, 0.0, 2.0, 0.0], [6.0, 0.0, 0.0, 0.0]]


def test_a_car_on_the_route_rules_out_the_fast_candidates_and_a_slower_one_is_chosen() -> None:
    goals = _goals(FAST_TO_STOP, [2.0, 0.0, 0.0, 0.0])  # the fast one is the most likely
    free = _planner().plan(EGO, STRAIGHT, goals)
    assert free.chosen == 0 and free.admissible.all() and not free.fail_safe
    occupancy = _parked_car(14.0)  # rear bumper at 11.75 m
    plan = _planner().plan(EGO, STRAIGHT, goals, occupancy)
    assert not plan.fail_safe and plan.stop_decel_mps2 == 0.0
    # the candidates themselves are unchanged (same solve); only the choice moves
    np.testing.assert_allclose(plan.states, free.states)
    assert not plan.admissible[0] and not plan.admissible[1]
    assert plan.clearance_m[0] < 0.0  # the fast one runs into the car
    assert plan.admissible[plan.chosen] and plan.chosen in (2, 3)
    assert plan.clearance_m[plan.chosen] >= PlannerConfig().min_clearance_m
    # admissible exactly where the clearance (from the grid itself) reaches the minimum
    expected = _clearance(occupancy, plan.states, plan.dt_s)
    np.testing.assert_allclose(plan.clearance_m, expected)
    np.testing.assert_array_equal(plan.admissible, expected >= PlannerConfig().min_clearance_m)
    # the chosen candidate ends slower and shorter than the fast one, and stays clear of the car
    chosen = plan.states[plan.chosen]
    assert chosen[-1, 2] < plan.states[0, -1, 2] and chosen[:, 0].max() + 2.8 + 1.2 < 11.75
    # a larger required gap rules out the slower candidates too
    strict = _planner(PlannerConfig(min_clearance_m=float(plan.clearance_m.max()) + 0.01))
    assert strict.plan(EGO, STRAIGHT, goals, occupancy).fail_safe


def test_the_obstacle_is_looked_up_in_the_world_frame_of_the_grid() -> None:
    """The same car, with the grid observed from a pose 5 m behind and turned: same verdicts."""
    goals = _goals(FAST_TO_STOP, [2.0, 0.0, 0.0, 0.0])
    direct = _planner().plan(EGO, STRAIGHT, goals, _parked_car(14.0))
    # a grid whose vehicle frame is at (-5, 0) facing +x still covers the car 19 m ahead of it
    shifted = _planner().plan(EGO, STRAIGHT, goals, _parked_car(14.0, pose=(-5.0, 0.0, 0.0)))
    np.testing.assert_array_equal(shifted.admissible, direct.admissible)
    assert shifted.chosen == direct.chosen
    # the car in the next lane is no obstacle for candidates along the route
    beside = _planner().plan(EGO, STRAIGHT, goals, _parked_car(14.0, y_m=5.0))
    assert beside.admissible.all() and beside.chosen == 0


def test_an_obstacle_everywhere_is_a_fail_safe_emergency_stop() -> None:
    planner = _planner()
    goals = _goals(FAST_TO_STOP, [0.0, 0.0, 0.0, 0.0])
    plan = planner.plan(EGO, STRAIGHT, goals, _everywhere())
    assert plan.fail_safe and not plan.admissible.any()
    assert planner.warm_start_controls() is None  # the stop is not a candidate: next solve is cold
    # the controlled stop is not clear either: the hardest deceleration of the control box
    assert plan.stop_decel_mps2 == pytest.approx(-planner.config.ilqr.u_min[0]) == pytest.approx(6.0)
    cmd, accel, steer = planner.act(plan, EGO.speed_mps)
    assert accel == pytest.approx(-6.0) and steer == 0.0
    assert cmd.throttle == 0.0 and cmd.brake > 0.0 and cmd.steer == 0.0
    back_accel, _ = AMAP.to_physical(cmd, EGO.speed_mps)
    assert back_accel == pytest.approx(-6.0)
    # once stopped the car is held with full brake, not a creeping zero-acceleration command
    cmd, accel, steer = planner.act(plan, 0.0)
    assert cmd == NormalisedControl(throttle=0.0, brake=1.0, steer=0.0) and accel == 0.0 and steer == 0.0


def test_fail_safe_at_standstill_holds_full_brake() -> None:
    planner = _planner()
    standing = EgoState(0.0, 0.0, 0.0, 0.0)
    plan = planner.plan(standing, STRAIGHT, _goals([[4.0, 0.0, 2.0, 0.0]], [0.0]), _everywhere())
    assert plan.fail_safe and plan.stop_decel_mps2 == pytest.approx(planner.config.fail_safe_decel_mps2)
    cmd, accel, steer = planner.act(plan, 0.0)
    assert cmd == NormalisedControl(throttle=0.0, brake=1.0, steer=0.0)
    assert (accel, steer) == (0.0, 0.0)


FAST = [[18.0, 0.0, 9.0, 0.0], [18.0, 0.5, 9.0, 0.0]]


def test_the_fail_safe_stop_is_controlled_when_it_is_clear() -> None:
    planner = _planner()
    # a car 20 m ahead: both fast candidates reach it, a 2.5 m/s^2 stop from 6 m/s (7 m in 2 s) does not
    plan = planner.plan(EGO, STRAIGHT, _goals(FAST, [0.0, 0.0]), _parked_car(20.0))
    assert plan.fail_safe and (plan.clearance_m < 0.0).all()
    assert plan.stop_decel_mps2 == pytest.approx(2.5)
    cmd, accel, steer = planner.act(plan, EGO.speed_mps)
    assert accel == pytest.approx(-2.5) and steer == 0.0 and cmd.brake > 0.0 and cmd.throttle == 0.0
    assert AMAP.to_physical(cmd, EGO.speed_mps)[0] == pytest.approx(-2.5)


def test_stop_decel_is_controlled_when_clear_and_emergency_within_the_stopping_distance() -> None:
    x0 = EGO.as_array()
    planner = _planner()
    # 2.5 m/s^2 from 6 m/s covers 7 m in the 2 s horizon: the front disc reaches 7 + 2.8 + 1.2 = 11 m
    assert planner._stop_decel(x0, _parked_car(20.0)) == pytest.approx(2.5)  # rear bumper at 17.75 m
    assert planner._stop_decel(x0, _parked_car(13.0)) == pytest.approx(6.0)  # rear bumper at 10.75 m
    assert planner._stop_decel(x0, None) == pytest.approx(2.5)
    assert planner._stop_decel(EgoState(0.0, 0.0, 0.0, 0.0).as_array(), _everywhere()) == pytest.approx(2.5)
    # both values come from the configuration: the controlled rate and the control box's limit
    cfg = PlannerConfig(fail_safe_decel_mps2=3.0, ilqr=ILQRConfig(u_min=(-8.0, -0.6)))
    custom = _planner(cfg)
    assert custom._stop_decel(x0, _parked_car(20.0)) == pytest.approx(3.0)
    assert custom._stop_decel(x0, _parked_car(12.0)) == pytest.approx(8.0)  # 6 m + 2.8 m: too close
    # nearer cars need the emergency stop, farther ones not, with one switch where the controlled
    # stop's front disc (7 m + 2.8 m) comes within min_clearance_m of the car's grown rear
    xs = np.arange(11.0, 19.0, 0.5)
    decels = np.array([planner._stop_decel(x0, _parked_car(float(x))) for x in xs])
    assert set(np.round(decels, 6)) == {2.5, 6.0}
    switch = int(np.argmax(decels == 2.5))
    assert (decels[:switch] == 6.0).all() and (decels[switch:] == 2.5).all()
    assert 12.5 <= xs[switch] <= 15.5, xs[switch]


def test_fail_safe_draws_the_least_bad_candidate() -> None:
    # a car 18 m ahead: the fast candidate drives into it, the slow one ends just short of its gap
    goals = _goals([[18.0, 0.0, 9.0, 0.0], [12.0, 0.0, 6.0, 0.0]], [3.0, 0.0])
    plan = _planner().plan(EGO, STRAIGHT, goals, _parked_car(18.0))
    assert plan.fail_safe and plan.clearance_m[1] > plan.clearance_m[0]
    assert plan.chosen == 1


def test_w_progress_prefers_the_candidate_going_further_among_admissible_ones() -> None:
    frenet = [[8.0, 0.0, 2.0, 0.0], [12.0, 0.0, 6.0, 0.0], [18.0, 0.0, 9.0, 0.0]]
    goals = _goals(frenet, [2.0, 0.0, 0.0])  # the short one is the most likely
    occupancy = _parked_car(22.0)  # the longest candidate reaches this car
    base = _planner().plan(EGO, STRAIGHT, goals, occupancy)
    assert base.admissible.tolist() == [True, True, False] and base.chosen == 0
    w = 1.0
    plan = _planner(PlannerConfig(w_progress=w)).plan(EGO, STRAIGHT, goals, occupancy)
    assert plan.admissible.tolist() == [True, True, False]
    assert plan.chosen == 1  # further than 0, and 2 (further still) is not admissible
    # the score gains exactly w * the arc length covered along the (straight) route
    progress = plan.states[:, -1, 0] - plan.states[:, 0, 0]
    np.testing.assert_allclose(plan.scores - base.scores, w * progress, atol=1e-6)
    assert progress[2] > progress[1] > progress[0] > 0.0
    # without the obstacle the longest one wins
    assert _planner(PlannerConfig(w_progress=w)).plan(EGO, STRAIGHT, goals).chosen == 2


def test_without_occupancy_the_choice_is_the_old_one() -> None:
    goals = _goals([[13.0, 1.0, 6.5, 0.0], [13.0, -1.0, 6.5, 0.0], [13.0, 7.0, 6.0, 0.0]], [-3.0, 1.0, 5.0])
    plan = _planner().plan(EGO, STRAIGHT, goals)
    assert np.isinf(plan.clearance_m).all() and plan.clearance_m.shape == (3,)
    assert plan.admissible.tolist() == [True, True, False] and plan.chosen == 1
    assert not plan.fail_safe and plan.stop_decel_mps2 == 0.0
    # the old score: w_log_prob log_prob - w_cost cost - w_route_offset mean |d| (w_progress 0);
    # along the straight route |d| = |y|
    mean_offset = np.abs(plan.states[..., 1]).mean(axis=1)
    np.testing.assert_allclose(plan.scores, goals.log_prob - 0.1 * plan.costs - 0.5 * mean_offset, atol=1e-4)
    # an empty grid changes nothing
    empty = OccupancyGrid(spec=DEFAULT_SPEC, probs=np.zeros(DEFAULT_SPEC.shape), pose=(0.0, 0.0, 0.0))
    same = _planner().plan(EGO, STRAIGHT, goals, empty)
    assert same.chosen == plan.chosen and np.isinf(same.clearance_m).all()
    np.testing.assert_array_equal(same.admissible, plan.admissible)
    np.testing.assert_allclose(same.scores, plan.scores)
    # the first action is the chosen candidate's, not a stop
    _, accel, steer = _planner().act(plan, EGO.speed_mps)
    assert (accel, steer) == tuple(plan.controls[plan.chosen, 0])
    # no admissible candidate without occupancy: fail-safe, controlled stop (nothing to be unclear about)
    off_road = _planner().plan(EGO, STRAIGHT, _goals([[13.0, 9.0, 6.0, 0.0]], [0.0]))
    assert off_road.fail_safe and off_road.stop_decel_mps2 == pytest.approx(2.5)
    assert math.isinf(off_road.clearance_m[0])


def test_static_clearance_hook_and_occupancy_combine_by_minimum() -> None:
    goals = _goals(FAST_TO_STOP, [2.0, 0.0, 0.0, 0.0])
    occupancy = _parked_car(14.0)
    hook_value = 0.8
    cfg = PlannerConfig(clearance_fn=lambda states: np.full(states.shape[0], hook_value))
    plan = _planner(cfg).plan(EGO, STRAIGHT, goals, occupancy)
    np.testing.assert_allclose(
        plan.clearance_m, np.minimum(_clearance(occupancy, plan.states, plan.dt_s), hook_value)
    )
    assert plan.admissible[plan.chosen] and plan.chosen in (2, 3)
    with pytest.raises(ValueError):
        PlannerConfig(occupancy_threshold=0.0)
    with pytest.raises(ValueError):
        PlannerConfig(fail_safe_decel_mps2=0.0)
    with pytest.raises(ValueError):
        PlannerConfig(w_progress=-1.0)


def test_the_clearance_horizon_checks_the_extension_against_the_last_channel() -> None:
    """A candidate that ends its 2 s at speed just short of a standing car is admissible when
    only the horizon is checked, and not when its 1 s extension at that speed is too."""
    goals = _goals([[13.0, 0.0, 6.5, 0.0], [6.0, 0.0, 0.0, 0.0]], [2.0, 0.0])
    free = _planner().plan(EGO, STRAIGHT, goals)
    end_x = float(free.states[0, -1, 0])
    # a standing car whose rear bumper is 1.5 m past where the fast candidate's front disc ends
    cfg = PlannerConfig()
    occupancy = _parked_car(end_x + cfg.body_front_m + cfg.front_margin_m + 1.5 + 2.25)
    plain = _planner().plan(EGO, STRAIGHT, goals, occupancy)
    assert plain.admissible[0] and plain.chosen == 0
    horizon = _planner(PlannerConfig(clearance_horizon_s=3.0)).plan(EGO, STRAIGHT, goals, occupancy)
    assert not horizon.admissible[0] and horizon.admissible[1] and horizon.chosen == 1
    # the slow candidate's extension reaches only as far as its final speed carries it in 1 s
    v_end = float(horizon.states[1, -1, 2])
    assert 0.0 <= plain.clearance_m[1] - horizon.clearance_m[1] <= v_end * cfg.clearance_extension_s + 0.5


def test_the_speed_margin_takes_room_from_fast_passes_only() -> None:
    goals = _goals(FAST_TO_STOP, [2.0, 0.0, 0.0, 0.0])
    occupancy = _parked_car(14.0, y_m=3.2)  # beside the route, in the next lane
    plain = _planner().plan(EGO, STRAIGHT, goals, occupancy)
    margin = _planner(PlannerConfig(clearance_speed_margin_s=0.3)).plan(EGO, STRAIGHT, goals, occupancy)
    assert np.all(margin.clearance_m <= plain.clearance_m + 1e-9)
    fast, stop = 0, 3
    lost = plain.clearance_m - margin.clearance_m
    assert lost[fast] > lost[stop] >= 0.0  # the faster pass loses more room


def test_the_soft_clearance_cost_prefers_the_slower_pass_and_never_changes_admissibility() -> None:
    """A car in the next lane: every candidate is admissible; with the soft cost the fast pass
    (closest, at speed) pays most and a slower candidate wins; its score drop is exactly the
    deficit of the speed-charged clearance below the comfort distance."""
    goals = _goals(FAST_TO_STOP, [2.0, 0.0, 0.0, 0.0])
    occupancy = _parked_car(14.0, y_m=3.2)
    plain = _planner().plan(EGO, STRAIGHT, goals, occupancy)
    assert plain.admissible.all() and plain.chosen == 0
    cfg = PlannerConfig(w_clearance=2.0, comfort_clearance_m=2.5, comfort_time_gap_s=0.5)
    soft = _planner(cfg).plan(EGO, STRAIGHT, goals, occupancy)
    np.testing.assert_array_equal(soft.admissible, plain.admissible)
    np.testing.assert_allclose(soft.clearance_m, plain.clearance_m)
    charged = _planner(PlannerConfig(clearance_speed_margin_s=cfg.comfort_time_gap_s)).plan(
        EGO, STRAIGHT, goals, occupancy
    )
    deficit = np.maximum(0.0, cfg.comfort_clearance_m - charged.clearance_m)
    np.testing.assert_allclose(plain.scores - soft.scores, cfg.w_clearance * deficit, atol=1e-9)
    assert deficit[0] > deficit[3] and soft.chosen != 0
    # far from everything the cost is zero and the choice is the plain one
    far = _parked_car(40.0, y_m=12.0)
    assert (
        _planner(cfg).plan(EGO, STRAIGHT, goals, far).chosen
        == _planner().plan(EGO, STRAIGHT, goals, far).chosen
    )


def test_the_soft_clearance_settings_are_validated() -> None:
    with pytest.raises(ValueError, match="w_clearance"):
        PlannerConfig(w_clearance=-1.0)
    with pytest.raises(ValueError, match="comfort_time_gap_s"):
        PlannerConfig(comfort_time_gap_s=math.nan)


def test_the_motion_tracker_rules_out_crossing_in_front_of_a_car_the_network_sees_only_now() -> None:
    """A car crossing from the left at 7 m/s, seen in the present channel only (empty future
    channels): without the tracker the fast candidate, which reaches the crossing point when
    the car does, is admissible; with it (0.5 s of history) it is not, and a slower one wins."""
    goals = _goals(FAST_TO_STOP, [2.0, 0.0, 0.0, 0.0])
    empty = [np.zeros((0, 7))] * (len(DEFAULT_SPEC.times_s) - 1)

    def seen_at(t_s: float) -> OccupancyGrid:
        car = np.array([[14.0, 12.0 - 7.0 * t_s, -math.pi / 2, 4.5, 2.0, 0.0, 1.0]])  # on the route 1.2 s on
        return rasterize_boxes(DEFAULT_SPEC, (0.0, 0.0, 0.0), [car, *empty])

    plain, tracked = _planner(), _planner(PlannerConfig(motion_min_speed_mps=1.0))
    for k in range(11):
        t = 0.05 * k
        without = plain.plan(EGO, STRAIGHT, goals, seen_at(t), time_s=t)
        with_motion = tracked.plan(EGO, STRAIGHT, goals, seen_at(t), time_s=t)
    assert without.admissible[0] and without.chosen == 0
    assert not with_motion.admissible[0] and not with_motion.fail_safe
    assert (
        with_motion.chosen != 0 and with_motion.states[with_motion.chosen, -1, 2] < without.states[0, -1, 2]
    )
    tracked.reset()  # a new episode forgets the tracks
    assert tracked.plan(EGO, STRAIGHT, goals, seen_at(0.5), time_s=0.5).admissible[0]


def test_the_default_thresholds_count_a_faint_cell_only_within_the_near_range() -> None:
    """Defaults: occupied from p >= 0.6, within ``near_range_m`` (8 m) ahead from p >= 0.5."""
    cfg = PlannerConfig()
    assert (cfg.occupancy_threshold, cfg.near_occupancy_threshold, cfg.near_range_m) == (0.6, 0.5, 8.0)
    goals = _goals(FAST_TO_STOP, [2.0, 0.0, 0.0, 0.0])
    for car_x_m, blocks in ((14.0, False), (7.0, True)):  # rear bumper at 11.75 m / 4.75 m ahead
        faint = _parked_car(car_x_m)
        faint = OccupancyGrid(spec=faint.spec, probs=0.55 * faint.probs, pose=faint.pose)
        plan = _planner().plan(EGO, STRAIGHT, goals, faint)
        assert bool(plan.fail_safe or not plan.admissible[0]) == blocks, car_x_m
        strong = _planner().plan(EGO, STRAIGHT, goals, _parked_car(car_x_m))
        assert not strong.admissible[0]  # a confident car rules out the fast candidate at any range
