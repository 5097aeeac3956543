"""Route planning over the lane graph and the planned route's Frenet frame.

:class:`RoutePlanner` runs Dijkstra over lanes (edge cost = length of the lane entered) from
the origin lane to the destination lane. The :class:`PlannedRoute` is the concatenated
centre line of its lanes from the origin to the destination, continued
:data:`EXTENSION_M` past the destination along first successors so that waypoints ahead
stay defined near the end. Route arc length ``s = 0`` at the origin; ``length_m`` is the
destination's ``s``.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import numpy as np

from clients.sim.geometry import arclength, project_to_polyline
from clients.sim.network import COMFORT_DECEL_MPS2, RoadNetwork

__all__ = ["EXTENSION_M", "PlannedRoute", "RoutePlanner"]

EXTENSION_M = 60.0
"""How far the route polyline continues past the destination [m]."""


@dataclass
class PlannedRoute:
    """A lane sequence from origin to destination with its dense centre line.

    Attributes:
        lanes: lane ids in driving order (including the extension lanes).
        n_route_lanes: how many of ``lanes`` lead to the destination (the rest is extension).
        points: ``(N, 2)`` centre line [m]; ``s`` its arc length (``s[0] = 0`` at the origin).
        lane_start_s: ``(len(lanes),)`` route ``s`` where each lane starts (the first is ``-s_origin``).
        length_m: route ``s`` of the destination.
        destination: ``(2,)`` destination point.
        v_safe: ``(N,)`` speed limit anticipating curves and limits ahead [m/s].
        kappa: ``(N,)`` signed curvature [1/m].
        junctions: ``(lane, s_start, s_end, next lane)`` of every junction lane on the route.
    """

    lanes: list[int]
    n_route_lanes: int
    points: np.ndarray
    s: np.ndarray
    lane_start_s: np.ndarray
    length_m: float
    destination: np.ndarray
    v_safe: np.ndarray
    kappa: np.ndarray
    junctions: list[tuple[int, float, float, int]]

    def project(
        self, xy: np.ndarray, hint_s: float | None = None, window_m: tuple[float, float] = (-10.0, 40.0)
    ) -> tuple[float, float, float]:
        """Route Frenet ``(s, d, distance)`` of a point, searching ``hint_s + window`` first (so a
        route that passes near itself is tracked continuously), globally when that is far."""
        xy = np.asarray(xy, dtype=float)
        if hint_s is not None:
            lo = max(int(np.searchsorted(self.s, hint_s + window_m[0])) - 1, 0)
            hi = min(int(np.searchsorted(self.s, hint_s + window_m[1])) + 1, len(self.s))
            if hi - lo >= 2:
                s, d, dist = project_to_polyline(self.points[lo:hi], xy)
                if dist < 6.0:
                    return float(s + self.s[lo]), float(d), float(dist)
        s, d, dist = project_to_polyline(self.points, xy)
        return float(s), float(d), float(dist)

    def project_many(
        self, xy: np.ndarray, s_lo: float, s_hi: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Route Frenet ``(s, d, distance)`` of ``(M, 2)`` points against the route piece ``[s_lo, s_hi]``."""
        lo = max(int(np.searchsorted(self.s, s_lo)) - 1, 0)
        hi = min(int(np.searchsorted(self.s, s_hi)) + 1, len(self.s))
        s, d, dist = project_to_polyline(self.points[lo:hi], np.atleast_2d(xy))
        return s + self.s[lo], d, dist

    def point_at(self, s_m: np.ndarray | float) -> np.ndarray:
        """Route points at arc lengths ``s_m`` (clamped), shape ``(..., 2)``."""
        s = np.clip(np.asarray(s_m, dtype=float), 0.0, self.s[-1])
        return np.stack(
            [np.interp(s, self.s, self.points[:, 0]), np.interp(s, self.s, self.points[:, 1])], axis=-1
        )

    def heading_at(self, s_m: float) -> float:
        """Route heading [rad] at ``s_m``."""
        i = int(np.clip(np.searchsorted(self.s, s_m) - 1, 0, len(self.s) - 2))
        d = self.points[i + 1] - self.points[i]
        return math.atan2(d[1], d[0])

    def curvature_at(self, s_m: float) -> float:
        """Signed curvature [1/m] at ``s_m`` (left turns positive)."""
        return float(np.interp(s_m, self.s, self.kappa))

    def speed_at(self, s_m: float) -> float:
        """Anticipating speed limit [m/s] at ``s_m``."""
        return float(np.interp(s_m, self.s, self.v_safe))

    def lane_index_at(self, s_m: float) -> int:
        """Index into :attr:`lanes` of the lane containing route ``s_m``."""
        return int(np.clip(np.searchsorted(self.lane_start_s, s_m, side="right") - 1, 0, len(self.lanes) - 1))

    def waypoints_ahead(
        self, position: np.ndarray, n: int = 20, spacing_m: float = 2.0, hint_s: float | None = None
    ) -> np.ndarray:
        """``(n, 2)`` route points at ``s0 + k * spacing_m``, ``k = 0..n-1``, where ``s0`` is the route
        arc length of ``position``'s projection (world frame)."""
        s0, _, _ = self.project(position, hint_s)
        return self.point_at(s0 + spacing_m * np.arange(n))


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


class RoutePlanner:
    """Shortest lane paths over a :class:`RoadNetwork`."""

    def __init__(self, network: RoadNetwork):
        self.network = network

    def shortest_lanes(self, origin_lane: int, origin_s: float, dest_lane: int, dest_s: float) -> list[int]:
        """Dijkstra from ``origin_lane`` to ``dest_lane``; the cost of entering a lane is its length.
        Raises ``ValueError`` when the destination cannot be reached."""
        if origin_lane == dest_lane and dest_s >= origin_s:
            return [origin_lane]
        lengths = self.network.length
        dist: dict[int, float] = {}
        prev: dict[int, int] = {}
        heap = []
        for v in self.network.lanes[origin_lane].successors:
            dist[v] = float(lengths[v])
            prev[v] = -1
            heap.append((dist[v], v))
        heapq.heapify(heap)
        while heap:
            d, u = heapq.heappop(heap)
            if d > dist[u]:
                continue
            if u == dest_lane:
                break
            for v in self.network.lanes[u].successors:
                nd = d + float(lengths[v])
                if nd < dist.get(v, math.inf):
                    dist[v] = nd
                    prev[v] = u
                    heapq.heappush(heap, (nd, v))
        if dest_lane not in prev:
            raise ValueError(f"lane {dest_lane} unreachable from lane {origin_lane}")
        path = [dest_lane]
        while prev[path[-1]] != -1:
            path.append(prev[path[-1]])
        return [origin_lane, *path[::-1]]

    def plan_lanes(self, origin_lane: int, origin_s: float, dest_lane: int, dest_s: float) -> PlannedRoute:
        """The route from ``(origin_lane, origin_s)`` to ``(dest_lane, dest_s)``."""
        net = self.network
        lanes = self.shortest_lanes(origin_lane, origin_s, dest_lane, dest_s)
        n_route = len(lanes)
        ext = 0.0
        tail = dest_s
        last = lanes[-1]
        while ext + (net.length[last] - tail) < EXTENSION_M:
            ext += net.length[last] - tail
            tail = 0.0
            succ = net.lanes[last].successors
            last = min(succ, key=lambda j: abs(_wrap(net.lanes[j].heading[-1] - net.lanes[j].heading[0])))
            lanes.append(last)
        pieces, starts = [], []
        acc = -origin_s
        for k, lane_id in enumerate(lanes):
            ln = net.lanes[lane_id]
            starts.append(acc)
            if k == 0:
                pieces.append(np.vstack([ln.position(origin_s)[None], ln.points[ln.s > origin_s + 0.05]]))
            else:
                pieces.append(ln.points)
            acc += float(ln.length_m)
        points = np.concatenate(pieces)
        keep = np.concatenate([[True], np.linalg.norm(np.diff(points, axis=0), axis=1) > 0.05])
        points = points[keep]
        s = arclength(points)
        lane_start = np.array(starts)
        # Per-point speed limits from the lanes' own profiles.
        v_lim = np.empty(len(s))
        k_idx = np.clip(np.searchsorted(lane_start, s, side="right") - 1, 0, len(lanes) - 1)
        ids = np.array(lanes)[k_idx]
        v_lim[:] = net.polys.attribute("v_lim", ids, s - lane_start[k_idx])
        v_safe = v_lim.copy()
        for i in range(len(s) - 2, -1, -1):
            v_safe[i] = min(
                v_lim[i], math.sqrt(v_safe[i + 1] ** 2 + 2 * COMFORT_DECEL_MPS2 * (s[i + 1] - s[i]))
            )
        hdg = np.unwrap(np.arctan2(np.gradient(points[:, 1]), np.gradient(points[:, 0])))
        kappa = np.convolve(np.gradient(hdg, s), np.ones(3) / 3.0, mode="same")  # 3-point smoothing
        junctions = [
            (
                lane_id,
                float(lane_start[k]),
                float(lane_start[k] + net.length[lane_id]),
                lanes[k + 1] if k + 1 < len(lanes) else -1,
            )
            for k, lane_id in enumerate(lanes)
            if net.is_junction[lane_id]
        ]
        length = float(lane_start[n_route - 1] + dest_s)
        dest = net.lanes[dest_lane].position(dest_s)
        return PlannedRoute(lanes, n_route, points, s, lane_start, length, dest, v_safe, kappa, junctions)

    def plan(self, origin_xy: np.ndarray, origin_yaw_rad: float, destination_xy: np.ndarray) -> PlannedRoute:
        """Route from a pose to a destination point (both snapped to the nearest suitable road lane)."""
        o = self.network.nearest_lane(origin_xy, origin_yaw_rad, junctions=False)
        d = self.network.nearest_lane(destination_xy, junctions=False)
        return self.plan_lanes(o.lane, o.s_m, d.lane, d.s_m)
