"""The still scene (``services.core.still_scene.StillScene``, ``PlannerConfig.still_scene_s``): a
slow ego whose surroundings have not moved for a while stops believing the network's predicted
motion of them (a car waiting for the ego, predicted to drive off into its path every frame),
and still counts everything where it stands; anything that moves brings the prediction back."""

from __future__ import annotations

import numpy as np
import pytest

from services.core.actuation import ActuationMap, ActuationParams
from services.core.occupancy import DEFAULT_SPEC, OccupancyGrid, rasterize_boxes
from services.core.still_scene import StillScene
from services.core.types import EgoState, Route
from services.mpc.planner import Planner, PlannerConfig, goal_set_from_frenet

DT_S = 0.05
TIMES = len(DEFAULT_SPEC.times_s)
# a car waiting on the left at a junction, 9 m ahead, its nose 2 m from the ego's lane centre ...
WAITING = np.array([[9.0, 4.5, -np.pi / 2, 4.5, 1.9, 0.0, 1.0]])
# ... which the network predicts to drive off across the ego's lane (y from 4.5 m to -3.5 m in 2 s)
PREDICTED = [np.array([[9.0, 4.5 - 4.0 * t, -np.pi / 2, 4.5, 1.9, 0.0, 1.0]]) for t in DEFAULT_SPEC.times_s]
FAR = np.array([[30.0, -10.0, 0.0, 4.5, 1.9, 0.0, 1.0]])  # predicted far away (beyond 15 m)


def _grid(
    boxes_per_time: list[np.ndarray], pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
) -> OccupancyGrid:
    """The boxes (world frame) per channel at p = 0.95, seen from ``pose``."""
    probs = 0.95 * rasterize_boxes(DEFAULT_SPEC, pose, boxes_per_time).probs
    return OccupancyGrid(spec=DEFAULT_SPEC, probs=probs, pose=pose)


def _watch(still: StillScene, grids, speed_mps: float = 0.0, t0: float = 0.0) -> list[OccupancyGrid]:
    return [still.update(g, speed_mps, t0 + i * DT_S) for i, g in enumerate(grids)]


def test_off_by_default_and_bad_settings_are_refused() -> None:
    grid = _grid(PREDICTED)
    still = StillScene()
    assert not still.enabled
    assert all(out is grid for out in _watch(still, [grid] * 100))
    for bad in ({"still_s": -1.0}, {"threshold": 0.0}, {"max_changed_cells": -1}, {"radius_m": float("nan")}):
        with pytest.raises(ValueError):
            StillScene(**bad)


def test_a_scene_unchanged_for_still_s_drops_the_predicted_motion_near_the_ego_only() -> None:
    grid = _grid([np.concatenate([p, FAR]) for p in PREDICTED])
    still = StillScene(still_s=2.0)
    outs = _watch(still, [grid] * 61)  # 3 s of observations
    first = next(i for i, o in enumerate(outs) if o is not grid)
    assert first * DT_S == pytest.approx(2.0, abs=1e-9)
    assert still.active
    out = outs[-1]
    xc, yc = DEFAULT_SPEC.cell_centres()
    near = (xc[:, None] ** 2 + yc[None, :] ** 2) <= 15.0**2
    for ch in range(1, TIMES):
        assert np.array_equal(out.probs[ch][near], grid.probs[0][near])  # what stands goes on standing
        assert np.array_equal(out.probs[ch][~near], grid.probs[ch][~near])  # far prediction kept
    assert np.array_equal(out.probs[0], grid.probs[0])  # the present is never changed
    assert (grid.probs[TIMES - 1][~near] > 0.5).any()  # (the far car was there to keep)


def test_anything_moving_near_the_ego_keeps_the_prediction() -> None:
    still = StillScene(still_s=1.0)
    grids = []
    for i in range(80):  # the waiting car creeps forward at 1 m/s
        y = 4.5 - 1.0 * i * DT_S
        grids.append(
            _grid(
                [np.array([[9.0, y - 4.0 * t, -np.pi / 2, 4.5, 1.9, 0.0, 1.0]]) for t in DEFAULT_SPEC.times_s]
            )
        )
    outs = _watch(still, grids)
    assert all(o is g for o, g in zip(outs, grids, strict=True))


def test_a_crawling_ego_sees_the_same_still_scene_in_world_coordinates() -> None:
    still = StillScene(still_s=2.0)
    grids = [_grid(PREDICTED, pose=(0.02 * i, 0.0, 0.0)) for i in range(61)]  # 0.4 m/s
    outs = _watch(still, grids, speed_mps=0.4)
    assert outs[-1] is not grids[-1] and still.active


def test_the_rule_holds_while_moving_off_slowly_then_ends() -> None:
    grid = _grid(PREDICTED)
    still = StillScene(still_s=1.0, release_s=1.0)
    _watch(still, [grid] * 30)
    assert still.active
    t = 30 * DT_S
    assert still.update(grid, 1.5, t) is not grid  # moving off: released for release_s
    assert still.update(grid, 1.5, t + 0.5) is not grid
    assert still.update(grid, 1.5, t + 1.2) is grid  # release over
    _watch(still, [grid] * 30, t0=t + 2.0)
    assert still.active
    assert still.update(grid, 2.5, t + 4.0) is grid  # faster than release_speed_mps
    assert not still.active


def test_a_step_back_in_time_or_reset_starts_afresh() -> None:
    grid = _grid(PREDICTED)
    still = StillScene(still_s=1.0)
    _watch(still, [grid] * 30)
    assert still.active
    assert still.update(grid, 0.0, 0.0) is grid  # time went back: a new episode
    still.reset()
    assert still.update(grid, 0.0, 10.0) is grid


# the planner: a stopped ego turning nothing, whose lane the waiting car is predicted to cross
LANE = Route(np.column_stack([np.arange(0.0, 80.0, 2.0), np.zeros(40)]), road_half_width_m=1.75)
STOPPED = EgoState(0.0, 0.0, 0.0, 0.0)
GOALS = goal_set_from_frenet(LANE, np.array([[12.0, 0.0, 4.0, 0.0], [16.0, 0.0, 5.0, 0.0]]))
AMAP = ActuationMap(ActuationParams())
PARKED_AHEAD = np.array([[3.55 + 1.0 + 2.25, 0.0, 0.0, 4.5, 1.9, 0.0, 1.0]])  # 1 m from the bumper


def _hold(planner: Planner, grid: OccupancyGrid, seconds: float) -> list:
    steps = int(round(seconds / DT_S))
    return [planner.plan(STOPPED, LANE, GOALS, occupancy=grid, time_s=i * DT_S) for i in range(steps + 1)]


def test_without_the_rule_the_predicted_crossing_holds_the_ego_for_good() -> None:
    plans = _hold(Planner(PlannerConfig(), actuation=AMAP), _grid(PREDICTED), 6.0)
    assert all(p.fail_safe for p in plans)


def test_with_the_rule_the_ego_moves_off_once_the_scene_has_been_still() -> None:
    planner = Planner(PlannerConfig(still_scene_s=3.0), actuation=AMAP)
    plans = _hold(planner, _grid(PREDICTED), 4.0)
    first = next(i for i, p in enumerate(plans) if not p.fail_safe)
    assert first * DT_S == pytest.approx(3.0, abs=1e-9)
    assert all(p.fail_safe for p in plans[:first]) and planner.still_scene
    assert planner.act(plans[first], 0.0)[1] > 0.0  # it pulls away


def test_the_rule_never_drives_into_what_stands_there() -> None:
    planner = Planner(PlannerConfig(still_scene_s=1.0), actuation=AMAP)
    plans = _hold(planner, _grid([PARKED_AHEAD] * TIMES), 3.0)
    assert planner.still_scene
    assert all(p.fail_safe or p.states[p.chosen, -1, 0] < 1.0 for p in plans)


def test_the_dilation_is_scipys_3x3_binary_dilation() -> None:
    from scipy.ndimage import binary_dilation

    from services.core.still_scene import _dilate

    rng = np.random.default_rng(3)
    for density in (0.02, 0.3, 0.9):
        mask = rng.random((80, 80)) < density
        assert np.array_equal(_dilate(mask), binary_dilation(mask, structure=np.ones((3, 3), dtype=bool)))


def test_grid_cells_to_world_and_back_round_trip() -> None:
    grid = _grid(PREDICTED, pose=(12.0, -3.0, 0.7))
    ii, jj = np.nonzero(grid.probs[0] > 0.5)
    i, j, inside = grid.cell_index(grid.cell_world_xy(ii, jj))
    assert inside.all() and np.array_equal(i, ii) and np.array_equal(j, jj)
    _, _, outside = grid.cell_index(np.array([[12.0 - 5.0 * np.cos(0.7), -3.0 - 5.0 * np.sin(0.7)]]))
    assert not outside.any()  # 5 m behind the rear axle is off the grid
