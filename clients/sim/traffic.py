"""NPC vehicles: lane following with IDM car following and junction reservations.

Every NPC ``i`` is a point ``(lane_i, s_i)`` on a lane centre line (its box centre) with
speed ``v_i`` and a *path* of the next :data:`PATH_LANES` lanes (random successors, drawn
from the episode's generator as the path is extended). Distances along the path are
``D[i, 0] = -s_i`` and ``D[i, k] = D[i, k-1] + L(path[i, k-1])``; an object at ``(lane, s)``
with ``lane = path[i, k]`` lies ``D[i, k] + s`` ahead.

Longitudinal model: the Intelligent Driver Model
``a = a_max [1 - (v / v0)^4 - (s* / gap)^2]``, ``s* = s0 + v T + v (v - v_lead) / (2 sqrt(a_max b))``,
applied to the nearest object ahead on the path (other NPCs, the ego, and the rear of a
vehicle that has just turned into another lane) and to *stop points* (an unreserved junction
lane, an occupied crosswalk), taking the minimum. ``v0`` is the lowest of the driver's
desired speed, the lane's curvature-aware limit and ``sqrt(v_entry(k)^2 + 2 b D[i, k])`` for
the lanes ahead. Positions are also clamped so a vehicle never passes its leader's rear or
an active stop point.

Junction reservation (why NPCs never collide with each other): a junction lane may be
entered only with a reservation. The first vehicle of a queue requests its next junction
lane when within ``max(20, v^2 / 4 + 10)`` m of it (30 m for roundabout circulating lanes).
Requests are granted in order of lane priority (circulating first), then waiting time, when
no *conflicting* lane (centre lines closer than 3.4 m) is held by an NPC or claimed by the
ego and there is room on the lane after the junction for everyone heading there. A
reservation is released once the vehicle's rear has left the junction lane.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from clients.sim.network import RoadNetwork

__all__ = ["EGO_ID", "PATH_LANES", "EgoInput", "IDMParams", "Traffic"]

PATH_LANES = 4
"""Lanes of look-ahead kept per NPC."""
EGO_ID = -1
"""Holder id of the ego in the reservation table."""
_KEY = 10_000.0  # lane stride in the sorted (lane, s) keys; lanes are shorter than this


@dataclass(frozen=True)
class EgoInput:
    """What the traffic needs to know about the ego in one step.

    Attributes:
        objects: ``(lane, s, speed along the lane, length)`` for every lane whose centre line passes
            within 2.1 m of the ego's centre (NPCs on those lanes treat the ego as an obstacle).
        window: route junction lanes the ego is approaching or in (grants outside it lapse).
        rear_on: arc length of the ego's rear on each ``window`` lane [m] (negative before it).
        request: the next route junction lane the ego asks for (-1: none), ``exit_lane`` the lane after it.
        stationary_s: how long the ego has been standing still [s].
        length_m: ego body length [m].
    """

    objects: list[tuple[int, float, float, float]]
    window: set[int]
    rear_on: dict[int, float] = field(default_factory=dict)
    request: int = -1
    exit_lane: int = -1
    stationary_s: float = 0.0
    length_m: float = 4.6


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

    def __init__(self, network: RoadNetwork, n: int, rng: np.random.Generator, keep_clear: np.ndarray, params: IDMParams | None = None):
        self.net = network
        self.p = params or IDMParams()
        self.rng = rng
        self._spawn(n, np.atleast_2d(keep_clear))
        n = self.n
        self.length = rng.uniform(3.9, 4.9, n)
        self.width = rng.uniform(1.7, 1.95, n)
        self.height = rng.uniform(1.4, 1.8, n)
        palette = np.array([[200, 30, 30], [30, 60, 180], [230, 230, 230], [40, 40, 40], [150, 150, 160],
                            [20, 120, 60], [220, 180, 30], [120, 60, 20], [90, 20, 110], [240, 120, 30]])
        self.color = palette[rng.integers(0, len(palette), n)].astype(np.uint8)
        self.speed_factor = rng.uniform(0.8, 1.0, n)  # fraction of the speed limit each driver keeps
        self.v = rng.uniform(0.0, 0.6, n) * self.net.polys.attribute("v_safe", self.lane, self.s)
        self.prev = np.full(n, -1, dtype=np.int64)
        self.path = np.empty((n, PATH_LANES), dtype=np.int64)
        self.path[:, 0] = self.lane
        for k in range(1, PATH_LANES):
            self.path[:, k] = [self._choose(int(j)) for j in self.path[:, k - 1]]
        self.hold = np.full((n, 3), -1, dtype=np.int64)  # junction lanes each NPC holds (-1: none)
        self.hold_exit = np.full((n, 3), -1, dtype=np.int64)  # the lane after each held one
        self.wait_since: dict[int, tuple[int, int]] = {}  # requester -> (requested lane, first step)
        self.ego_grants: dict[int, int] = {}  # lane -> step of the grant
        self.ego_holds: set[int] = set()
        self.last_gaps = (np.zeros(n), np.zeros(n), np.zeros(n))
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
        ok = (idx < len(keys)) & (np.floor(keys[idx_c] / _KEY + 1e-9) == lanes_q) if len(keys) else np.zeros(idx.shape, bool)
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
        junction_gap = self._reservations(D, lead_dist - lead_len / 2.0, half, ego)
        self.last_gaps = (lead_gap, stop_gap, junction_gap)  # for diagnostics
        stop_gap = np.minimum(stop_gap, junction_gap)
        # Free-road speed: own limit, then the limits of the lanes ahead.
        v0 = self.speed_factor * net.polys.attribute("v_safe", self.lane, self.s)
        ahead = np.sqrt(net.entry_v_safe[self.path[:, 1:]] ** 2 + 2 * p.b * np.maximum(D[:, 1:] - half[:, None], 0.0))
        v0 = np.maximum(np.minimum(v0, ahead.min(axis=1)), 0.5)
        v = self.v
        sqrt_ab = 2.0 * math.sqrt(p.a_max * p.b)
        free = 1.0 - (v / v0) ** 4
        s_lead = p.s0 + np.maximum(0.0, v * p.T + v * (v - lead_v) / sqrt_ab)
        s_stop = p.s0_stop + np.maximum(0.0, v * 0.8 + v * v / sqrt_ab)
        inter = np.maximum((s_lead / np.maximum(lead_gap, 0.05)) ** 2, (s_stop / np.maximum(stop_gap, 0.05)) ** 2)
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

    def _reservations(self, D: np.ndarray, lead_rear: np.ndarray, half: np.ndarray, ego: EgoInput) -> np.ndarray:
        """Update the reservation table; return each NPC's gap to its next unreserved junction lane."""
        net, n = self.net, self.n
        hold = self.hold
        # Release what the vehicle has left (rear out of the lane); hold a junction lane it is on.
        keep = (hold == self.lane[:, None]) | ((hold == self.prev[:, None]) & (self.s < half + 1.0)[:, None])
        keep |= (hold[:, :, None] == self.path[:, None, 1:]).any(axis=2)
        hold[~keep] = -1
        self.hold_exit[~keep] = -1
        cur_j = net.is_junction[self.lane] & ~(hold == self.lane[:, None]).any(axis=1)
        for i in np.flatnonzero(cur_j):
            self._add_hold(i, int(self.lane[i]), int(self.path[i, 1]))
        rows_h, cols_h = np.nonzero(hold >= 0)
        holders: dict[int, list[int]] = {}
        for i, c in zip(rows_h.tolist(), cols_h.tolist(), strict=True):
            holders.setdefault(int(hold[i, c]), []).append(i)
        self._ego_reservation(ego)
        # First unreserved junction lane ahead of each NPC.
        need = net.is_junction[self.path] & ~(self.path[:, :, None] == hold[:, None, :]).any(axis=2)
        need[:, 0] = False
        has = need.any(axis=1)
        k_need = np.argmax(need, axis=1)
        rows = np.arange(n)
        d_need = np.where(has, D[rows, k_need], np.inf)
        gap = d_need - half - 0.5
        # Requests from the front vehicle of each queue, granted in order of priority then waiting time.
        lane_need = self.path[rows, k_need]
        prio = net.priority[lane_need]
        req_dist = np.maximum(15.0, self.v**2 / 3.0 + 10.0)
        req_dist = np.where(prio > 0, np.maximum(req_dist, 25.0), req_dist)
        want = np.flatnonzero(has & (gap < req_dist) & (lead_rear > d_need - 0.5))
        requests = [(-int(prio[i]), self._wait(int(i), int(lane_need[i])), int(i)) for i in want]
        if ego.request >= 0 and ego.request not in self.ego_holds:
            requests.append((-int(net.priority[ego.request]), self._wait(EGO_ID, ego.request), EGO_ID))
        blocked: set[int] = set()
        for _, _, i in sorted(requests):
            if i == EGO_ID:
                lane, exit_lane, length = ego.request, ego.exit_lane, ego.length_m
            else:
                k = int(k_need[i])
                lane = int(lane_need[i])
                exit_lane = int(self.path[i, k + 1]) if k + 1 < PATH_LANES else -1
                length = float(self.length[i])
            conf = net.conflict_ids[lane]
            if any(c in blocked or self._still_conflicting(c, lane, holders, ego) for c in conf.tolist()):
                blocked.add(lane)
                continue
            if not self._room(i, exit_lane, length):
                continue
            self.wait_since.pop(i, None)
            holders.setdefault(lane, []).append(i)
            if i == EGO_ID:
                self.ego_grants[lane] = self.step_count
                self.ego_holds.add(lane)
            else:
                self._add_hold(i, lane, exit_lane)
                gap[i] = np.inf
        return gap

    def _still_conflicting(self, other: int, lane: int, holders: dict[int, list[int]], ego: EgoInput) -> bool:
        """Whether a holder of junction lane ``other`` has not yet left the part of ``other`` that
        conflicts with ``lane`` (its rear before ``conflict_until`` + 1 m)."""
        until = self.net.lanes[other].conflict_until[lane] + 1.0
        for h in holders.get(other, ()):
            if h == EGO_ID:
                continue
            if self.lane[h] == other:
                rear = self.s[h] - self.length[h] / 2.0
            elif self.prev[h] == other:
                rear = self.net.length[other] + self.s[h] - self.length[h] / 2.0
            else:
                return True  # not there yet
            if rear < until:
                return True
        if other in self.ego_holds:
            return ego.rear_on.get(other, -np.inf) < until
        return False

    def _ego_reservation(self, ego: EgoInput) -> None:
        """The ego holds the junction lanes it physically overlaps and the grants it has not yet used up.
        A grant lapses when the lane leaves the ego's route window, or when the ego has not entered it
        3 s after the grant and has been standing still for 1 s."""
        phys = {lane for lane, *_ in ego.objects if self.net.is_junction[lane]}
        for lane in list(self.ego_grants):
            idle = ego.stationary_s > 1.0 and self.step_count - self.ego_grants[lane] > 60 and lane not in phys
            if lane not in ego.window or idle:
                del self.ego_grants[lane]
        self.ego_holds = set(self.ego_grants) | phys

    def _add_hold(self, i: int, lane: int, exit_lane: int) -> None:
        free = np.flatnonzero(self.hold[i] < 0)
        if len(free) == 0:  # path lanes are few; drop the oldest
            self.hold[i, :-1] = self.hold[i, 1:]
            self.hold_exit[i, :-1] = self.hold_exit[i, 1:]
            free = [self.hold.shape[1] - 1]
        self.hold[i, free[0]] = lane
        self.hold_exit[i, free[0]] = exit_lane

    def _wait(self, i: int, lane: int) -> int:
        rec = self.wait_since.get(i)
        if rec is None or rec[0] != lane:
            self.wait_since[i] = (lane, self.step_count)
            return self.step_count
        return rec[1]

    def _room(self, i: int, exit_lane: int, length: float) -> bool:
        """Room on the lane after the junction: the rear of the last vehicle on it, minus the space the
        other holders heading there will take, must leave ``length + 2.5`` m."""
        if exit_lane < 0 or self.net.is_junction[exit_lane]:
            return True
        on_exit = self.lane == exit_lane
        rear = float(np.min(self.s[on_exit] - self.length[on_exit] / 2.0)) if on_exit.any() else np.inf
        heading = (self.hold_exit == exit_lane).any(axis=1) & (self.lane != exit_lane)
        if i >= 0:
            heading[i] = False
        demand = float(np.sum(self.length[heading] + 2.5))
        return rear - demand >= length + 2.5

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
    def holders_of(self, lanes: np.ndarray | list[int]) -> np.ndarray:
        """NPC ids holding a reservation of any of ``lanes``."""
        return np.flatnonzero(np.isin(self.hold, np.asarray(list(lanes), dtype=np.int64)).any(axis=1))
