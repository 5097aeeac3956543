"""The fail-safe hold release (``PlannerConfig.release_hold_m``): a stopped car whose own
position is already within ``min_clearance_m`` of an occupied cell may move off when the move
gets it no closer to any occupied cell than standing still; it still holds for what is ahead."""

from __future__ import annotations

import numpy as np
import pytest

from services.core.actuation import ActuationMap, ActuationParams
from services.core.occupancy import DEFAULT_SPEC, OccupancyGrid, rasterize_boxes
from services.core.types import EgoState, Route
from services.mpc.planner import Planner, PlannerConfig, goal_set_from_frenet

AMAP = ActuationMap(ActuationParams())
LANE = Route(np.column_stack([np.arange(0.0, 80.0, 2.0), np.zeros(40)]), road_half_width_m=1.75)
STOPPED = EgoState(0.0, 0.0, 0.0, 0.0)
GOALS = goal_set_from_frenet(LANE, np.array([[10.0, 0.0, 4.0, 0.0], [14.0, 0.0, 5.0, 0.0]]))


def _planner(**overrides) -> Planner:
    return Planner(PlannerConfig(creep_after_s=0.0, **overrides), actuation=AMAP)


def _grid(boxes: np.ndarray) -> OccupancyGrid:
    """The same boxes ``[x, y, yaw, length, width, speed, ...]`` in every time channel."""
    return rasterize_boxes(DEFAULT_SPEC, (0.0, 0.0, 0.0), [boxes] * len(DEFAULT_SPEC.times_s))


# a pedestrian standing just left of the ego's middle, closer than min_clearance_m to its discs
BESIDE = np.array([[1.4, 1.55, 0.0, 0.5, 0.5, 0.0, 2.0]])
# a car standing 0.6 m ahead of the ego's front bumper
AHEAD = np.array([[3.55 + 0.6 + 2.25, 0.0, 0.0, 4.5, 1.9, 0.0, 1.0]])


def test_standing_beside_an_occupied_cell_holds_without_the_release() -> None:
    plan = _planner(release_hold_m=-1.0).plan(STOPPED, LANE, GOALS, occupancy=_grid(BESIDE))
    assert plan.fail_safe and not plan.admissible.any()
    assert plan.clearance_m.max() < PlannerConfig().min_clearance_m


def test_the_release_lets_a_stopped_car_drive_away_from_a_cell_beside_it() -> None:
    planner = _planner(release_hold_m=0.0)
    grid = _grid(BESIDE)
    plan = planner.plan(STOPPED, LANE, GOALS, occupancy=grid)
    assert not plan.fail_safe and plan.admissible.all()
    # what made them admissible: no candidate gets closer than standing still
    stand = planner._hold_clearance(np.asarray(STOPPED.as_array()), grid)
    assert stand < planner.config.min_clearance_m
    assert np.all(plan.clearance_m >= stand)
    accel = planner.act(plan, 0.0)[1]
    assert accel > 0.0


def test_the_release_does_not_drive_a_stopped_car_into_what_is_ahead() -> None:
    plan = _planner(release_hold_m=0.0).plan(STOPPED, LANE, GOALS, occupancy=_grid(AHEAD))
    assert plan.fail_safe and not plan.admissible.any()


def test_the_release_applies_only_while_stopped() -> None:
    moving = EgoState(0.0, 0.0, 3.0, 0.0)
    planner = _planner(release_hold_m=0.0)
    grid = _grid(BESIDE)
    assert planner._hold_clearance(np.asarray(moving.as_array()), grid) == planner.config.min_clearance_m
    assert planner.plan(moving, LANE, GOALS, occupancy=grid).fail_safe


def test_a_clear_stop_needs_the_usual_clearance() -> None:
    planner = _planner(release_hold_m=0.0)
    empty = _grid(np.zeros((0, 7)))
    assert planner._hold_clearance(np.asarray(STOPPED.as_array()), empty) == planner.config.min_clearance_m


def test_release_hold_m_must_be_finite() -> None:
    with pytest.raises(ValueError, match="release_hold_m"):
        PlannerConfig(release_hold_m=float("nan"))
