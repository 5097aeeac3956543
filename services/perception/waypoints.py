r"""The route as one more BEV channel: a one-hot top-down grid of the interpolated waypoints.

The route arrives in the world frame (x east, y north [m]) with the ego pose
``[x_m, y_m, yaw_rad]`` of the rear-axle centre. In the vehicle frame (x forward, y left) a
world point ``p`` is

.. math:: p_v = R(-\psi) (p - (x, y)), \qquad
          R(-\psi) = \begin{bmatrix} \cos\psi & \sin\psi \\ -\sin\psi & \cos\psi \end{bmatrix}.

The polyline through the waypoints is densified by linear interpolation with a spacing of at
most ``max_step_m`` (default half a BEV cell, so no cell the route crosses is skipped by more
than a corner), and every point that falls inside the :class:`~services.perception.oft.BevGrid`
sets its cell to 1 (points outside the grid are ignored). Waypoint arrays may be padded with NaN
rows; a segment with a NaN end is skipped.

Example:
    >>> import torch
    >>> from services.perception.oft import BevGrid
    >>> route = torch.tensor([[[0.0, 0.0], [10.0, 0.0]]])  # straight ahead, vehicle frame
    >>> grid = rasterize_waypoints(route, BevGrid())
    >>> grid.shape, int(grid.sum()), grid[0, 0, :21, 40].tolist() == [1.0] * 21  # x = 0 .. 10 m
    (torch.Size([1, 1, 80, 80]), 21, True)
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from services.perception.oft import BevGrid

__all__ = [
    "waypoints_to_vehicle",
    "densify_waypoints",
    "rasterize_waypoints",
    "route_vector",
    "route_geometry",
    "route_geometry_dim",
]


def waypoints_to_vehicle(
    waypoints_world: Tensor | np.ndarray,
    ego_xy_m: Tensor | np.ndarray,
    ego_yaw_rad: Tensor | np.ndarray | float,
) -> Tensor:
    """World-frame waypoints ``(..., P, 2)`` -> vehicle frame ``(..., P, 2)`` [m], for ego positions
    ``(..., 2)`` and headings ``(...)`` (broadcast over the leading axes); keeps a floating dtype
    (float64 input stays float64)."""
    pts = torch.as_tensor(waypoints_world)
    if not pts.is_floating_point():
        pts = pts.double()
    xy = torch.as_tensor(ego_xy_m, dtype=pts.dtype)
    yaw = torch.as_tensor(ego_yaw_rad, dtype=pts.dtype)
    d = pts - xy[..., None, :]
    c, s = torch.cos(yaw)[..., None], torch.sin(yaw)[..., None]
    return torch.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], dim=-1)


def densify_waypoints(waypoints: Tensor, max_step_m: float) -> tuple[Tensor, Tensor]:
    """Points along the polylines ``(B, P, 2)`` spaced at most ``max_step_m`` apart.

    Segment ``p_k -> p_{k+1}`` of length ``L`` contributes ``n = max(1, ceil(L / max_step_m))``
    points ``p_k + (t / n)(p_{k+1} - p_k)``, ``t = 0..n-1``; every finite waypoint is included too
    (so the last one is). Returns ``points (Q, 2)`` and ``batch (Q,)`` int64, the polyline each
    point belongs to.
    """
    if not max_step_m > 0.0:
        raise ValueError(f"max_step_m must be > 0, got {max_step_m}")
    if waypoints.ndim != 3 or waypoints.shape[-1] != 2:
        raise ValueError(f"waypoints must be (B, P, 2), got {tuple(waypoints.shape)}")
    B, P, _ = waypoints.shape
    finite = torch.isfinite(waypoints).all(-1)  # (B, P)
    b_idx = torch.arange(B, device=waypoints.device)[:, None].expand(B, P)
    point_xy, point_b = waypoints[finite], b_idx[finite]
    if P < 2:
        return point_xy, point_b
    start, delta = waypoints[:, :-1], waypoints[:, 1:] - waypoints[:, :-1]
    ok = (finite[:, :-1] & finite[:, 1:]).reshape(-1)
    start, delta = start.reshape(-1, 2)[ok], delta.reshape(-1, 2)[ok]
    seg_b = b_idx[:, :-1].reshape(-1)[ok]
    length = torch.linalg.vector_norm(delta, dim=-1)
    n = torch.clamp(torch.ceil(length / max_step_m), min=1).long()
    seg = torch.repeat_interleave(torch.arange(n.shape[0], device=waypoints.device), n)
    first = torch.cumsum(n, 0) - n
    t = (torch.arange(seg.shape[0], device=waypoints.device) - first[seg]).to(waypoints.dtype) / n[seg].to(
        waypoints.dtype
    )
    inner = start[seg] + t[:, None] * delta[seg]
    return torch.cat([inner, point_xy]), torch.cat([seg_b[seg], point_b])


def rasterize_waypoints(waypoints_vehicle: Tensor, grid: BevGrid, max_step_m: float | None = None) -> Tensor:
    """One-hot BEV grid ``(B, 1, X, Y)`` (float32, 1 where the interpolated route passes) of
    vehicle-frame waypoints ``(B, P, 2)`` [m]; ``max_step_m`` defaults to half a cell."""
    wp = torch.as_tensor(waypoints_vehicle)
    if not wp.is_floating_point():
        wp = wp.float()
    step = grid.resolution_m / 2.0 if max_step_m is None else float(max_step_m)
    if not math.isfinite(step) or step <= 0.0:
        raise ValueError(f"max_step_m must be a positive number, got {max_step_m}")
    B = wp.shape[0] if wp.ndim == 3 else 0
    points, batch = densify_waypoints(wp, step)
    i, j, inside = grid.cell_of(points[:, 0], points[:, 1])
    X, Y = grid.nx, grid.ny
    out = torch.zeros(B * X * Y, dtype=torch.float32, device=wp.device)
    flat = (batch * X + i) * Y + j
    out[flat[inside]] = 1.0
    return out.reshape(B, 1, X, Y)


def route_vector(waypoints_vehicle: Tensor, points: int, scale_m: float = 20.0) -> Tensor:
    """The first ``points`` vehicle-frame waypoints as a flat vector ``(B, 2 * points)``:
    ``[x_0, y_0, x_1, y_1, ...] / scale_m``.

    The grid channel places the route to within a cell (0.5 m); the steering the expert applies
    depends on the lateral offset and heading error to a few centimetres, which this vector
    carries exactly. NaN rows (padding) become 0; a route shorter than ``points`` is padded
    with zeros.

    >>> route_vector(torch.tensor([[[0.0, 0.0], [2.0, 0.4]]]), points=3, scale_m=2.0).tolist()
    [[0.0, 0.0, 1.0, 0.20000000298023224, 0.0, 0.0]]
    """
    wp = torch.as_tensor(waypoints_vehicle)
    if wp.ndim != 3 or wp.shape[-1] != 2:
        raise ValueError(f"waypoints_vehicle must be (B, P, 2), got {tuple(wp.shape)}")
    if points < 1 or not scale_m > 0:
        raise ValueError("route_vector needs points >= 1 and scale_m > 0")
    wp = wp[:, :points].float()
    if wp.shape[1] < points:
        wp = torch.cat([wp, wp.new_zeros(wp.shape[0], points - wp.shape[1], 2)], dim=1)
    return torch.nan_to_num(wp, nan=0.0, posinf=0.0, neginf=0.0).flatten(1) / float(scale_m)


def route_geometry_dim(headings: int, curvatures: int) -> int:
    """Length of :func:`route_geometry`'s vector: ``2 + (headings - 1) + curvatures``."""
    return 1 + headings + curvatures


def route_geometry(waypoints_vehicle: Tensor, headings: int = 10, curvatures: int = 12) -> Tensor:
    r"""The route's local geometry in the vehicle frame, ``(B, 1 + headings + curvatures)``:
    ``[y_0, psi_0 .. psi_{H-1}, 10 kappa_1 .. 10 kappa_C]``.

    With the waypoints ``p_k`` and segments ``d_k = p_{k+1} - p_k``:

    * ``y_0`` [m]: the lateral position of the first waypoint (the route at the ego's projection:
      minus the lateral offset of the rear axle);
    * ``psi_k = atan2(d_k^y, d_k^x)`` [rad], unwrapped along the route: the heading of segment
      ``k`` relative to the ego (``psi_0`` is minus the heading error);
    * ``kappa_k = (psi_k - psi_{k-1}) / ((|d_{k-1}| + |d_k|) / 2)`` [1/m], the discrete
      curvature at waypoint ``k``, times 10 m (so a 10 m radius reads 1).

    These are what a path-tracking steering law reads (offset, heading error, curvature ahead),
    to the precision it needs; the ``/ 20 m`` waypoint coordinates of :func:`route_vector` carry
    them too, but centimetres become 5e-4 there. Values that need a NaN (padding) waypoint, or a
    point past the route's end, are 0.

    >>> g = route_geometry(torch.tensor([[[0.0, 0.5], [2.0, 0.5], [4.0, 0.7]]]), headings=2, curvatures=1)
    >>> [round(v, 4) for v in g[0].tolist()]
    [0.5, 0.0, 0.0997, 0.4971]
    """
    wp = torch.as_tensor(waypoints_vehicle)
    if wp.ndim != 3 or wp.shape[-1] != 2:
        raise ValueError(f"waypoints_vehicle must be (B, P, 2), got {tuple(wp.shape)}")
    if headings < 1 or curvatures < 0:
        raise ValueError("route_geometry needs headings >= 1 and curvatures >= 0")
    wp = wp.double()
    B, P = wp.shape[:2]
    need = max(headings + 1, curvatures + 2)
    if need > P:
        wp = torch.cat([wp, wp.new_full((B, need - P, 2), float("nan"))], dim=1)
    seg = wp[:, 1:] - wp[:, :-1]
    length = torch.linalg.vector_norm(seg, dim=-1)
    raw = torch.atan2(seg[..., 1], seg[..., 0])
    # unwrap along the route (a NaN step leaves the rest NaN, which becomes 0 below)
    step = torch.remainder(torch.diff(raw, dim=1) + math.pi, 2.0 * math.pi) - math.pi
    psi = torch.cat([raw[:, :1], raw[:, :1] + torch.cumsum(step, dim=1)], dim=1)
    kappa = torch.diff(psi, dim=1) / (0.5 * (length[:, :-1] + length[:, 1:]))
    out = torch.cat([wp[:, 0, 1:2], psi[:, :headings], 10.0 * kappa[:, :curvatures]], dim=1)
    return torch.nan_to_num(out, nan=0.0, posinf=0.0, neginf=0.0).float()
