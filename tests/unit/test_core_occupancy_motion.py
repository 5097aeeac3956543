"""The occupancy blob tracker: velocities from successive grids, extrapolation into the future
channels, and what it must leave alone (static objects seen from a moving ego, cut blobs)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.core.occupancy import DEFAULT_SPEC, OccupancyGrid, rasterize_boxes
from services.core.occupancy_motion import OccupancyMotion

DT = 0.05
EMPTY = np.zeros((0, 7))


def _present_only(pose, box: np.ndarray) -> OccupancyGrid:
    """A grid whose present channel holds ``box`` and whose future channels are empty (the
    network's weak future prediction at its worst)."""
    return rasterize_boxes(DEFAULT_SPEC, pose, [box[None, :]] + [EMPTY] * (len(DEFAULT_SPEC.times_s) - 1))


def _car(x_m: float, y_m: float, yaw_rad: float = 0.0) -> np.ndarray:
    return np.array([x_m, y_m, yaw_rad, 4.5, 2.0, 0.0, 1.0])


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def test_a_crossing_car_is_extrapolated_to_where_it_will_be() -> None:
    """A car crossing from the left at 7 m/s, 20 m ahead, seen by a standing ego for 0.5 s: the
    tracker's velocity is the car's, and its +1 s and +2 s channels hold the car where it will
    be (checked against the rasterised truth at those times)."""
    tracker = OccupancyMotion(min_speed_mps=1.0)
    pose = (0.0, 0.0, 0.0)
    vy = -7.0
    out = grid = None
    for k in range(11):
        t = k * DT
        grid = _present_only(pose, _car(20.0, 10.0 + vy * t, -math.pi / 2))
        out = tracker.update(grid, t)
    assert out is not None and grid is not None
    (vx_est, vy_est), *rest = tracker.velocities()
    assert not rest
    assert vx_est == pytest.approx(0.0, abs=0.3) and vy_est == pytest.approx(vy, abs=0.3)
    t_now = 10 * DT
    for ch, tau in enumerate(DEFAULT_SPEC.times_s):
        if tau == 0.0:
            continue
        truth = _present_only(pose, _car(20.0, 10.0 + vy * (t_now + tau), -math.pi / 2)).probs[0] > 0.5
        assert _iou(out.probs[ch] > 0.5, truth) > 0.6, tau
    np.testing.assert_array_equal(out.probs[0], grid.probs[0])  # the present channel is untouched


def test_a_parked_car_seen_from_a_moving_ego_stays_put() -> None:
    """The ego drives at 7 m/s towards a parked car: the grids move, the world does not, so the
    velocity is ~0 and the future channels are left as the network made them."""
    tracker = OccupancyMotion(min_speed_mps=1.0)
    out = grid = None
    for k in range(12):
        t = k * DT
        grid = _present_only((7.0 * t, 0.0, 0.0), _car(30.0, 3.5))
        out = tracker.update(grid, t)
    assert out is not None and grid is not None
    (vx, vy), *_ = tracker.velocities()
    assert math.hypot(vx, vy) < 0.5
    np.testing.assert_array_equal(out.probs, grid.probs)


def test_a_blob_cut_by_the_near_edge_is_not_extrapolated() -> None:
    """A car just ahead whose rear is below the camera's near range moves with the ego (its cut
    outline's centroid moves as the car enters and leaves the view): never extrapolated."""
    tracker = OccupancyMotion(min_speed_mps=1.0)
    out = grid = None
    for k in range(12):
        t = k * DT
        grid = _present_only((0.0, 0.0, 0.0), _car(2.0 + 3.0 * t, 0.0))  # moving, but at the near edge
        out = tracker.update(grid, t)
    assert out is not None and grid is not None
    np.testing.assert_array_equal(out.probs, grid.probs)


def test_off_and_without_a_clock_the_grid_is_returned_as_is() -> None:
    grid = _present_only((0.0, 0.0, 0.0), _car(20.0, 5.0))
    assert OccupancyMotion().update(grid, 0.0) is grid  # min_speed_mps = 0: off
    tracker = OccupancyMotion(min_speed_mps=1.0)
    assert tracker.update(grid, None) is grid
    tracker.update(grid, 1.0)
    assert tracker.velocities() == [(0.0, 0.0)]
    assert tracker.update(grid, 0.5) is grid and tracker.velocities() == []  # time went back: reset


def test_settings_are_validated() -> None:
    with pytest.raises(ValueError, match="threshold"):
        OccupancyMotion(threshold=0.0)
    with pytest.raises(ValueError, match="gate_m"):
        OccupancyMotion(gate_m=-1.0)
    with pytest.raises(ValueError, match="min_cells"):
        OccupancyMotion(min_cells=0)
