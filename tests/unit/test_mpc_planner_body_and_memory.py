"""The planner's road band checked on the body's corners, the clearance margin ahead of the
bumper, and the near-range occupancy memory (:class:`services.core.occupancy.NearRangeMemory`)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.core.actuation import ActuationMap, ActuationParams
from services.core.occupancy import DEFAULT_SPEC, NearRangeMemory, OccupancyGrid, rasterize_boxes
from services.core.spline import CubicSplinePath
from services.core.types import EgoState, Route
from services.mpc.planner import Planner, PlannerConfig, goal_set_from_frenet

AMAP = ActuationMap(ActuationParams())
LANE = Route(np.column_stack([np.arange(0.0, 80.0, 2.0), np.zeros(40)]), road_half_width_m=1.75)


def _planner(**overrides) -> Planner:
    return Planner(PlannerConfig(**overrides), actuation=AMAP)


def _grid(boxes: np.ndarray, pose=(0.0, 0.0, 0.0)) -> OccupancyGrid:
    return rasterize_boxes(DEFAULT_SPEC, pose, [boxes] * len(DEFAULT_SPEC.times_s))


# ---------------------------------------------------------------- the body in the road band


def test_body_corners_decide_admissibility_not_the_rear_axle() -> None:
    ego = EgoState(0.0, 0.0, 5.0, 0.0)
    # a goal 1.2 m right of the lane centre: the axle stays inside 1.75 m, the body does not
    goals = goal_set_from_frenet(LANE, np.array([[12.0, 0.0, 5.0, 0.0], [12.0, -1.2, 5.0, 0.0]]))
    body = _planner().plan(ego, LANE, goals)
    assert body.admissible.tolist() == [True, False]
    assert body.max_route_offset_m[1] < LANE.road_half_width_m  # the axle alone would pass it
    axle_only = _planner(body_front_m=0.0, body_rear_m=0.0, body_half_width_m=0.0).plan(ego, LANE, goals)
    assert axle_only.admissible.tolist() == [True, True]


def test_body_offsets_are_the_corners_distance_from_the_route() -> None:
    planner = _planner()
    path = CubicSplinePath(LANE.waypoints_xy_m)
    yaw = 0.3
    states = np.array([[[10.0, 0.5, 4.0, yaw]]])
    cfg = planner.config
    corners_y = [
        0.5 + a * math.sin(yaw) + b * math.cos(yaw)
        for a in (cfg.body_front_m, -cfg.body_rear_m)
        for b in (cfg.body_half_width_m, -cfg.body_half_width_m)
    ]
    assert planner._body_offsets(states, path)[0, 0] == pytest.approx(
        max(abs(y) for y in corners_y), abs=1e-6
    )


def test_a_car_with_a_corner_out_of_the_band_may_turn_back_in() -> None:
    # the ego 1.3 m right of the centre, heading back in: its rear corner swings out a little
    ego = EgoState(0.0, -1.3, 4.0, 0.15)
    goals = goal_set_from_frenet(LANE, np.array([[10.0, 0.0, 4.0, 0.0], [10.0, -2.5, 4.0, 0.0]]))
    plan = _planner(creep_after_s=0.0).plan(ego, LANE, goals)
    assert plan.admissible.tolist() == [True, False] and not plan.fail_safe


def test_swept_widening_is_the_outer_front_corner_geometry_of_a_car_on_the_curve() -> None:
    planner = _planner()
    cfg = planner.config
    radius_m = 7.0
    theta = np.linspace(0.0, np.pi / 2.0, 60)
    arc = Route(np.column_stack([radius_m * np.sin(theta), radius_m * (1.0 - np.cos(theta))]), 1.75)
    path = CubicSplinePath(arc.waypoints_xy_m)
    f, w = cfg.body_front_m, cfg.body_half_width_m
    expected = math.hypot(radius_m + w, f) - (radius_m + w)  # rear axle on the arc, body tangent
    widening = planner._swept_widening(path, np.array([path.length_m / 2.0]))[0]
    assert widening == pytest.approx(expected, rel=0.02)
    assert planner._swept_widening(CubicSplinePath(LANE.waypoints_xy_m), np.array([20.0]))[0] == 0.0


def test_following_a_tight_turn_exactly_is_admissible_only_with_the_swept_path_allowance() -> None:
    radius_m = 5.0  # a tight junction turn: the outer front corner sweeps 1.84 m out, past 1.75 m
    theta = np.linspace(0.0, np.pi / 2.0, 40)[1:]
    lead_in = np.column_stack([np.linspace(-10.0, 0.0, 11), np.zeros(11)])
    turn = np.column_stack([radius_m * np.sin(theta), radius_m * (1.0 - np.cos(theta))])
    bend = Route(np.concatenate([lead_in, turn]), 1.75)
    path = CubicSplinePath(bend.waypoints_xy_m)
    s = np.linspace(4.0, path.length_m - 1.0, 25)  # from the straight into the turn
    xy = path.position(s)
    states = np.concatenate([xy, np.full((25, 1), 3.0), path.heading(s)[:, None]], axis=1)[None]
    strict, allowed = _planner(), _planner(swept_path_allowance=1.0)
    assert strict._body_offsets(states, path)[0, 0] < 1.0  # it starts inside the band
    assert strict._route_fit(states, path, bend).in_band.tolist() == [False]
    assert allowed._route_fit(states, path, bend).in_band.tolist() == [True]
    # on a straight road the allowance changes nothing
    goals = goal_set_from_frenet(LANE, np.array([[12.0, 0.0, 5.0, 0.0], [12.0, -1.2, 5.0, 0.0]]))
    ego = EgoState(0.0, 0.0, 5.0, 0.0)
    assert _planner(swept_path_allowance=1.0).plan(ego, LANE, goals).admissible.tolist() == [True, False]


# ---------------------------------------------------------------- the margin ahead of the bumper


def test_the_front_margin_keeps_a_standing_car_further_away() -> None:
    cfg = PlannerConfig()
    # a car whose rear end is 1.3 m ahead of the ego's front bumper
    rear_x = cfg.body_front_m + 1.3
    box = np.array([[rear_x + 2.25, 0.0, 0.0, 4.5, 1.9, 0.0, 1.0]])
    states = np.zeros((1, 41, 4))
    with_margin = _planner(front_margin_m=1.0)._clearance(states, _grid(box))[0]
    without = _planner(front_margin_m=0.0)._clearance(states, _grid(box))[0]
    assert without >= cfg.min_clearance_m > with_margin
    # the margin disc reaches front_margin_m past the bumper: its gap is about 1.3 - 1.0 m, less
    # the half cell by which labels are dilated and the half cell the clearance subtracts
    assert with_margin == pytest.approx(
        1.3 - 1.0 - DEFAULT_SPEC.resolution_m, abs=DEFAULT_SPEC.resolution_m / 2
    )


# ---------------------------------------------------------------- the near-range memory

CAR_AHEAD = np.array([[9.0, 0.0, 0.0, 4.5, 1.9, 0.0, 1.0]])  # world frame; rear end at x = 6.75 m


def _fading(pose_x_m: float, support_p: float) -> OccupancyGrid:
    """What the network gives as the ego closes in: nothing certain, a faint blob on the car."""
    spec = DEFAULT_SPEC
    truth = rasterize_boxes(spec, (pose_x_m, 0.0, 0.0), [CAR_AHEAD] * len(spec.times_s)).probs
    return OccupancyGrid(spec=spec, probs=(truth * support_p).astype(np.float32), pose=(pose_x_m, 0.0, 0.0))


def _rear_edge_m(grid: OccupancyGrid, threshold: float = 0.5) -> float:
    xc, yc = grid.spec.cell_centres()
    occupied = grid.probs[0][:, np.abs(yc) < 1.0] >= threshold
    rows = np.flatnonzero(occupied.any(axis=1))
    return float(xc[rows[0]]) if len(rows) else math.inf


def test_memory_keeps_a_car_the_network_loses_at_its_world_position() -> None:
    memory = NearRangeMemory()
    seen = rasterize_boxes(DEFAULT_SPEC, (1.5, 0.0, 0.0), [CAR_AHEAD] * len(DEFAULT_SPEC.times_s))
    memory.fuse(seen, time_s=0.0)  # the rear end 5.25 m ahead, in the zone, seen for sure
    # then the ego creeps 1 cm per step for 2 s: each step far less than a 0.5 m cell
    for k in range(1, 41):
        x = 1.5 + 0.01 * k
        fused = memory.fuse(_fading(x, support_p=0.3), time_s=0.05 * k)
        assert _rear_edge_m(_fading(x, 0.3)) == math.inf  # the network alone sees nothing certain
    # the remembered rear end moved 0.4 m closer with the ego's motion (no nearest-cell drift)
    assert _rear_edge_m(fused) == pytest.approx(6.75 - 1.9, abs=DEFAULT_SPEC.resolution_m)
    assert fused.probs[-1].max() == pytest.approx(1.0)  # every time channel holds it


def test_memory_forgets_without_support_after_max_hold_and_after_a_gap() -> None:
    seen = rasterize_boxes(DEFAULT_SPEC, (1.5, 0.0, 0.0), [CAR_AHEAD] * len(DEFAULT_SPEC.times_s))
    gone = OccupancyGrid(spec=DEFAULT_SPEC, probs=np.zeros(DEFAULT_SPEC.shape), pose=(1.5, 0.0, 0.0))
    memory = NearRangeMemory()
    memory.fuse(seen, 0.0)
    assert _rear_edge_m(memory.fuse(gone, 0.05)) == math.inf  # the car left: nothing supports it

    memory = NearRangeMemory(max_hold_s=1.0)
    memory.fuse(seen, 0.0)
    held = [_rear_edge_m(memory.fuse(_fading(1.5, 0.3), 0.05 * k)) for k in range(1, 30)]
    assert held[10] < math.inf and held[-1] == math.inf  # kept 1 s, then let go

    memory = NearRangeMemory()
    memory.fuse(seen, 0.0)
    assert _rear_edge_m(memory.fuse(_fading(1.5, 0.3), 2.0)) == math.inf  # a 2 s gap restarts it


def test_memory_only_covers_the_zone_and_can_be_turned_off() -> None:
    far = np.array([[20.0, 0.0, 0.0, 4.5, 1.9, 0.0, 1.0]])
    memory = NearRangeMemory()
    memory.fuse(_grid(far), 0.0)
    faint = OccupancyGrid(
        spec=DEFAULT_SPEC, probs=(_grid(far).probs * 0.3).astype(np.float32), pose=(0.0, 0.0, 0.0)
    )
    assert _rear_edge_m(memory.fuse(faint, 0.05)) == math.inf  # 17.75 m ahead is not the near zone
    off = NearRangeMemory(near_m=0.0)
    grid = _grid(CAR_AHEAD)
    assert off.fuse(grid, 0.0) is grid


def test_planner_resets_its_memory_with_the_episode() -> None:
    planner = _planner(memory_near_m=8.0)
    seen = rasterize_boxes(DEFAULT_SPEC, (1.5, 0.0, 0.0), [CAR_AHEAD] * len(DEFAULT_SPEC.times_s))
    ego = EgoState(1.5, 0.0, 0.0, 0.0)
    goals = goal_set_from_frenet(LANE, np.array([[6.0, 0.0, 2.0, 0.0]]))
    planner.plan(ego, LANE, goals, seen, time_s=0.0)
    assert planner._memory.remembered_points() > 0
    planner.reset()
    assert planner._memory.remembered_points() == 0


@pytest.mark.parametrize("field", ["near_m", "support_p", "support_radius_m", "max_hold_s", "max_gap_s"])
def test_memory_refuses_negative_settings(field: str) -> None:
    with pytest.raises(ValueError, match=field):
        NearRangeMemory(**{field: -1.0})
