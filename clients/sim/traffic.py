"""NPC vehicles: lane following with IDM car following; junction rules in :mod:`~clients.sim.junctions`.

Every NPC ``i`` is a point ``(lane_i, s_i)`` on a lane centre line (its box centre) with
speed ``v_i`` and a *path* of the next :data:`PATH_LANES` lanes (random successors, drawn
from the episode's generator as the path is extended). Distances along the path are
``D[i, 0] = -s_i`` and ``D[i, k] = D[i, k-1] + L(path[i, k-1])``; an object at ``(lane, s)``
with ``lane = path[i, k]`` lies ``D[i, k] + s`` ahead.

Longitudinal model: the Intelligent Driver Model
``a = a_max [1 - (v / v0)^4 - (s* / gap)^2]``, ``s* = s0 + v T + v (v - v_lead) / (2 sqrt(a_max b))``,
applied to the nearest object ahead on the path (other NPCs, the ego, and the rear of a
vehicle that has just turned into another lane) and to *stop points* (a junction lane without
a ticket, a conflict zone to yield at, an occupied crosswalk), taking the minimum. ``v0`` is the lowest of the driver's
desired speed, the lane's curvature-aware limit and ``sqrt(v_entry(k)^2 + 2 b D[i, k])`` for
the lanes ahead. Positions are also clamped so a vehicle never passes its leader's rear or
an active stop point.

Junctions: :class:`~clients.sim.junctions.JunctionManager` (tickets in arrival order,
yielding at conflict zones to earlier tickets) supplies each NPC's stop gap there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from clients.sim.junctions import EGO_ID, NO_LEAD, EgoInput, JunctionManager
from clients.sim.network import RoadNetwork

__all__ = ["EGO_ID", "PATH_LANES", "EgoInput", "IDMParams", "Traffic"]

PATH_LANES = 4
"""Lanes of look-ahead kept per NPC."""
_KEY = 10_000.0  # lane stride in the sorted (lane, s) keys; lanes are shorter than this


@dataclass(frozen=True)
class IDMParams:
    """IDM parameters: max acceleration ``a_max`` [m/s^2], comfortable deceleration ``b`` [m/s^2],
    time headway ``T`` [s], standstill gap ``s0`` [m] (``s0_stop`` to stop points), and the
    hard deceleration limit [m/s^2]."""

    a_max: float = 2.0
    b: float = 2.5
    T: float = 1.2
    s0: float = 2.0
    s0_stop: float = 0.8
    max_decel: float = 9.0


class Traffic:
    """Vectorised NPC vehicles.

    Args:
        network: the lanes.
        n: number of vehicles.
        rng: the episode's generator (spawn, sizes, route choices).
        keep_clear: ``(M, 3)`` rows ``(x, y, radius)``: no spawn within these discs.
        params: IDM parameters.
    """

    def __init__(
        self,
        network: RoadNetwork,
        n: int,
        rng: np.random.Generator,
        keep_clear: np.ndarray,
        params: IDMParams | None = None,
    ):
        self.net = network
        self.p = params or IDMParams()
        self.rng = rng
        self._spawn(n, np.atleast_2d(keep_clear))
        n = self.n
        self.length = rng.uniform(3.9, 4.9, n)
        self.width = rng.uniform(1.7, 1.95, n)
        self.height = rng.uniform(1.4, 1.8, n)
        palette = np.array(
            [
                [200, 30, 30],
                [30, 60, 180],
                [230, 230, 230],
                [40, 40, 40],
                [150, 150, 160],
                [20, 120, 60],
                [220, 180, 30],
                [120, 60, 20],
                [90, 20, 110],
                [240, 120, 30],
            ]
        )
        self.color = palette[rng.integers(0, len(palette), n)].astype(np.uint8)
        self.speed_factor = rng.uniform(0.8, 1.0, n)  # fraction of the speed limit each driver keeps
        self.v = rng.uniform(0.0, 0.6, n) * self.net.polys.attribute("v_safe", self.lane, self.s)
        self.prev = np.full(n, -1, dtype=np.int64)
        self.path = np.empty((n, PATH_LANES), dtype=np.int64)
        self.path[:, 0] = self.lane
        for k in range(1, PATH_LANES):
            self.path[:, k] = [self._choose(int(j)) for j in self.path[:, k - 1]]
        self.junctions = JunctionManager(network, n)
        self.last_gaps = (np.zeros(n), np.zeros(n), np.zeros(n))
        self.lead_id = np.full(n, NO_LEAD, dtype=np.int64)  # whom each NPC follows (_lead_ids)
        self.lead_gap_m = np.full(n, np.inf)  # its gap [m] to that lead
        self.step_count = 0
        self.xy = np.zeros((n, 2))
        self.yaw = np.zeros(n)
        self._update_pose()

    # ----------------------------------------------------------------- setup
    def _spawn(self, n: int, keep_clear: np.ndarray) -> None:
        net = self.net
        roads = np.array([ln.id for ln in net.lanes if ln.kind in ("road", "ring")])
        weights = net.length[roads] / net.length[roads].sum()
        lanes, ss, pts = [], [], []
        for _ in range(n * 30):
            if len(lanes) == n:
                break
            lane = int(self.rng.choice(roads, p=weights))
            L = float(net.length[lane])
            if L < 8.0:
                continue
            s = float(self.rng.uniform(3.0, L - 3.0))
            xy = net.lanes[lane].position(s)
            if len(keep_clear) and np.any(np.hypot(*(keep_clear[:, :2] - xy).T) < keep_clear[:, 2]):
                continue
            if pts and np.min(np.hypot(*(np.array(pts) - xy).T)) < 11.0:
                continue
            lanes.append(lane)
            ss.append(s)
            pts.append(xy)
        self.n = len(lanes)
        self.lane = np.array(lanes, dtype=np.int64)
        self.s = np.array(ss, dtype=float)

    def _choose(self, lane: int) -> int:
        succ = self.net.lanes[lane].successors
        return succ[0] if len(succ) == 1 else int(succ[self.rng.integers(len(succ))])

    def _update_pose(self) -> None:
        if self.n:
            self.xy, self.yaw = self.net.polys.sample(self.lane, self.s)

    # -------------------------------------------------------------- geometry
    def path_offsets(self) -> np.ndarray:
        """``D`` ``(N, P)``: distance from each NPC's centre to the start of each path lane [m]."""
        L = self.net.length[self.path]
        D = np.empty_like(L)
        D[:, 0] = -self.s
        D[:, 1:] = -self.s[:, None] + np.cumsum(L[:, :-1], axis=1)
        return D

    def distance_to(self, lanes: np.ndarray, s: np.ndarray, D: np.ndarray | None = None) -> np.ndarray:
        """``(N, E)`` path distance from each NPC's centre to points ``(lanes[e], s[e])`` (inf when the
        point is not on the NPC's path; negative when it is behind the centre on the current lane)."""
        D = self.path_offsets() if D is None else D
        match = self.path[:, :, None] == np.asarray(lanes)[None, None, :]
        dist = np.where(match, D[:, :, None] + np.asarray(s)[None, None, :], np.inf)
        return dist.min(axis=1)

    @staticmethod
    def _first_ahead(keys: np.ndarray, lanes_q: np.ndarray, s_q: np.ndarray) -> np.ndarray:
        """Index into sorted ``keys`` of the first entry on ``lanes_q`` with ``s > s_q`` (or -1)."""
        idx = np.searchsorted(keys, lanes_q * _KEY + s_q, side="right")
        idx_c = np.minimum(idx, len(keys) - 1)
        ok = (
            (idx < len(keys)) & (np.floor(keys[idx_c] / _KEY + 1e-9) == lanes_q)
            if len(keys)
            else np.zeros(idx.shape, bool)
        )
        return np.where(ok, idx_c, -1)

    # ------------------------------------------------------------------ step
    def step(self, dt_s: float, ego: EgoInput, stop_points: tuple[np.ndarray, np.ndarray]) -> None:
        """Advance all NPCs by ``dt_s``.

        Args:
            ego: the ego's lane occupancy and junction request.
            stop_points: ``(lanes, s)`` of active stop points (occupied crosswalks); front bumpers stop there.
        """
        self.step_count += 1
        p, net, n = self.p, self.net, self.n
        D = self.path_offsets()
        half = self.length / 2.0
        # Objects: NPC centres, rear proxies of NPCs that just changed lane, the ego.
        rear = (self.prev >= 0) & (self.s < half)
        eo = ego.objects
        o_lane = np.concatenate([self.lane, self.prev[rear], [e[0] for e in eo]]).astype(np.int64)
        o_s = np.concatenate([self.s, net.length[self.prev[rear]] + self.s[rear], [e[1] for e in eo]])
        o_v = np.concatenate([self.v, self.v[rear], [max(e[2], 0.0) for e in eo]])
        o_len = np.concatenate([self.length, self.length[rear], [e[3] for e in eo]])
        o_key = o_lane * _KEY + o_s
        order = np.argsort(o_key)
        o_key, o_s, o_v, o_len = o_key[order], o_s[order], o_v[order], o_len[order]
        # Nearest object ahead on each path lane.
        s_thr = np.full((n, PATH_LANES), -50.0)
        s_thr[:, 0] = self.s + 1e-3
        hit = self._first_ahead(o_key, self.path, s_thr)
        dist = np.where(hit >= 0, D + o_s[np.maximum(hit, 0)], np.inf)
        k_lead = np.argmin(dist, axis=1)
        rows = np.arange(n)
        j = hit[rows, k_lead]
        lead_dist = dist[rows, k_lead]
        lead_len = np.where(j >= 0, o_len[np.maximum(j, 0)], 0.0)
        lead_gap = lead_dist - half - lead_len / 2.0
        lead_v = np.where(j >= 0, o_v[np.maximum(j, 0)], 0.0)
        self.lead_id = self._lead_ids(j, order, rear)
        self.lead_gap_m = lead_gap
        # Stop points: occupied crosswalks.
        stop_gap = np.full(n, np.inf)
        sl, ss = stop_points
        if len(sl):
            s_key = np.sort(np.asarray(sl) * _KEY + np.asarray(ss))
            s_s = s_key - np.floor(s_key / _KEY + 1e-9) * _KEY
            thr = np.full((n, PATH_LANES), -50.0)
            thr[:, 0] = self.s + half - 0.3
            sh = self._first_ahead(s_key, self.path, thr)
            stop_gap = np.min(np.where(sh >= 0, D + s_s[np.maximum(sh, 0)], np.inf), axis=1) - half
        junction_gap = self.junctions.update(self, D, lead_dist - lead_len / 2.0, ego)
        self.last_gaps = (lead_gap, stop_gap, junction_gap)  # for diagnostics
        stop_gap = np.minimum(stop_gap, junction_gap)
        # Free-road speed: own limit, then the limits of the lanes ahead.
        v0 = self.speed_factor * net.polys.attribute("v_safe", self.lane, self.s)
        ahead = np.sqrt(
            net.entry_v_safe[self.path[:, 1:]] ** 2 + 2 * p.b * np.maximum(D[:, 1:] - half[:, None], 0.0)
        )
        v0 = np.maximum(np.minimum(v0, ahead.min(axis=1)), 0.5)
        v = self.v
        sqrt_ab = 2.0 * math.sqrt(p.a_max * p.b)
        free = 1.0 - (v / v0) ** 4
        s_lead = p.s0 + np.maximum(0.0, v * p.T + v * (v - lead_v) / sqrt_ab)
        s_stop = p.s0_stop + np.maximum(0.0, v * 0.8 + v * v / sqrt_ab)
        inter = np.maximum(
            (s_lead / np.maximum(lead_gap, 0.05)) ** 2, (s_stop / np.maximum(stop_gap, 0.05)) ** 2
        )
        a = np.clip(p.a_max * (free - inter), -p.max_decel, p.a_max)
        v_new = np.maximum(v + a * dt_s, 0.0)
        ds = 0.5 * (v + v_new) * dt_s
        limit = np.maximum(np.minimum(lead_gap - 0.3, stop_gap), 0.0)
        clamp = ds > limit
        ds = np.where(clamp, limit, ds)
        v_new = np.where(clamp, np.minimum(v_new, ds / dt_s), v_new)
        self.v = v_new
        self.s = self.s + ds
        self._advance_lanes()
        self._update_pose()

    @property
    def lead_is_ego(self) -> np.ndarray:
        """``(n,)`` whether the object each NPC follows is the ego's body (for the diagnosis)."""
        return self.lead_id == EGO_ID

    def _lead_ids(self, j: np.ndarray, order: np.ndarray, rear: np.ndarray) -> np.ndarray:
        """Who each NPC follows: the NPC id of its lead object (a rear proxy counts as its NPC),
        :data:`~clients.sim.junctions.EGO_ID` for the ego, :data:`~clients.sim.junctions.NO_LEAD`
        for none; ``j`` the lead's index in the sorted objects (-1: none), ``order`` the sort."""
        n = self.n
        rear_ids = np.append(np.flatnonzero(rear), 0)
        obj = order[np.maximum(j, 0)]
        npc = np.where(obj < n, obj, rear_ids[np.clip(obj - n, 0, len(rear_ids) - 1)])
        ids = np.where(obj < n + len(rear_ids) - 1, npc, EGO_ID)
        return np.where(j >= 0, ids, NO_LEAD).astype(np.int64)

    def _advance_lanes(self) -> None:
        over = np.flatnonzero(self.s >= self.net.length[self.lane])
        for i in over:
            while self.s[i] >= self.net.length[self.lane[i]]:
                self.s[i] -= self.net.length[self.lane[i]]
                self.prev[i] = self.lane[i]
                self.path[i, :-1] = self.path[i, 1:]
                self.path[i, -1] = self._choose(int(self.path[i, -2]))
                self.lane[i] = self.path[i, 0]

    # ------------------------------------------------------------- queries
    @property
    def ego_tickets(self) -> set[int]:
        """Junction lanes the ego holds a ticket for."""
        return set(self.junctions.ego)

    def ego_stop_on(self, lane: int) -> float:
        """Arc length on ``lane`` where the ego must stop to yield (inf when it may go)."""
        return self.junctions.ego_stop.get(lane, np.inf)
