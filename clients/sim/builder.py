"""Build a :class:`Town` (lanes, junctions, roundabouts, sidewalks, crosswalks) from a road layout.

A :class:`Layout` is a graph: nodes (junctions or roundabouts) joined by two-lane roads (one
lane each way, right-hand traffic). Each road's centre line is the polygon
``node_a -> via... -> node_b`` with corners rounded by circular fillets (exact radius); it is
*trimmed* back from each node by the node's junction radius, and its two lanes are the
centre line offset by ``-w/2`` (to the right of each driving direction).

* Junction node (T, X, corners, any angles): trim radius
  ``r = max(10, (w + 2) / tan(beta / 2) + 4.5)`` over the angular gaps ``beta < 180 deg``
  between neighbouring roads, so acute junctions get bigger boxes. Every incoming lane is
  linked to every outgoing lane of another road whose turn angle is at most 150 deg by a
  cubic Bezier tangent to both lanes, whose two handle lengths are chosen (on a grid of
  0.15-0.75 chord) to minimise its peak curvature.
* Roundabout node: a one-lane ring of centre-line radius ``R`` driven counter-clockwise. For
  an arm at angle ``theta`` the ring is split into a *zone* lane ``theta - alpha .. theta +
  alpha`` (the exit leaves at its start, the entry joins at its end; ``alpha = min(37 deg,
  gap / 2 - 7 deg)`` for the smallest angular gap between arms) and *ring* lanes between
  neighbouring zones; entry and exit connectors are Bezier curves as above.
* Junction lanes (junction, zone, entry, exit) of one junction / roundabout arm form a
  conflict group; within a group two lanes conflict when their centre lines come closer than
  :data:`~clients.sim.network.CONFLICT_DISTANCE_M`.
* Pedestrian paths: a sidewalk on each side of every road (offset ``w + 0.3 + 1.0`` m) and a
  crosswalk across the road :data:`CROSSWALK_SETBACK_M` before every junction or roundabout
  with three or more roads.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from clients.sim.geometry import (
    arc_points,
    arclength,
    bezier,
    fillet_polyline,
    offset_polyline,
    project_to_polyline,
)
from clients.sim.network import CONFLICT_DISTANCE_M, Lane, RoadNetwork
from clients.sim.terrain import Terrain

__all__ = [
    "CROSSWALK_SETBACK_M",
    "Crosswalk",
    "EdgeSpec",
    "Layout",
    "NodeSpec",
    "Road",
    "Sidewalk",
    "Town",
    "build_town",
]

KERB_M = 0.3
"""Kerb width between the road edge and the sidewalk [m]."""
SIDEWALK_M = 2.0
"""Sidewalk width [m]."""
CROSSWALK_SETBACK_M = 10.0
"""Distance from the junction boundary (lane end) to the crosswalk centre [m]."""
CROSSWALK_WIDTH_M = 3.0
"""Crosswalk width along the road [m]."""
MAX_TURN_RAD = math.radians(150.0)
"""Sharper turning movements than this are not offered at junctions."""
LANE_SPACING_M = 1.0


@dataclass(frozen=True)
class NodeSpec:
    """A junction or roundabout at ``(x_m, y_m)``; ``radius_m`` is a roundabout ring's centre-line radius."""

    name: str
    x_m: float
    y_m: float
    kind: str = "junction"
    radius_m: float = 16.0


@dataclass(frozen=True)
class EdgeSpec:
    """A two-lane road from node ``a`` to node ``b`` through ``via`` points (corners filleted with ``radius_m``)."""

    a: str
    b: str
    via: tuple[tuple[float, float], ...] = ()
    radius_m: float = 20.0
    limit_mps: float = 9.0
    centre: str = "dashed"


@dataclass(frozen=True)
class Layout:
    """A road graph plus terrain."""

    name: str
    nodes: tuple[NodeSpec, ...]
    edges: tuple[EdgeSpec, ...]
    terrain: Terrain = field(default_factory=Terrain)
    lane_width_m: float = 3.5


@dataclass
class Road:
    """A built road: trimmed centre line, its two lanes and its centre marking."""

    edge: int
    centre: np.ndarray
    forward_lane: int
    backward_lane: int
    centre_marking: str
    half_width_m: float


@dataclass
class Sidewalk:
    """A pedestrian path along one side of a road, in the road's direction.

    ``crosswalk_at[e]`` is the crosswalk at end ``e`` (0: ``s = 0``, 1: ``s = L``) or -1;
    ``opposite`` is the sidewalk on the other side of the same road; ``side`` 0 is the road's
    left side (the crosswalk's ``s = 0`` end), 1 its right side.
    """

    id: int
    points: np.ndarray
    crosswalk_at: tuple[int, int]
    opposite: int
    side: int


@dataclass
class Crosswalk:
    """A zebra crossing from the road's left sidewalk (``s = 0``) to its right one.

    ``lanes`` lists ``(lane_id, s_m)`` of the lane centre lines it crosses.
    """

    id: int
    points: np.ndarray
    lanes: list[tuple[int, float]]
    road: int


@dataclass
class Town:
    """Everything static about a town: lanes, road surfaces, pedestrian paths, terrain."""

    name: str
    network: RoadNetwork
    terrain: Terrain
    roads: list[Road]
    junction_polygons: list[np.ndarray]
    islands: list[tuple[float, float, float]]
    sidewalks: list[Sidewalk]
    crosswalks: list[Crosswalk]
    stop_lines: list[tuple[np.ndarray, np.ndarray]]
    bounds: tuple[float, float, float, float]
    edge_lanes: dict[tuple[str, str, int], int]

    def lane_between(self, a: str, b: str, k: int = 0) -> int:
        """Id of the lane driven from node ``a`` to node ``b`` on the ``k``-th road joining them."""
        return self.edge_lanes[(a, b, k)]


def _unit(angle: float) -> np.ndarray:
    return np.array([math.cos(angle), math.sin(angle)])


def _connector(p0: np.ndarray, h0: float, p1: np.ndarray, h1: float) -> np.ndarray:
    """Cubic Bezier from ``(p0, h0)`` to ``(p1, h1)`` whose two handle lengths ``k_i * chord`` are
    chosen on a grid to minimise the peak curvature ``max |B' x B''| / |B'|^3``."""
    chord = float(np.linalg.norm(p1 - p0))
    u0, u1 = _unit(h0), _unit(h1)
    ks = np.linspace(0.15, 0.75, 13)
    k0, k1 = (g.reshape(-1, 1, 1) for g in np.meshgrid(ks, ks, indexing="ij"))
    c0 = p0 + k0 * chord * u0  # (K, 1, 2)
    c1 = p1 - k1 * chord * u1
    t = np.linspace(0.0, 1.0, 61).reshape(1, -1, 1)
    d1 = 3 * (1 - t) ** 2 * (c0 - p0) + 6 * (1 - t) * t * (c1 - c0) + 3 * t**2 * (p1 - c1)
    d2 = 6 * (1 - t) * (c1 - 2 * c0 + p0) + 6 * t * (p1 - 2 * c1 + c0)
    cross = np.abs(d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0])
    kappa = cross / np.maximum(np.linalg.norm(d1, axis=-1), 1e-9) ** 3
    best = int(np.argmin(kappa.max(axis=1)))
    return bezier(p0, c0[best, 0], c1[best, 0], p1, LANE_SPACING_M)


def _heading(points: np.ndarray, at_end: bool) -> float:
    d = points[-1] - points[-2] if at_end else points[1] - points[0]
    return math.atan2(d[1], d[0])


def _convex_hull(points: np.ndarray) -> np.ndarray:
    pts = sorted({(round(float(x), 6), round(float(y), 6)) for x, y in points})
    if len(pts) < 3:
        return np.array(pts)

    def half(seq: list[tuple[float, float]]) -> list[tuple[float, float]]:
        out: list[tuple[float, float]] = []
        for p in seq:
            while len(out) >= 2:
                (ax, ay), (bx, by) = out[-2], out[-1]
                if (bx - ax) * (p[1] - ay) - (by - ay) * (p[0] - ax) <= 0:
                    out.pop()
                else:
                    break
            out.append(p)
        return out

    lower, upper = half(pts), half(pts[::-1])
    return np.array(lower[:-1] + upper[:-1])


class _Builder:
    def __init__(self, layout: Layout):
        self.layout = layout
        self.w = layout.lane_width_m
        self.nodes = {n.name: n for n in layout.nodes}
        self.lanes: list[dict] = []
        self.groups = 0
        self.junction_polygons: list[np.ndarray] = []
        self.islands: list[tuple[float, float, float]] = []
        self.stop_lines: list[tuple[np.ndarray, np.ndarray]] = []

    def add_lane(self, points: np.ndarray, **kw) -> int:
        self.lanes.append({"points": points, **kw})
        return len(self.lanes) - 1

    # ------------------------------------------------------------- geometry
    def raw_centres(self) -> list[np.ndarray]:
        out = []
        for e in self.layout.edges:
            a, b = self.nodes[e.a], self.nodes[e.b]
            verts = np.array([(a.x_m, a.y_m), *e.via, (b.x_m, b.y_m)], dtype=float)
            out.append(fillet_polyline(verts, e.radius_m, LANE_SPACING_M) if len(verts) > 2 else verts)
        return out

    def incidence(self, centres: list[np.ndarray]) -> dict[str, list[tuple[int, bool, float]]]:
        """node -> [(edge, edge starts here, outward angle)]."""
        inc: dict[str, list[tuple[int, bool, float]]] = {n: [] for n in self.nodes}
        for i, (e, c) in enumerate(zip(self.layout.edges, centres, strict=True)):
            d0 = c[min(3, len(c) - 1)] - c[0]
            d1 = c[max(-4, -len(c))] - c[-1]
            inc[e.a].append((i, True, math.atan2(d0[1], d0[0])))
            inc[e.b].append((i, False, math.atan2(d1[1], d1[0])))
        for n, lst in inc.items():
            if len(lst) < 2:
                raise ValueError(f"node {n} has degree {len(lst)}; dead ends are not supported")
        return inc

    def trim_radius(self, node: NodeSpec, arms: list[tuple[int, bool, float]]) -> float:
        if node.kind == "roundabout":
            return node.radius_m + self.w / 2.0 + 10.0
        ang = sorted(a % (2 * math.pi) for _, _, a in arms)
        gaps = [(ang[(i + 1) % len(ang)] - ang[i]) % (2 * math.pi) for i in range(len(ang))]
        r = 10.0
        for g in gaps:
            if 1e-3 < g < math.pi - 1e-3:
                r = max(r, (self.w + 2.0) / math.tan(g / 2.0) + 4.5)
        return r

    # ---------------------------------------------------------------- build
    def build(self) -> Town:
        lay, w = self.layout, self.w
        centres = self.raw_centres()
        inc = self.incidence(centres)
        trim = {n: self.trim_radius(self.nodes[n], arms) for n, arms in inc.items()}
        roads: list[Road] = []
        edge_lanes: dict[tuple[str, str, int], int] = {}
        for i, (e, c) in enumerate(zip(lay.edges, centres, strict=True)):
            s = arclength(c)
            lo, hi = trim[e.a], s[-1] - trim[e.b]
            if hi - lo < 2 * CROSSWALK_SETBACK_M + 6.0:
                raise ValueError(f"road {e.a}-{e.b} too short after trimming ({hi - lo:.1f} m)")
            si = np.linspace(lo, hi, int(math.ceil((hi - lo) / LANE_SPACING_M)) + 1)
            cc = np.stack([np.interp(si, s, c[:, 0]), np.interp(si, s, c[:, 1])], axis=1)
            fwd = self.add_lane(
                offset_polyline(cc, -w / 2),
                kind="road",
                left=e.centre,
                right="kerb",
                limit=e.limit_mps,
                edge=i,
                a=e.a,
                b=e.b,
            )
            bwd = self.add_lane(
                offset_polyline(cc[::-1], -w / 2),
                kind="road",
                left=e.centre,
                right="kerb",
                limit=e.limit_mps,
                edge=i,
                a=e.b,
                b=e.a,
            )
            roads.append(Road(i, cc, fwd, bwd, e.centre, w))
            k = sum(1 for key in edge_lanes if key[:2] == (e.a, e.b))
            edge_lanes[(e.a, e.b, k)] = fwd
            edge_lanes[(e.b, e.a, k)] = bwd
        succ: dict[int, list[int]] = {}
        for name, arms in inc.items():
            node = self.nodes[name]
            ends = []  # (incoming lane, outgoing lane, outward angle, edge)
            for edge, starts_here, ang in arms:
                r = roads[edge]
                inc_lane, out_lane = (
                    (r.backward_lane, r.forward_lane) if starts_here else (r.forward_lane, r.backward_lane)
                )
                ends.append((inc_lane, out_lane, ang, edge, starts_here))
            if node.kind == "roundabout":
                self.build_roundabout(node, ends, succ)
            else:
                self.build_junction(node, ends, succ, roads)
        return self.finish(roads, succ, edge_lanes, inc)

    def build_junction(
        self, node: NodeSpec, ends: list, succ: dict[int, list[int]], roads: list[Road]
    ) -> None:
        group = self.groups
        self.groups += 1
        corners = []
        for inc_lane, _out_lane, _ang, edge, starts_here in ends:
            p_in = self.lanes[inc_lane]["points"]
            h_in = _heading(p_in, at_end=True)
            for _inc2, out2, _a2, edge2, _s2 in ends:
                if edge2 == edge:
                    continue
                p_out = self.lanes[out2]["points"]
                h_out = _heading(p_out, at_end=False)
                turn = (h_out - h_in + math.pi) % (2 * math.pi) - math.pi
                if abs(turn) > MAX_TURN_RAD:
                    continue
                pts = _connector(p_in[-1], h_in, p_out[0], h_out)
                lim = min(self.lanes[inc_lane]["limit"], self.lanes[out2]["limit"])
                j = self.add_lane(pts, kind="junction", left="none", right="none", limit=lim, group=group)
                succ.setdefault(inc_lane, []).append(j)
                succ.setdefault(j, []).append(out2)
            if len(ends) >= 3:
                n = np.array([-math.sin(h_in), math.cos(h_in)])
                self.stop_lines.append((p_in[-1] + n * self.w / 2, p_in[-1] - n * self.w / 2))
            c = roads[edge].centre
            end = c[0] if starts_here else c[-1]
            hc = _heading(c, at_end=not starts_here)
            nn = np.array([-math.sin(hc), math.cos(hc)])
            corners += [end + nn * self.w, end - nn * self.w]
        self.junction_polygons.append(_convex_hull(np.array(corners)))

    def build_roundabout(self, node: NodeSpec, ends: list, succ: dict[int, list[int]]) -> None:
        centre = np.array([node.x_m, node.y_m])
        R = node.radius_m
        ends = sorted(ends, key=lambda t: t[2] % (2 * math.pi))
        thetas = [t[2] % (2 * math.pi) for t in ends]
        gaps = [(thetas[(i + 1) % len(thetas)] - thetas[i]) % (2 * math.pi) for i in range(len(thetas))]
        alpha = min(math.radians(37.0), min(gaps) / 2.0 - math.radians(7.0))
        self.islands.append((node.x_m, node.y_m, R - self.w / 2))
        zones, rings, entries, exits = [], [], [], []
        for i, (inc_lane, out_lane, _ang, _edge, _starts) in enumerate(ends):
            th = thetas[i]
            th_next = th + gaps[i]
            group = self.groups
            self.groups += 1
            zone_pts = arc_points(centre, R, th - alpha, th + alpha, LANE_SPACING_M)
            ring_pts = arc_points(centre, R, th + alpha, th_next - alpha, LANE_SPACING_M)
            zones.append(
                self.add_lane(
                    zone_pts, kind="zone", left="kerb", right="none", limit=9.0, group=group, priority=1
                )
            )
            rings.append(self.add_lane(ring_pts, kind="ring", left="kerb", right="kerb", limit=9.0))
            p_in = self.lanes[inc_lane]["points"]
            q_in = centre + R * _unit(th + alpha)
            entries.append(
                self.add_lane(
                    _connector(p_in[-1], _heading(p_in, True), q_in, th + alpha + math.pi / 2),
                    kind="entry",
                    left="none",
                    right="none",
                    limit=9.0,
                    group=group,
                )
            )
            p_out = self.lanes[out_lane]["points"]
            q_out = centre + R * _unit(th - alpha)
            exits.append(
                self.add_lane(
                    _connector(q_out, th - alpha + math.pi / 2, p_out[0], _heading(p_out, False)),
                    kind="exit",
                    left="none",
                    right="none",
                    limit=9.0,
                    group=group,
                    priority=1,
                )
            )
            succ.setdefault(inc_lane, []).append(entries[i])
            succ.setdefault(exits[i], []).append(out_lane)
        n = len(ends)
        for i in range(n):
            succ.setdefault(zones[i], []).append(rings[i])
            succ.setdefault(entries[i], []).append(rings[i])
            succ.setdefault(rings[i], []).extend([zones[(i + 1) % n], exits[(i + 1) % n]])

    def finish(self, roads: list[Road], succ: dict[int, list[int]], edge_lanes: dict, inc: dict) -> Town:
        terrain = self.layout.terrain
        lanes = []
        for i, d in enumerate(self.lanes):
            pts = d["points"]
            lanes.append(
                Lane(
                    id=i,
                    points=pts,
                    width_m=self.w,
                    left_marking=d["left"],
                    right_marking=d["right"],
                    kind=d["kind"],
                    limit_mps=d["limit"],
                    z=terrain.height(pts[:, 0], pts[:, 1]),
                    group=d.get("group", -1),
                    priority=d.get("priority", 0),
                    edge=d.get("edge", -1),
                )
            )
        for i, nxt in succ.items():
            lanes[i].successors = list(nxt)
            for j in nxt:
                lanes[j].predecessors.append(i)
        for ln in lanes:
            if not ln.successors:
                raise ValueError(f"lane {ln.id} ({ln.kind}) has no successor")
        by_group: dict[int, list[Lane]] = {}
        for ln in lanes:
            if ln.group >= 0:
                by_group.setdefault(ln.group, []).append(ln)
        for members in by_group.values():
            for a in members:
                span: dict[int, tuple[float, float]] = {}
                for b in members:
                    if b.id != a.id:
                        dist = np.min(
                            np.linalg.norm(a.points[:, None, :] - b.points[None, :, :], axis=2), axis=1
                        )
                        close = dist < CONFLICT_DISTANCE_M
                        if close.any():
                            span[b.id] = (float(a.s[close].min()), float(a.s[close].max()))
                a.conflicts = frozenset(span)
                a.conflict_span = span
        network = RoadNetwork(lanes)
        sidewalks, crosswalks = self.pedestrian_paths(roads, network, inc)
        allpts = np.concatenate([ln.points for ln in lanes])
        m = 20.0
        bounds = (
            float(allpts[:, 0].min() - m),
            float(allpts[:, 1].min() - m),
            float(allpts[:, 0].max() + m),
            float(allpts[:, 1].max() + m),
        )
        return Town(
            name=self.layout.name,
            network=network,
            terrain=terrain,
            roads=roads,
            junction_polygons=self.junction_polygons,
            islands=self.islands,
            sidewalks=sidewalks,
            crosswalks=crosswalks,
            stop_lines=self.stop_lines,
            bounds=bounds,
            edge_lanes=edge_lanes,
        )

    def pedestrian_paths(
        self, roads: list[Road], network: RoadNetwork, inc: dict
    ) -> tuple[list[Sidewalk], list[Crosswalk]]:
        sidewalks: list[Sidewalk] = []
        crosswalks: list[Crosswalk] = []
        off = self.w + KERB_M + SIDEWALK_M / 2
        degree = {n: len(a) for n, a in inc.items()}
        for road in roads:
            e = self.layout.edges[road.edge]
            c = road.centre
            s = arclength(c)
            has = (degree[e.a] >= 3, degree[e.b] >= 3)
            lo = CROSSWALK_SETBACK_M if has[0] else 0.0
            hi = s[-1] - CROSSWALK_SETBACK_M if has[1] else s[-1]
            si = np.linspace(lo, hi, int(math.ceil((hi - lo) / LANE_SPACING_M)) + 1)
            cc = np.stack([np.interp(si, s, c[:, 0]), np.interp(si, s, c[:, 1])], axis=1)
            cw_ids = [-1, -1]
            for end, present in enumerate(has):
                if not present:
                    continue
                p, q = (cc[0], cc[1]) if end == 0 else (cc[-1], cc[-2])
                t = (q - p) if end == 0 else (p - q)
                t = t / np.linalg.norm(t)
                n = np.array([-t[1], t[0]])
                pts = np.stack([p + off * n, p - off * n])
                lanes = []
                for lane_id in (road.forward_lane, road.backward_lane):
                    ls, _, _ = project_to_polyline(network.lanes[lane_id].points, p)
                    lanes.append((lane_id, float(ls)))
                cw_ids[end] = len(crosswalks)
                crosswalks.append(Crosswalk(len(crosswalks), pts, lanes, road.edge))
            left = Sidewalk(
                len(sidewalks), offset_polyline(cc, off), (cw_ids[0], cw_ids[1]), len(sidewalks) + 1, 0
            )
            right = Sidewalk(
                len(sidewalks) + 1, offset_polyline(cc, -off), (cw_ids[0], cw_ids[1]), len(sidewalks), 1
            )
            sidewalks += [left, right]
        return sidewalks, crosswalks


def build_town(layout: Layout) -> Town:
    """Build the lanes, junctions, roundabouts, sidewalks and crosswalks of ``layout``."""
    return _Builder(layout).build()
