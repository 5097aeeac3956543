"""Road network: directed lanes with widths, markings, elevation and connectivity.

A :class:`Lane` is a centre-line polyline (points about 1 m apart) driven in the direction of
its points, with a width, the marking type on each side (``"solid"``, ``"dashed"``,
``"none"``, ``"kerb"``), an elevation profile ``z(s)`` and a speed-limit profile. Lanes link to
their successors; *junction lanes* (``kind`` ``"junction"`` inside X/T junctions, and the
roundabout ``"zone"``, ``"entry"``, ``"exit"`` lanes) belong to a conflict group and carry
the set of other junction lanes they geometrically conflict with (their centre lines come
closer than :data:`CONFLICT_DISTANCE_M`), which the traffic reservation uses.

Frenet coordinates of a point ``p`` on a lane: ``s`` is the arc length of the closest
centre-line point and ``d`` the signed lateral offset, positive to the left of the driving
direction. :class:`RoadNetwork` answers nearest-lane and lanes-near queries through a
uniform grid over the centre-line segments (constant time per query).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from clients.sim.geometry import PolylineSet, arclength, project_to_polyline, tangents

__all__ = ["CONFLICT_DISTANCE_M", "Lane", "LaneProjection", "RoadNetwork", "speed_profiles"]

CONFLICT_DISTANCE_M = 3.0
"""Two junction lanes conflict when their centre lines come closer than this [m]."""
LATERAL_ACCEL_MPS2 = 2.0
"""Lateral acceleration used to turn curvature into a speed limit ``v = sqrt(a / kappa)``."""
COMFORT_DECEL_MPS2 = 2.0
"""Deceleration used to anticipate lower speed limits ahead."""


def speed_profiles(points: np.ndarray, limit_mps: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Curvature ``kappa`` [1/m], speed limit ``v_lim = min(limit, sqrt(a_lat / |kappa|))`` and the
    anticipating profile ``v_safe(s) = min_{s' >= s} sqrt(v_lim(s')^2 + 2 b (s' - s))`` on one polyline."""
    s = arclength(points)
    t = tangents(points)
    heading = np.unwrap(np.arctan2(t[:, 1], t[:, 0]))
    kappa = np.gradient(heading, s) if len(s) > 2 else np.zeros(len(s))
    # Max over a +-4 m window, so a vehicle is slowed before and through the whole bend.
    k_abs = np.abs(kappa)
    win = np.array([np.max(k_abs[(s >= si - 4.0) & (s <= si + 4.0)]) for si in s])
    v_lim = np.minimum(limit_mps, np.sqrt(LATERAL_ACCEL_MPS2 / np.maximum(win, 1e-6)))
    v_safe = v_lim.copy()
    for i in range(len(s) - 2, -1, -1):
        v_safe[i] = min(v_lim[i], math.sqrt(v_safe[i + 1] ** 2 + 2 * COMFORT_DECEL_MPS2 * (s[i + 1] - s[i])))
    return kappa, v_lim, v_safe


@dataclass
class Lane:
    """One directed lane.

    Attributes:
        id: index in :attr:`RoadNetwork.lanes`.
        points: ``(N, 2)`` centre line [m], in driving order.
        width_m: lane width [m].
        left_marking, right_marking: ``"solid" | "dashed" | "none" | "kerb"``.
        kind: ``"road" | "junction" | "ring" | "zone" | "entry" | "exit"``.
        limit_mps: posted speed limit [m/s] (before curvature).
        z: ``(N,)`` elevation of the centre line [m].
        group: conflict group id (a junction, or one roundabout arm), -1 for plain lanes.
        priority: reservation priority (roundabout circulating lanes 1, others 0).
        edge: index of the road edge this lane belongs to (-1 for junction lanes).
        successors, predecessors: lane ids.
        conflicts: ids of junction lanes whose centre lines come within ``CONFLICT_DISTANCE_M``.
        conflict_span: for each conflicting lane, the arc-length interval ``(s_in, s_out)`` [m] of
            *this* lane that lies within ``CONFLICT_DISTANCE_M`` of it (the conflict zone).
    """

    id: int
    points: np.ndarray
    width_m: float
    left_marking: str
    right_marking: str
    kind: str
    limit_mps: float
    z: np.ndarray
    group: int = -1
    priority: int = 0
    edge: int = -1
    successors: list[int] = field(default_factory=list)
    predecessors: list[int] = field(default_factory=list)
    conflicts: frozenset[int] = frozenset()
    conflict_span: dict[int, tuple[float, float]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.s = arclength(self.points)
        t = tangents(self.points)
        self.heading = np.arctan2(t[:, 1], t[:, 0])
        self.kappa, self.v_lim, self.v_safe = speed_profiles(self.points, self.limit_mps)
        self.grade = np.gradient(self.z, self.s) if len(self.s) > 2 else np.zeros(len(self.s))

    @property
    def is_junction(self) -> bool:
        """True for lanes that need a reservation (junction and roundabout zone/entry/exit lanes)."""
        return self.group >= 0

    @property
    def length_m(self) -> float:
        """Arc length of the centre line [m]."""
        return float(self.s[-1])

    def position(self, s_m: float, d_m: float = 0.0) -> np.ndarray:
        """World point ``(2,)`` at Frenet ``(s, d)`` (``s`` clamped to the lane)."""
        s_m = min(max(s_m, 0.0), self.length_m)
        x = np.interp(s_m, self.s, self.points[:, 0])
        y = np.interp(s_m, self.s, self.points[:, 1])
        h = self.heading_at(s_m)
        return np.array([x - d_m * math.sin(h), y + d_m * math.cos(h)])

    def heading_at(self, s_m: float) -> float:
        """Heading [rad] of the centre line at ``s_m``."""
        h = np.unwrap(self.heading)
        return float(np.interp(s_m, self.s, h))

    def z_at(self, s_m: float) -> float:
        """Elevation [m] at ``s_m``."""
        return float(np.interp(s_m, self.s, self.z))

    def grade_at(self, s_m: float) -> float:
        """Longitudinal grade ``dz/ds`` at ``s_m`` (dimensionless)."""
        return float(np.interp(s_m, self.s, self.grade))

    def frenet(self, xy: np.ndarray) -> tuple[float, float]:
        """``(s, d)`` of a world point."""
        s, d, _ = project_to_polyline(self.points, np.asarray(xy, dtype=float))
        return s, d

    def boundaries(self) -> tuple[np.ndarray, np.ndarray]:
        """Left and right boundary polylines ``(N, 2)`` at ``d = +-width / 2``."""
        n = np.stack([-np.sin(self.heading), np.cos(self.heading)], axis=1)
        half = self.width_m / 2.0
        return self.points + half * n, self.points - half * n


@dataclass(frozen=True)
class LaneProjection:
    """A point expressed on one lane: lane id, Frenet ``(s, d)`` [m], distance to the centre line [m],
    and the heading difference (point heading minus lane heading, wrapped) [rad] when a heading was given."""

    lane: int
    s_m: float
    d_m: float
    distance_m: float
    dyaw_rad: float = 0.0


class RoadNetwork:
    """All lanes of a town with vectorised lookups.

    Args:
        lanes: the lanes, ``lanes[i].id == i``, successors already linked.
        cell_m: grid cell size of the segment index [m].
    """

    GRID_MARGIN_M = 4.0
    """Queries by :meth:`lanes_near` are exact for radii up to this [m]."""

    def __init__(self, lanes: list[Lane], cell_m: float = 6.0):
        self.lanes = lanes
        for i, lane in enumerate(lanes):
            if lane.id != i:
                raise ValueError(f"lane at index {i} has id {lane.id}")
        self.polys = PolylineSet(
            [ln.points for ln in lanes],
            {
                "z": [ln.z for ln in lanes],
                "v_lim": [ln.v_lim for ln in lanes],
                "v_safe": [ln.v_safe for ln in lanes],
            },
        )
        self.length = self.polys.length
        self.is_junction = np.array([ln.is_junction for ln in lanes])
        self.priority = np.array([ln.priority for ln in lanes])
        self.width = np.array([ln.width_m for ln in lanes])
        self.entry_v_safe = np.array([ln.v_safe[0] for ln in lanes])
        self.conflict_ids = [np.array(sorted(ln.conflicts), dtype=np.int64) for ln in lanes]
        # Segments, lane-contiguous.
        a = np.concatenate([ln.points[:-1] for ln in lanes])
        b = np.concatenate([ln.points[1:] for ln in lanes])
        self.seg_a = a
        self.seg_len = np.linalg.norm(b - a, axis=1)
        self.seg_u = (b - a) / self.seg_len[:, None]
        self.seg_lane = np.concatenate([np.full(len(ln.points) - 1, ln.id) for ln in lanes])
        self.seg_s0 = np.concatenate([ln.s[:-1] for ln in lanes])
        self._build_grid(cell_m)

    # ------------------------------------------------------------------ index
    def _build_grid(self, cell_m: float) -> None:
        if np.max(self.seg_len) > cell_m - self.GRID_MARGIN_M - 0.5:
            raise ValueError("segments too long for the grid cell size")
        mid = self.seg_a + 0.5 * self.seg_len[:, None] * self.seg_u
        lo = mid.min(axis=0) - cell_m
        self._grid_origin = lo
        self._cell = cell_m
        ij = np.floor((mid - lo) / cell_m).astype(np.int64)
        nx, ny = ij.max(axis=0) + 2
        self._grid_shape = (int(nx), int(ny))
        cells, segs = [], []
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                ci = np.clip(ij[:, 0] + di, 0, nx - 1)
                cj = np.clip(ij[:, 1] + dj, 0, ny - 1)
                cells.append(ci * ny + cj)
                segs.append(np.arange(len(mid)))
        cells_a = np.concatenate(cells)
        segs_a = np.concatenate(segs)
        order = np.lexsort((segs_a, cells_a))
        cells_a, segs_a = cells_a[order], segs_a[order]
        keep = np.concatenate([[True], (np.diff(cells_a) != 0) | (np.diff(segs_a) != 0)])
        cells_a, segs_a = cells_a[keep], segs_a[keep]
        self._grid_segs = segs_a
        self._grid_start = np.searchsorted(cells_a, np.arange(nx * ny + 1))

    def _candidates(self, xy: np.ndarray) -> np.ndarray:
        i = int((xy[0] - self._grid_origin[0]) // self._cell)
        j = int((xy[1] - self._grid_origin[1]) // self._cell)
        nx, ny = self._grid_shape
        if not (0 <= i < nx and 0 <= j < ny):
            return self._grid_segs[:0]
        c = i * ny + j
        return self._grid_segs[self._grid_start[c] : self._grid_start[c + 1]]

    def _project_segments(
        self, xy: np.ndarray, segs: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rel = xy - self.seg_a[segs]
        u = self.seg_u[segs]
        t = np.clip(rel[:, 0] * u[:, 0] + rel[:, 1] * u[:, 1], 0.0, self.seg_len[segs])
        px = rel[:, 0] - t * u[:, 0]
        py = rel[:, 1] - t * u[:, 1]
        dist = np.sqrt(px * px + py * py)
        d = u[:, 0] * rel[:, 1] - u[:, 1] * rel[:, 0]
        return self.seg_s0[segs] + t, d, dist

    # ---------------------------------------------------------------- queries
    def lanes_near(
        self, xy: np.ndarray, radius_m: float = 3.0
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Every lane whose centre line passes within ``radius_m`` (<= 4 m) of ``xy``.

        Returns ``(lane_ids, s_m, d_m, dist_m)`` arrays, one entry per lane (its closest point).
        """
        xy = np.asarray(xy, dtype=float)
        segs = self._candidates(xy)
        if len(segs) == 0:
            e = np.zeros(0)
            return e.astype(np.int64), e, e, e
        s, d, dist = self._project_segments(xy, segs)
        m = dist <= radius_m
        segs, s, d, dist = segs[m], s[m], d[m], dist[m]
        lanes = self.seg_lane[segs]
        order = np.lexsort((dist, lanes))
        lanes, s, d, dist = lanes[order], s[order], d[order], dist[order]
        first = np.concatenate([[True], np.diff(lanes) != 0]) if len(lanes) else np.zeros(0, bool)
        return lanes[first], s[first], d[first], dist[first]

    def nearest_lane(
        self,
        xy: np.ndarray,
        yaw_rad: float | None = None,
        max_dyaw_rad: float = math.pi / 2,
        junctions: bool = True,
    ) -> LaneProjection:
        """The lane whose centre line is closest to ``xy``; with ``yaw_rad`` only lanes whose heading
        at the closest point is within ``max_dyaw_rad`` of it; ``junctions=False`` skips junction lanes."""
        xy = np.asarray(xy, dtype=float)
        segs = self._candidates(xy)
        for attempt in range(2):
            if attempt == 1 or len(segs) == 0:
                segs = np.arange(len(self.seg_lane))
            s, d, dist = self._project_segments(xy, segs)
            ok = np.ones(len(segs), dtype=bool)
            dyaw = np.zeros(len(segs))
            if yaw_rad is not None:
                h = np.arctan2(self.seg_u[segs, 1], self.seg_u[segs, 0])
                dyaw = (yaw_rad - h + math.pi) % (2 * math.pi) - math.pi
                ok &= np.abs(dyaw) <= max_dyaw_rad
            if not junctions:
                ok &= ~self.is_junction[self.seg_lane[segs]]
            if np.any(ok):
                k = int(np.argmin(np.where(ok, dist, np.inf)))
                return LaneProjection(
                    int(self.seg_lane[segs[k]]), float(s[k]), float(d[k]), float(dist[k]), float(dyaw[k])
                )
        raise ValueError("no lane matches the query")

    def lane_at(self, xy: np.ndarray, yaw_rad: float | None = None) -> int:
        """Id of a lane whose strip ``|d| <= width / 2`` contains ``xy`` (preferring one whose heading
        is within 90 deg of ``yaw_rad``), or -1 when the point is on no lane."""
        lanes, s, _, dist = self.lanes_near(xy, radius_m=self.GRID_MARGIN_M)
        inside = dist <= self.width[lanes] / 2.0
        lanes, s = lanes[inside], s[inside]
        if len(lanes) == 0:
            return -1
        if yaw_rad is not None:
            _, hdg = self.polys.sample(lanes, s)
            dy = np.abs((yaw_rad - hdg + math.pi) % (2 * math.pi) - math.pi)
            return int(lanes[np.argmin(dy)])
        return int(lanes[0])

    def position(self, lane: int, s_m: float, d_m: float = 0.0) -> np.ndarray:
        """World point of Frenet ``(s, d)`` on ``lane``."""
        return self.lanes[lane].position(s_m, d_m)

    def heading(self, lane: int, s_m: float) -> float:
        """Lane heading [rad] at ``s_m``."""
        return self.lanes[lane].heading_at(s_m)

    def boundaries(self, lane: int) -> tuple[np.ndarray, np.ndarray]:
        """Left and right boundary polylines of ``lane``."""
        return self.lanes[lane].boundaries()

    def successors(self, lane: int) -> list[int]:
        """Lane ids that follow ``lane``."""
        return self.lanes[lane].successors

    def strongly_connected(self) -> bool:
        """True when every lane can reach every other lane (no dead ends or one-way traps)."""
        n = len(self.lanes)

        def reach(adj: list[list[int]]) -> int:
            seen = {0}
            stack = [0]
            while stack:
                for j in adj[stack.pop()]:
                    if j not in seen:
                        seen.add(j)
                        stack.append(j)
            return len(seen)

        fwd = [ln.successors for ln in self.lanes]
        bwd = [ln.predecessors for ln in self.lanes]
        return reach(fwd) == n and reach(bwd) == n
