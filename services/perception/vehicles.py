r"""Vehicles found in the image, placed by their nearest ground point, painted into the occupancy grid.

Why. In closed loop the commonest collision left after the pedestrian detector
(models/README.md, "Fourteenth round") is the ego's front into a car *standing ahead in its own
lane* at 2-4.5 m/s: the occupancy network places a dark car late or too far, and the camera does
not see the ground closer than about 4 m. The recipe of :mod:`services.perception.pedestrians`
applies: find the car in the image, where it is large, and place it with the camera geometry.

1. **Detection**: :class:`VehicleNet`, the same CenterNet-style network as
   :class:`~services.perception.pedestrians.PedestrianNet` (own checkpoint format and version
   prefix), trained on the point of each vehicle's footprint *nearest the camera*
   (:func:`nearest_footprint_points`): for a car ahead the middle of its rear bumper on the
   ground, the edge a planner must not pass.
2. **Placement**: as for pedestrians, the pixel's ray meets the ground plane ``z = 0``
   (:func:`~services.perception.pedestrians.foot_points_to_vehicle`).
3. **Painting** (:func:`paint_vehicles`): from the placed point ``p`` the car extends away from
   the camera: every detection marks the cells within ``half_width_m`` across the segment from ``p``
   to ``p + length_m * u`` (``u`` the unit ray direction from the camera on the ground; a
   rectangle, from half a cell before ``p``) at
   probability ``paint_p`` in every time channel (a standing car stays; a car driving away is
   then followed at a larger gap). Only detections within ``corridor_margin_m`` of the ego's
   lane (Frenet offset from the route) are painted: the cars the ego could run into; crossing
   and oncoming traffic is left to the occupancy network, which predicts motion.

Checkpoint: one safetensors file (format ``dgp.vehicles``, content-hashed ``vehicles-<hash>``),
trained by ``dgp train vehicles`` (:mod:`training.pedestrians` with ``--target vehicles``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.core.camera import mount_pose
from services.core.occupancy import OccupancySpec
from services.perception.pedestrians import PedestrianNet, route_frenet

__all__ = [
    "CHECKPOINT_FORMAT",
    "VehicleNet",
    "VehiclePaintSettings",
    "nearest_footprint_points",
    "paint_vehicles",
]

CHECKPOINT_FORMAT = "dgp.vehicles"


class VehicleNet(PedestrianNet):
    """:class:`~services.perception.pedestrians.PedestrianNet` trained on vehicles' nearest
    ground points (module docstring); its own checkpoint format and ``vehicles-`` versions."""

    kind = "vehicles"
    checkpoint_format = CHECKPOINT_FORMAT


def nearest_footprint_points(boxes: np.ndarray, origin_xy: np.ndarray) -> np.ndarray:
    """Per oriented footprint ``boxes (n, 5)`` ``[x_m, y_m, yaw_rad, length_m, width_m]`` (one
    frame) the point of the rectangle nearest ``origin_xy (2,)``: ``(n, 2)``. In the box's frame
    the origin is clamped to ``[-L/2, L/2] x [-W/2, W/2]`` (the origin itself when inside)."""
    b = np.asarray(boxes, dtype=float).reshape(-1, 5)
    c, s = np.cos(b[:, 2]), np.sin(b[:, 2])
    dx, dy = origin_xy[0] - b[:, 0], origin_xy[1] - b[:, 1]
    a = np.clip(c * dx + s * dy, -b[:, 3] / 2, b[:, 3] / 2)
    w = np.clip(-s * dx + c * dy, -b[:, 4] / 2, b[:, 4] / 2)
    return np.stack([b[:, 0] + c * a - s * w, b[:, 1] + s * a + c * w], axis=-1)


@dataclass(frozen=True)
class VehiclePaintSettings:
    """How vehicle detections enter the occupancy grid (module docstring, step 3).

    Attributes:
        paint_p: probability painted on a detection's cells.
        length_m: how far the car extends beyond its placed nearest point, along the ray [m].
        half_width_m: half its width across the ray [m] (the simulator's cars are 1.8-2.0 m wide).
        range_growth: the half width grows by this times the detection's range [m/m].
        corridor_margin_m: painted only when the point lies within the lane's half width plus
            this of the route [m] (``inf``: everywhere). An oncoming car's nearest point is its
            front corner on the lane line side, about 2.5 m from the route for 1.75 m lanes: left
            out, since painted as standing it would block the ego's lane at every passing car.
    """

    paint_p: float = 0.9
    length_m: float = 4.5
    half_width_m: float = 0.9
    range_growth: float = 0.02
    corridor_margin_m: float = 0.25


def paint_vehicles(
    probs: np.ndarray | None,
    spec: OccupancySpec,
    points_xy: np.ndarray,
    route_xy: np.ndarray,
    lane_half_width_m: float,
    camera: object,
    settings: VehiclePaintSettings | None = None,
) -> np.ndarray:
    """``probs (C, X, Y)`` (a copy; zeros when None) with the vehicles whose nearest ground points
    are ``points_xy (n, 2)`` (vehicle frame [m]) painted in (module docstring). ``route_xy (P,
    2)``: the route ahead in the vehicle frame; ``camera``: its mount gives the rays' origin."""
    cfg = settings or VehiclePaintSettings()
    out = np.zeros(spec.shape, dtype=np.float32) if probs is None else np.array(probs, dtype=np.float32)
    pts = np.asarray(points_xy, dtype=float).reshape(-1, 2)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) == 0:
        return out
    if math.isfinite(cfg.corridor_margin_m):
        try:
            _, d, _ = route_frenet(pts, route_xy)
        except ValueError:
            return out
        pts = pts[np.abs(d) <= lane_half_width_m + cfg.corridor_margin_m]
    origin = mount_pose(camera)[1][:2]
    for p in pts:
        ray = p - origin
        norm = float(np.hypot(*ray))
        if norm < 1e-6:
            continue
        _segment(
            out,
            spec,
            p,
            p + ray / norm * cfg.length_m,
            cfg.half_width_m + cfg.range_growth * norm,
            cfg.paint_p,
        )
    return out


def _segment(
    probs: np.ndarray, spec: OccupancySpec, a: np.ndarray, b: np.ndarray, r: float, p: float
) -> None:
    """``probs[c] = max(probs[c], p)`` in every channel ``c`` on the cells whose centres lie in the
    rectangle along ``a -> b`` (vehicle frame [m]) of half width ``r``; it starts half a cell
    before ``a``, so that the cell holding the near edge is painted."""
    res = spec.resolution_m
    lo, hi = np.minimum(a, b) - r - res, np.maximum(a, b) + r + res
    i0, i1 = (
        max(int(math.floor((lo[0] - spec.x_min_m) / res)), 0),
        min(int(math.ceil((hi[0] - spec.x_min_m) / res)), spec.nx - 1),
    )
    j0, j1 = (
        max(int(math.floor((lo[1] - spec.y_min_m) / res)), 0),
        min(int(math.ceil((hi[1] - spec.y_min_m) / res)), spec.ny - 1),
    )
    if i0 > i1 or j0 > j1:
        return
    length = float(np.hypot(*(b - a)))
    if length < 1e-9:
        return
    u = (b - a) / length
    dx = spec.x_min_m + (np.arange(i0, i1 + 1) + 0.5) * res - a[0]
    dy = spec.y_min_m + (np.arange(j0, j1 + 1) + 0.5) * res - a[1]
    along = dx[:, None] * u[0] + dy[None, :] * u[1]
    across = -dx[:, None] * u[1] + dy[None, :] * u[0]
    inside = (along >= -0.5 * res) & (along <= length) & (np.abs(across) <= r)
    block = probs[:, i0 : i1 + 1, j0 : j1 + 1]
    np.maximum(block, np.where(inside, np.float32(p), np.float32(0.0))[None], out=block)
