"""Perception route channel: world -> vehicle transform, densification, one-hot BEV grid."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from services.perception.oft import BevGrid
from services.perception.waypoints import densify_waypoints, rasterize_waypoints, waypoints_to_vehicle

GRID = BevGrid()  # x 0..40 m, y -20..20 m, 0.5 m cells: j = 40 is y in [0, 0.5)


def _lit(grid: torch.Tensor) -> set[tuple[int, int]]:
    return {(int(i), int(j)) for i, j in torch.nonzero(grid[0, 0])}


def test_world_to_vehicle_by_hand() -> None:
    ego_xy, yaw = np.array([10.0, 5.0]), math.pi / 2  # facing north
    world = np.array([[10.0, 15.0], [7.0, 5.0], [11.0, 4.0]])
    v = waypoints_to_vehicle(world, ego_xy, yaw).numpy()
    np.testing.assert_allclose(v, [[10.0, 0.0], [0.0, 3.0], [-1.0, -1.0]], atol=1e-12)
    batch = waypoints_to_vehicle(np.stack([world, world]), np.stack([ego_xy, ego_xy]), np.array([yaw, 0.0]))
    np.testing.assert_allclose(batch[0].numpy(), v, atol=1e-12)
    np.testing.assert_allclose(batch[1].numpy(), world - ego_xy, atol=1e-12)


def test_straight_route_ahead_lights_the_cells_along_x_at_y0() -> None:
    route = torch.tensor([[[2.0 * k, 0.1] for k in range(20)]])  # 0 .. 38 m ahead
    grid = rasterize_waypoints(route, GRID)
    assert grid.shape == (1, 1, 80, 80) and grid.dtype == torch.float32
    assert _lit(grid) == {(i, 40) for i in range(77)}  # x = 38 m is in row 76


def test_route_turning_left_lights_cells_with_positive_y() -> None:
    ahead = [[x, 0.2] for x in np.arange(0.0, 10.0, 2.0)]
    turn = [[10.0 + 8.0 * math.sin(a), 0.2 + 8.0 * (1 - math.cos(a))] for a in np.linspace(0, math.pi / 2, 7)]
    left = [[18.0, 8.2 + d] for d in np.arange(2.0, 14.0, 2.0)]
    grid = rasterize_waypoints(torch.tensor([ahead + turn + left]), GRID)
    lit = _lit(grid)
    assert all(j >= 40 for _, j in lit)  # nothing to the right of the vehicle
    assert max(j for _, j in lit) >= 40 + int(18.0 / 0.5)  # reaches y = 18 m to the left
    assert (36, 40 + int(12.0 / 0.5)) in lit  # (x = 18 m, y = 12 m) on the final leg
    ii = np.array([i for i, _ in lit])
    assert ii.max() == 36  # the route never goes beyond x = 18.x m


def test_points_outside_the_grid_are_ignored() -> None:
    through = torch.tensor([[[-10.0, 0.1], [50.0, 0.1]]])
    assert _lit(rasterize_waypoints(through, GRID)) == {(i, 40) for i in range(80)}
    outside = torch.tensor([[[0.0, 30.0], [40.0, 30.0]], [[-5.0, 0.0], [-1.0, 0.0]]])
    assert rasterize_waypoints(outside, GRID).sum() == 0


def test_dense_interpolation_leaves_no_gaps_on_a_diagonal() -> None:
    route = torch.tensor([[[0.0, -15.0], [39.0, 14.0]]])
    lit = sorted(_lit(rasterize_waypoints(route, GRID)))
    by_row: dict[int, list[int]] = {}
    for i, j in lit:
        by_row.setdefault(i, []).append(j)
    assert sorted(by_row) == list(range(79))  # every row from x = 0 to x = 39 m
    for a, b in zip(sorted(by_row)[:-1], sorted(by_row)[1:], strict=True):
        assert min(by_row[b]) - max(by_row[a]) <= 1  # 8-connected from one row to the next


def test_nan_padding_is_ignored_and_batches_are_independent() -> None:
    nan = float("nan")
    route = torch.tensor(
        [[[0.0, 0.1], [10.0, 0.1], [nan, nan], [nan, nan]], [[0.0, 5.1], [5.0, 5.1], [10.0, 5.1], [nan, nan]]]
    )
    grid = rasterize_waypoints(route, GRID)
    assert _lit(grid[:1]) == {(i, 40) for i in range(21)}
    assert _lit(grid[1:]) == {(i, 50) for i in range(21)}


def test_densify_spacing_and_membership() -> None:
    pts, batch = densify_waypoints(torch.tensor([[[0.0, 0.0], [3.0, 4.0]]], dtype=torch.float64), 0.25)
    assert batch.tolist() == [0] * pts.shape[0]
    ordered = pts[torch.argsort(pts[:, 0])]
    gaps = torch.linalg.vector_norm(ordered[1:] - ordered[:-1], dim=-1)
    assert gaps.max() <= 0.25 + 1e-12 and pts.shape[0] == 22  # 20 steps of 0.25 m plus both waypoints
    with pytest.raises(ValueError):
        densify_waypoints(torch.zeros(1, 3, 2), 0.0)
    with pytest.raises(ValueError):
        rasterize_waypoints(torch.zeros(3, 2), GRID)


def test_route_vector_takes_the_first_points_scales_and_pads() -> None:
    from services.perception.waypoints import route_vector

    wp = torch.tensor([[[0.0, 0.0], [2.0, 0.4], [float("nan"), float("nan")], [6.0, 1.0]]])
    v = route_vector(wp, points=3, scale_m=2.0)
    assert v.shape == (1, 6)
    assert v[0].tolist() == pytest.approx([0.0, 0.0, 1.0, 0.2, 0.0, 0.0])  # NaN row -> 0
    padded = route_vector(wp[:, :2], points=4, scale_m=1.0)
    assert padded.shape == (1, 8) and padded[0, 4:].abs().sum() == 0
    with pytest.raises(ValueError, match="B, P, 2"):
        route_vector(wp[0], points=3)


def test_route_geometry_of_a_circle_reads_offset_heading_and_curvature():
    """Waypoints on a circle of radius 20 m (left turn) starting 0.3 m to the left, rotated by
    0.1 rad: offset 0.3, headings 0.1 + k * step, curvature 1 / 20 m (x 10) everywhere."""
    from services.perception.waypoints import route_geometry, route_geometry_dim

    r, ds = 20.0, 2.0
    a = torch.arange(20, dtype=torch.float64) * ds / r
    pts = torch.stack([r * torch.sin(a), r * (1 - torch.cos(a))], dim=-1)
    c, s = math.cos(0.1), math.sin(0.1)
    rot = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
    wp = (pts @ rot.T + torch.tensor([0.0, 0.3], dtype=torch.float64))[None]
    g = route_geometry(wp, headings=10, curvatures=12)
    assert g.shape == (1, route_geometry_dim(10, 12)) == (1, 23)
    assert float(g[0, 0]) == pytest.approx(0.3, abs=1e-6)
    step = ds / r  # heading step between consecutive chords
    expected = 0.1 + step / 2.0 + step * torch.arange(10, dtype=torch.float64)
    torch.testing.assert_close(g[0, 1:11].double(), expected, atol=1e-5, rtol=0)
    seg = 2.0 * r * math.sin(step / 2.0)  # chord length
    torch.testing.assert_close(
        g[0, 11:].double(), torch.full((12,), 10.0 * step / seg, dtype=torch.float64), atol=1e-5, rtol=0
    )
    assert 10.0 * step / seg == pytest.approx(10.0 / r, rel=1e-3)


def test_route_geometry_pads_short_and_nan_routes_with_zeros():
    from services.perception.waypoints import route_geometry

    wp = torch.tensor([[[0.0, 0.0], [2.0, 0.0], [4.0, 0.2], [float("nan"), float("nan")]]])
    g = route_geometry(wp, headings=4, curvatures=3)
    assert torch.isfinite(g).all()
    assert g[0, 3:5].tolist() == [0.0, 0.0]  # headings of segments that touch the NaN row / the end
    assert float(g[0, 5]) != 0.0 and g[0, 6:].tolist() == [0.0, 0.0]
