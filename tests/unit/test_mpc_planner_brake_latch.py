"""The brake latch (``PlannerConfig.brake_latch_s``): after a fail-safe plan, until the car has
stopped or the latch has run out, a candidate is admissible only with at least
``brake_latch_clearance_m`` of occupancy clearance, so that a car braking for something crossing
ahead does not roll on with a candidate that passes it at 0.5 m."""

from __future__ import annotations

import numpy as np
import pytest

from services.core.actuation import ActuationMap, ActuationParams
from services.core.occupancy import DEFAULT_SPEC, OccupancyGrid, rasterize_boxes
from services.core.types import EgoState, Route
from services.mpc.planner import Planner, PlannerConfig, goal_set_from_frenet

AMAP = ActuationMap(ActuationParams())
LANE = Route(np.column_stack([np.arange(0.0, 80.0, 2.0), np.zeros(40)]), road_half_width_m=1.75)
GOALS = goal_set_from_frenet(LANE, np.array([[10.0, 0.0, 4.0, 0.0], [14.0, 0.0, 5.0, 0.0]]))
MOVING = EgoState(0.0, 0.0, 4.0, 0.0)
STOPPED = EgoState(0.0, 0.0, 0.0, 0.0)
DT_S = 0.05
AHEAD = np.array([[3.55 + 1.0 + 2.25, 0.0, 0.0, 4.5, 1.9, 0.0, 1.0]])  # in the lane: nothing admissible
CLOSE = np.array([[8.0, 3.0, 0.0, 4.5, 1.9, 0.0, 1.0]])  # beside the lane: clearance 0.55 m
ROOMY = np.array([[8.0, 3.5, 0.0, 4.5, 1.9, 0.0, 1.0]])  # further out: clearance 1.05 m


def _grid(boxes: np.ndarray) -> OccupancyGrid:
    times = len(DEFAULT_SPEC.times_s)
    probs = 0.95 * rasterize_boxes(DEFAULT_SPEC, (0.0, 0.0, 0.0), [boxes] * times).probs
    return OccupancyGrid(spec=DEFAULT_SPEC, probs=probs, pose=(0.0, 0.0, 0.0))


def _after_a_fail_safe(config: PlannerConfig, ego: EgoState, boxes: np.ndarray, steps: int = 1) -> list:
    """One fail-safe plan (a car ahead), then ``steps`` plans against ``boxes``."""
    planner = Planner(config, actuation=AMAP)
    assert planner.plan(MOVING, LANE, GOALS, occupancy=_grid(AHEAD), time_s=0.0).fail_safe
    return [
        planner.plan(ego, LANE, GOALS, occupancy=_grid(boxes), time_s=(i + 1) * DT_S) for i in range(steps)
    ]


def test_without_the_latch_a_close_pass_is_taken_right_after_a_fail_safe() -> None:
    (plan,) = _after_a_fail_safe(PlannerConfig(), MOVING, CLOSE)
    assert not plan.fail_safe
    chosen = plan.clearance_m[plan.chosen]
    assert PlannerConfig().min_clearance_m <= chosen < 1.0


def test_the_latch_keeps_braking_past_a_close_candidate_until_it_runs_out() -> None:
    config = PlannerConfig(brake_latch_s=1.0, brake_latch_clearance_m=1.0)
    plans = _after_a_fail_safe(config, MOVING, CLOSE, steps=30)
    held = [p.fail_safe for p in plans]
    latched = int(round(1.0 / DT_S))
    assert all(held[:latched]) and not any(held[latched:])


def test_the_latch_admits_a_candidate_with_room_and_ends_once_stopped() -> None:
    config = PlannerConfig(brake_latch_s=1.0, brake_latch_clearance_m=1.0)
    (roomy,) = _after_a_fail_safe(config, MOVING, ROOMY)
    assert not roomy.fail_safe and roomy.clearance_m[roomy.chosen] >= 1.0
    (stopped,) = _after_a_fail_safe(config, STOPPED, CLOSE)
    assert not stopped.fail_safe


def test_reset_forgets_the_latch_and_bad_settings_are_refused() -> None:
    planner = Planner(PlannerConfig(brake_latch_s=1.0), actuation=AMAP)
    assert planner.plan(MOVING, LANE, GOALS, occupancy=_grid(AHEAD), time_s=0.0).fail_safe
    planner.reset()
    assert not planner.plan(MOVING, LANE, GOALS, occupancy=_grid(CLOSE), time_s=0.05).fail_safe
    with pytest.raises(ValueError, match="brake_latch_s"):
        PlannerConfig(brake_latch_s=-1.0)
