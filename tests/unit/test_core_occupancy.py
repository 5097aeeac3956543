"""Occupancy grid: box rasterisation (against a brute-force loop, world -> vehicle frame),
trajectory clearance (against a brute-force minimum over discs x occupied cells), its time
channels and horizon, and the validation of specs, grids and states."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.core.occupancy import DEFAULT_SPEC, EgoFootprint, OccupancyGrid, OccupancySpec, rasterize_boxes

POSE = (103.7, -48.2, 0.7)
"""A vehicle frame well away from the world origin and not aligned with it."""


def _to_world(pose, local_xy):
    """Vehicle-frame points -> world (written independently of the module's inverse transform)."""
    x0, y0, yaw = pose
    lx, ly = np.asarray(local_xy, dtype=float).T
    return np.column_stack(
        [x0 + math.cos(yaw) * lx - math.sin(yaw) * ly, y0 + math.sin(yaw) * lx + math.cos(yaw) * ly]
    )


def _world_box(pose, local_xy, local_yaw, length, width, speed=0.0, kind=1.0):
    wx, wy = _to_world(pose, [local_xy])[0]
    return [wx, wy, pose[2] + local_yaw, length, width, speed, kind]


def _brute_raster(spec: OccupancySpec, pose, boxes) -> np.ndarray:
    """Mark a cell when its centre, taken to the world frame, lies in a box grown by half a cell."""
    xc, yc = spec.cell_centres()
    half = spec.resolution_m / 2.0
    out = np.zeros((spec.nx, spec.ny), dtype=np.float32)
    for i, x in enumerate(xc):
        for j, y in enumerate(yc):
            wx, wy = _to_world(pose, [[x, y]])[0]
            for bx, by, byaw, length, width, *_ in boxes:
                if length <= 0:
                    continue
                dx, dy = wx - bx, wy - by
                along = math.cos(byaw) * dx + math.sin(byaw) * dy
                across = -math.sin(byaw) * dx + math.cos(byaw) * dy
                if abs(along) <= length / 2 + half and abs(across) <= width / 2 + half:
                    out[i, j] = 1.0
    return out


SMALL = OccupancySpec(x_min_m=-2.0, x_max_m=14.0, y_min_m=-6.0, y_max_m=6.0, resolution_m=0.5, times_s=(0.0,))


# ------------------------------------------------------------------------------ rasterisation


def test_axis_aligned_box_marks_the_cells_of_the_half_cell_grown_box() -> None:
    spec = OccupancySpec(times_s=(0.0,))
    # a 4 m x 2 m car centred 10.1 m ahead, 0.1 m left, parallel to the ego (vehicle = world frame)
    grid = rasterize_boxes(spec, (0.0, 0.0, 0.0), [np.array([[10.1, 0.1, 0.0, 4.0, 2.0, 0.0, 1.0]])])
    xc, yc = spec.cell_centres()
    # grown box: x in [7.85, 12.35] -> centres 8.25 .. 12.25 (9 cells); y in [-1.15, 1.35] -> -0.75 .. 1.25 (5)
    rows, cols = np.nonzero(grid.probs[0])
    assert grid.probs[0].sum() == 45
    assert xc[rows].min() == pytest.approx(8.25) and xc[rows].max() == pytest.approx(12.25)
    assert yc[cols].min() == pytest.approx(-0.75) and yc[cols].max() == pytest.approx(1.25)
    assert set(np.unique(grid.probs)) == {0.0, 1.0} and grid.probs.dtype == np.float32
    assert grid.pose == (0.0, 0.0, 0.0) and grid.spec == spec


@pytest.mark.parametrize("local_yaw", [0.0, 0.55, -1.2, math.pi / 2])
def test_rasterisation_matches_a_brute_force_loop_with_a_moved_and_turned_ego(local_yaw: float) -> None:
    boxes = np.array(
        [
            _world_box(POSE, (6.37, 1.13), local_yaw, 4.4, 1.8),  # a car, turned by local_yaw
            _world_box(POSE, (2.2, -3.7), 0.3 + local_yaw, 0.5, 0.6, kind=2.0),  # a pedestrian
            _world_box(POSE, (13.4, 5.2), -0.4, 4.8, 2.0),  # cut by the grid's corner
            _world_box(POSE, (-9.0, 0.0), 0.0, 4.0, 2.0),  # behind the ego: outside the grid
        ]
    )
    grid = rasterize_boxes(SMALL, POSE, [boxes])
    expected = _brute_raster(SMALL, POSE, boxes)
    assert expected.sum() > 40  # the test sees real boxes
    np.testing.assert_array_equal(grid.probs[0], expected)


def test_random_boxes_match_the_brute_force_loop() -> None:
    rng = np.random.default_rng(7)
    for _ in range(5):
        n = 6
        local = np.column_stack([rng.uniform(-4, 16, n), rng.uniform(-8, 8, n)])
        boxes = np.array(
            [
                _world_box(
                    POSE, local[k], rng.uniform(-np.pi, np.pi), rng.uniform(0.2, 6), rng.uniform(0.1, 3)
                )
                for k in range(n)
            ]
        )
        np.testing.assert_array_equal(
            rasterize_boxes(SMALL, POSE, [boxes]).probs[0], _brute_raster(SMALL, POSE, boxes)
        )


def test_the_grid_lives_in_the_vehicle_frame_of_the_pose() -> None:
    """The same scene seen from another world pose gives the same grid; a box in the world frame
    lands at its vehicle-frame coordinates."""
    local_boxes = np.array([[8.0, 2.0, 0.3, 4.0, 2.0, 0.0, 1.0], [3.0, -4.0, -1.0, 0.5, 0.6, 1.0, 2.0]])
    at_origin = rasterize_boxes(SMALL, (0.0, 0.0, 0.0), [local_boxes])
    world_boxes = np.array([_world_box(POSE, b[:2], b[2], b[3], b[4]) for b in local_boxes])
    moved = rasterize_boxes(SMALL, POSE, [world_boxes])
    np.testing.assert_array_equal(moved.probs, at_origin.probs)
    assert moved.pose == POSE
    # a thin box at vehicle-frame (8.1, 2.1) marks the cell (i, j) holding that point
    dot = np.array([_world_box(POSE, (8.1, 2.1), 0.0, 0.05, 0.05)])
    cells = np.argwhere(rasterize_boxes(SMALL, POSE, [dot]).probs[0])
    i, j = int((8.1 - SMALL.x_min_m) / SMALL.resolution_m), int((2.1 - SMALL.y_min_m) / SMALL.resolution_m)
    assert cells.tolist() == [[i, j]]
    # in world coordinates (without the pose) the same box would be far outside the grid
    assert not rasterize_boxes(SMALL, (0.0, 0.0, 0.0), [dot]).probs.any()


def test_zero_length_padding_rows_and_empty_sets_mark_nothing() -> None:
    spec = OccupancySpec(x_min_m=-2.0, x_max_m=4.0, y_min_m=-2.0, y_max_m=2.0, times_s=(0.0, 1.0, 2.0))
    padding = np.zeros((5, 7))  # a zero box at the world origin = the ego here: must be skipped
    car = np.array([[1.1, 0.1, 0.0, 2.0, 1.0, 0.0, 1.0]])
    grid = rasterize_boxes(spec, (0.0, 0.0, 0.0), [padding, np.zeros((0, 7)), np.vstack([padding, car])])
    assert not grid.probs[0].any() and not grid.probs[1].any()
    np.testing.assert_array_equal(grid.probs[2], _brute_raster(spec, (0.0, 0.0, 0.0), car))
    assert grid.probs[2].any()
    with pytest.raises(ValueError, match="2 box sets for 3 time channels"):
        rasterize_boxes(spec, (0.0, 0.0, 0.0), [car, car])


# ------------------------------------------------------------------------------ clearance


def _brute_clearance_with_speed(grid, states, dt, threshold, fp, horizon, margin_s) -> np.ndarray:
    """The brute force of :func:`_brute_clearance`, one state at a time, each gap less
    ``margin_s * max(v, 0)``."""
    out = []
    for cand in states:
        best = math.inf
        for n in range(cand.shape[0]):
            one = np.repeat(cand[n : n + 1], 1, axis=0)[None]  # the state alone, at its own time
            shifted = np.concatenate([np.full((1, n, cand.shape[1]), 1e6), one], axis=1)  # far away before
            gap = float(_brute_clearance(grid, shifted, dt, threshold, fp, horizon)[0])
            best = min(best, gap - margin_s * max(cand[n, 2], 0.0))
        out.append(best)
    return np.array(out)


def _brute_clearance(grid: OccupancyGrid, states, dt, threshold, fp: EgoFootprint, horizon) -> np.ndarray:
    """Min over states (t <= horizon) and discs of |disc's cell centre - occupied cell centre|
    - radius - half a cell, with the channel nearest in time; inf outside the grid / without any."""
    spec = grid.spec
    r = spec.resolution_m
    xc, yc = spec.cell_centres()
    x0, y0, yaw0 = grid.pose
    out = []
    for cand in states:
        best = math.inf
        for n, (x, y, _, yaw) in enumerate(cand[:, :4]):
            t = n * dt
            if t > horizon + 1e-9:
                continue
            c = min(range(len(spec.times_s)), key=lambda k: abs(spec.times_s[k] - t))
            occ = np.argwhere(grid.probs[c] >= threshold)
            for off in fp.offsets_m:
                wx, wy = x + off * math.cos(yaw), y + off * math.sin(yaw)
                lx = math.cos(yaw0) * (wx - x0) + math.sin(yaw0) * (wy - y0)
                ly = -math.sin(yaw0) * (wx - x0) + math.cos(yaw0) * (wy - y0)
                i, j = math.floor((lx - spec.x_min_m) / r), math.floor((ly - spec.y_min_m) / r)
                if not (0 <= i < spec.nx and 0 <= j < spec.ny) or len(occ) == 0:
                    continue
                d = min(math.hypot(xc[i] - xc[a], yc[j] - yc[b]) for a, b in occ)
                best = min(best, d - fp.radius_m - r / 2)
        out.append(best)
    return np.array(out)


def _random_states(rng, pose, k, n, spread=(-4.0, 14.0, -7.0, 7.0)) -> np.ndarray:
    lx = rng.uniform(spread[0], spread[1], (k, n))
    ly = rng.uniform(spread[2], spread[3], (k, n))
    world = _to_world(pose, np.column_stack([lx.ravel(), ly.ravel()])).reshape(k, n, 2)
    yaw = rng.uniform(-np.pi, np.pi, (k, n))
    return np.concatenate([world, rng.uniform(0, 10, (k, n, 1)), yaw[..., None]], axis=-1)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_clearance_equals_the_brute_force_minimum_over_discs_and_occupied_cells(seed: int) -> None:
    rng = np.random.default_rng(seed)
    spec = OccupancySpec(
        x_min_m=-1.0, x_max_m=11.0, y_min_m=-5.0, y_max_m=5.0, resolution_m=0.5, times_s=(0.0, 0.5, 1.0)
    )
    probs = rng.random(spec.shape) * (rng.random(spec.shape) < 0.04)  # sparse, values in [0, 1)
    probs[2] = 0.0  # one channel with nothing occupied
    grid = OccupancyGrid(spec=spec, probs=probs, pose=POSE)
    fp = EgoFootprint(offsets_m=(-0.4, 0.9, 2.5), radius_m=0.8)
    states = _random_states(rng, POSE, k=6, n=6)  # t = 0, .3, .6, .9, 1.2, 1.5: no ties between channels
    for threshold in (0.2, 0.6):
        got = grid.clearance(states, 0.3, threshold=threshold, footprint=fp)
        expected = _brute_clearance(grid, states, 0.3, threshold, fp, horizon=1.0)
        assert np.isfinite(expected).sum() >= 3  # the comparison sees real gaps
        np.testing.assert_allclose(got, expected, atol=1e-4)
        assert got.shape == (6,)
    # the explicit horizon and the default footprint follow the same rule
    got = grid.clearance(states, 0.3, threshold=0.2, horizon_s=1.5)
    np.testing.assert_allclose(got, _brute_clearance(grid, states, 0.3, 0.2, EgoFootprint(), 1.5), atol=1e-4)


def test_speed_margin_charges_every_state_its_speed() -> None:
    rng = np.random.default_rng(5)
    spec = OccupancySpec(
        x_min_m=-1.0, x_max_m=11.0, y_min_m=-5.0, y_max_m=5.0, resolution_m=0.5, times_s=(0.0, 0.5, 1.0)
    )
    probs = (rng.random(spec.shape) < 0.03).astype(np.float32)
    grid = OccupancyGrid(spec=spec, probs=probs, pose=POSE)
    fp = EgoFootprint(offsets_m=(0.0, 1.5), radius_m=0.7)
    states = _random_states(rng, POSE, k=5, n=4)
    got = grid.clearance(states, 0.3, threshold=0.5, footprint=fp, speed_margin_s=0.2)
    expected = _brute_clearance_with_speed(grid, states, 0.3, 0.5, fp, 1.0, 0.2)
    assert np.isfinite(expected).sum() >= 3
    np.testing.assert_allclose(got, expected, atol=1e-4)
    plain = grid.clearance(states, 0.3, threshold=0.5, footprint=fp)
    assert np.all(got <= plain + 1e-9)  # the margin only takes room away
    # standing still costs nothing: the clearance of zero-speed states is unchanged
    still = states.copy()
    still[..., 2] = 0.0
    np.testing.assert_allclose(
        grid.clearance(still, 0.3, threshold=0.5, footprint=fp, speed_margin_s=0.5),
        grid.clearance(still, 0.3, threshold=0.5, footprint=fp),
    )


def test_distance_maps_are_distances_to_the_nearest_occupied_cell_centre() -> None:
    spec = OccupancySpec(
        x_min_m=0.0, x_max_m=4.0, y_min_m=-2.0, y_max_m=2.0, resolution_m=0.5, times_s=(0.0, 1.0)
    )
    probs = np.zeros(spec.shape)
    probs[0, 2, 3] = 0.7
    probs[0, 6, 1] = 0.4
    grid = OccupancyGrid(spec=spec, probs=probs, pose=(0.0, 0.0, 0.0))
    xc, yc = spec.cell_centres()
    for threshold, occupied in ((0.5, [(2, 3)]), (0.3, [(2, 3), (6, 1)])):
        dist = grid.distance_maps(threshold)
        assert dist.shape == spec.shape and np.isinf(dist[1]).all()
        for i in range(spec.nx):
            for j in range(spec.ny):
                expected = min(math.hypot(xc[i] - xc[a], yc[j] - yc[b]) for a, b in occupied)
                assert dist[0, i, j] == pytest.approx(expected, abs=1e-5)


def test_each_state_uses_the_time_channel_nearest_to_it() -> None:
    spec = OccupancySpec(x_min_m=0.0, x_max_m=20.0, y_min_m=-5.0, y_max_m=5.0, times_s=(0.0, 1.0))
    probs = np.zeros(spec.shape)
    probs[0, 20, 10] = 1.0  # the cell at (10.25, 0.25), only now
    grid = OccupancyGrid(spec=spec, probs=probs, pose=(0.0, 0.0, 0.0))
    fp = EgoFootprint(offsets_m=(0.0,), radius_m=0.5)
    states = np.zeros((1, 2, 4))
    states[0, 0, :2] = [-5.0, 0.0]  # t = 0: outside the grid
    states[0, 1, :2] = [10.3, 0.2]  # on the occupied cell
    # at t = 0.4 the nearest channel is t = 0 (occupied): a negative gap of -radius - half cell
    assert grid.clearance(states, 0.4, footprint=fp, horizon_s=1.0)[0] == pytest.approx(-0.75)
    # at t = 0.6 the nearest channel is t = 1 s (empty): nothing in the way
    assert grid.clearance(states, 0.6, footprint=fp, horizon_s=1.0)[0] == math.inf
    # and the other way round
    probs = probs[::-1].copy()
    grid = OccupancyGrid(spec=spec, probs=probs, pose=(0.0, 0.0, 0.0))
    assert grid.clearance(states, 0.4, footprint=fp, horizon_s=1.0)[0] == math.inf
    assert grid.clearance(states, 0.6, footprint=fp, horizon_s=1.0)[0] == pytest.approx(-0.75)


def test_states_outside_the_grid_see_nothing() -> None:
    spec = OccupancySpec(x_min_m=0.0, x_max_m=10.0, y_min_m=-5.0, y_max_m=5.0, times_s=(0.0, 1.0))
    grid = OccupancyGrid(spec=spec, probs=np.ones(spec.shape), pose=POSE)  # everything occupied
    behind = _to_world(POSE, [[-8.0, 0.0], [-6.0, 0.0]])
    beyond = _to_world(POSE, [[20.0, 0.0], [3.0, 9.0]])  # ahead of the grid / beside it
    inside = _to_world(POSE, [[4.0, 0.0], [5.0, 0.0]])
    states = np.zeros((3, 2, 4))
    states[..., 3] = POSE[2]  # driving along the frame's x axis: every disc stays where its centre is
    for k, pts in enumerate((behind, beyond, inside)):
        states[k, :, :2] = pts
    states[1, 1, 3] = POSE[2] + np.pi / 2  # the second one looks left: its discs go further off the side
    clr = grid.clearance(states, 0.5)
    assert clr[0] == math.inf and clr[1] == math.inf
    assert clr[2] == pytest.approx(-EgoFootprint().radius_m - 0.25)
    # with nothing occupied anywhere, the clearance is inf too
    empty = OccupancyGrid(spec=spec, probs=np.zeros(spec.shape), pose=POSE)
    assert np.isinf(empty.clearance(states, 0.5)).all()
    assert empty.clearance(np.zeros((0, 3, 4)), 0.5).shape == (0,)


def test_horizon_limits_the_states_that_are_checked() -> None:
    grid = rasterize_boxes(DEFAULT_SPEC, (0.0, 0.0, 0.0), [np.array([[20.0, 0.0, 0.0, 4.0, 2.0, 0, 1]])] * 5)
    states = np.zeros((1, 5, 4))
    states[0, :, 0] = [0.0, 2.0, 4.0, 16.0, 30.0]  # the obstacle is only reached at t = 1.5 s (dt 0.5)
    assert grid.clearance(states, 0.5, horizon_s=1.0)[0] > 3.0
    assert grid.clearance(states, 0.5, horizon_s=1.5)[0] < 0.0
    # default horizon: the last channel (2 s), which includes t = 1.5
    assert grid.clearance(states, 0.5)[0] < 0.0
    # states past the last channel are not checked by default: the collision at t = 2.5 is unseen
    late = np.zeros((1, 6, 4))
    late[0, :, 0] = [0.0, 1.0, 2.0, 3.0, 4.0, 16.0]
    assert grid.clearance(late, 0.5)[0] > 3.0
    assert grid.clearance(late, 0.5, horizon_s=2.5)[0] < 0.0


def test_threshold_decides_what_counts_as_occupied() -> None:
    spec = OccupancySpec(x_min_m=0.0, x_max_m=10.0, y_min_m=-5.0, y_max_m=5.0, times_s=(0.0,))
    probs = np.zeros(spec.shape)
    probs[0, 10, 10] = 0.5
    grid = OccupancyGrid(spec=spec, probs=probs, pose=(0.0, 0.0, 0.0))
    states = np.array([[[5.1, 0.1, 0.0, 0.0]]])
    fp = EgoFootprint(offsets_m=(0.0,), radius_m=0.5)
    assert grid.clearance(states, 0.1, threshold=0.5, footprint=fp)[0] == pytest.approx(-0.75)
    assert grid.clearance(states, 0.1, threshold=0.51, footprint=fp)[0] == math.inf


# ------------------------------------------------------------------------------ validation


def test_spec_geometry_and_bad_specs() -> None:
    assert DEFAULT_SPEC.shape == (5, 80, 80)
    xc, yc = DEFAULT_SPEC.cell_centres()
    assert (xc[0], xc[-1], yc[0], yc[-1]) == (0.25, 39.75, -19.75, 19.75)
    for bad in (
        dict(resolution_m=0.0),
        dict(resolution_m=-0.5),
        dict(resolution_m=float("nan")),
        dict(x_max_m=10.3),  # not a whole number of cells
        dict(x_min_m=5.0, x_max_m=5.0),  # empty
        dict(y_min_m=3.0, y_max_m=-3.0),  # reversed
        dict(times_s=()),
        dict(times_s=(0.0, 1.0, 1.0)),
        dict(times_s=(1.0, 0.5)),
        dict(times_s=(-0.5, 0.0)),
        dict(times_s=(0.0, float("inf"))),
    ):
        with pytest.raises(ValueError):
            OccupancySpec(**bad)


def test_grid_and_clearance_reject_bad_input() -> None:
    spec = OccupancySpec(x_min_m=0.0, x_max_m=4.0, y_min_m=-2.0, y_max_m=2.0, times_s=(0.0, 1.0))
    ok = np.zeros(spec.shape)
    with pytest.raises(ValueError, match="shape"):
        OccupancyGrid(spec=spec, probs=np.zeros((1, 8, 8)), pose=(0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="shape"):
        OccupancyGrid(spec=spec, probs=np.zeros((2, 8, 9)), pose=(0.0, 0.0, 0.0))
    for value in (1.01, -0.01, float("nan"), float("inf")):
        probs = ok.copy()
        probs[1, 3, 4] = value
        with pytest.raises(ValueError, match=r"\[0, 1\]"):
            OccupancyGrid(spec=spec, probs=probs, pose=(0.0, 0.0, 0.0))
    for pose in ((0.0, 0.0), (0.0, float("nan"), 0.0), (float("inf"), 0.0, 0.0)):
        with pytest.raises(ValueError, match="pose"):
            OccupancyGrid(spec=spec, probs=ok, pose=pose)
    grid = OccupancyGrid(spec=spec, probs=ok, pose=(0.0, 0.0, 0.0))
    assert grid.probs.dtype == np.float32
    for states in (np.zeros((3, 4)), np.zeros((2, 3, 3)), np.zeros((1, 2, 3, 4))):
        with pytest.raises(ValueError, match="states"):
            grid.clearance(states, 0.1)


def test_a_replaced_grid_does_not_keep_the_distance_maps_of_the_old_probabilities() -> None:
    import dataclasses

    empty = OccupancyGrid(SMALL, np.zeros(SMALL.shape, np.float32), (0.0, 0.0, 0.0))
    assert np.isinf(empty.distance_maps(0.5)).all()  # cached for the empty grid
    probs = np.zeros(SMALL.shape, np.float32)
    probs[0, 10, 12] = 1.0
    full = dataclasses.replace(empty, probs=probs)
    assert full.distance_maps(0.5)[0, 10, 12] == 0.0 and np.isfinite(full.distance_maps(0.5)).all()
