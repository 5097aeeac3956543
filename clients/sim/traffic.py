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
from dataclasses import dataclass

import numpy as np

from clients.sim.network import RoadNetwork

__all__ = ["EGO_ID", "PATH_LANES", "IDMParams", "Traffic"]

PATH_LANES = 4
"""Lanes of look-ahead kept per NPC."""
EGO_ID = -1
"""Holder id of the ego in the reservation table."""
_KEY = 10_000.0  # lane stride in the sorted (lane, s) keys; lanes are shorter than this


@dataclass(frozen=True)
class IDMParams:
    """IDM parameters: max acceleration ``a_max`` [m/s^2], comfortable deceleration ``b`` [m/s^2],
    time headway ``T`` [s], standstill gap ``s0`` [m] (``s0_stop`` to stop points), and the
    hard deceleration limit [m/s^2]."""

    a_max: float = 1.6
    b: float = 2.5
    T: float = 1.3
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
        self.holders: dict[int, set[int]] = {}  # junction lane -> NPC ids holding it (ego claims kept apart)
        self.holds: list[dict[int, int]] = [{} for _ in range(n)]  # per NPC: held lane -> exit lane
        self.wait_since: dict[int, tuple[int, int]] = {}  # NPC -> (requested lane, step)
        self.ego_claims: set[int] = set()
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
    def step(self, dt_s: float, ego_objects: list[tuple[int, float, float, float]], ego_claims: set[int],
             stop_points: tuple[np.ndarray, np.ndarray]) -> None:
        """Advance all NPCs by ``dt_s``.

        Args:
            ego_objects: ``(lane, s, speed along the lane, length)`` for every lane the ego body overlaps.
            ego_claims: junction lanes the ego is about to enter or is in.
            stop_points: ``(lanes, s)`` of active stop points (occupied crosswalks), front bumper stops there.
        """
        if self.n == 0:
            return
        p, net, n = self.p, self.net, self.n
        self.step_count += 1
        self.ego_claims = ego_claims
        D = self.path_offsets()
        half = self.length / 2.0
        # Objects: NPC centres, rear proxies of NPCs that just changed lane, the ego.
        rear = (self.prev >= 0) & (self.s < half)
        o_lane = np.concatenate([self.lane, self.prev[rear], [e[0] for e in ego_objects]]).astype(np.int64)
        o_s = np.concatenate([self.s, net.length[self.prev[rear]] + self.s[rear], [e[1] for e in ego_objects]])
        o_v = np.concatenate([self.v, self.v[rear], [max(e[2], 0.0) for e in ego_objects]])
        o_len = np.concatenate([self.length, self.length[rear], [e[3] for e in ego_objects]])
        o_key = o_lane * _KEY + o_s
        order = np.argsort(o_key)
        o_key, o_s, o_v, o_len = o_key[order], o_s[order], o_v[order], o_len[order]
        # Nearest object ahead on each path lane.
        s_thr = np.full((n, PATH_LANES), -50.0)
        s_thr[:, 0] = self.s + 1e-3
        hit = self._first_ahead(o_key, self.path, s_thr)
        dist = np.where(hit >= 0, D + o_s[hit], np.inf)
        k_lead = np.argmin(dist, axis=1)
        rows = np.arange(n)
        j = hit[rows, k_lead]
        lead_dist = dist[rows, k_lead]
        lead_gap = lead_dist - half - np.where(j >= 0, o_len[j] / 2.0, 0.0)
        lead_v = np.where(j >= 0, o_v[j], 0.0)
        # Stop points: occupied crosswalks.
        stop_gap = np.full(n, np.inf)
        sl, ss = stop_points
        if len(sl):
            s_key = np.sort(np.asarray(sl) * _KEY + np.asarray(ss))
            s_s = s_key - np.floor(s_key / _KEY + 1e-9) * _KEY
            thr = np.full((n, PATH_LANES), -50.0)
            thr[:, 0] = self.s + half - 0.3
            sh = self._first_ahead(s_key, self.path, thr)
            sd = np.where(sh >= 0, D + s_s[sh], np.inf)
            stop_gap = np.min(sd, axis=1) - half
        # Junction reservations.
        lead_rear = lead_dist - np.where(j >= 0, o_len[j] / 2.0, 0.0)
        stop_gap = np.minimum(stop_gap, self._reservations(D, lead_rear, half))
        # Free-road speed.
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
        limit = np.maximum(np.minimum(lead_gap - 0.3, np.where(np.isfinite(stop_gap), stop_gap, np.inf)), 0.0)
        clamp = ds > limit
        ds = np.where(clamp, limit, ds)
        v_new = np.where(clamp, np.minimum(v_new, ds / dt_s), v_new)
        self.v = v_new
        self.s = self.s + ds
        self._advance_lanes()
        self._update_pose()

    def _reservations(self, D: np.ndarray, lead_rear: np.ndarray, half: np.ndarray) -> np.ndarray:
        """Update the reservation table; return each NPC's gap to its next unreserved junction lane."""
        net, n = self.net, self.n
        # Release reservations the vehicle has left; force-hold a junction lane it is on.
        active = np.flatnonzero(net.is_junction[self.lane] | np.array([bool(h) for h in self.holds]))
        for i in active:
            held = self.holds[i]
            if held:
                for lane in list(held):
                    on = lane == self.lane[i] or (lane == self.prev[i] and self.s[i] < half[i] + 1.0) or lane in self.path[i, 1:]
                    if not on:
                        del held[lane]
                        self.holders.get(lane, set()).discard(i)
            cur = int(self.lane[i])
            if net.is_junction[cur] and cur not in held:
                held[cur] = int(self.path[i, 1])
                self.holders.setdefault(cur, set()).add(i)
        jf = net.is_junction[self.path].copy()
        jf[:, 0] = False
        held_mask = np.zeros_like(jf)
        for i in active:
            if self.holds[i]:
                held_mask[i] = np.isin(self.path[i], list(self.holds[i]))
        need = jf & ~held_mask
        has = need.any(axis=1)
        k_need = np.argmax(need, axis=1)
        rows = np.arange(n)
        d_need = np.where(has, D[rows, k_need], np.inf)
        gap = d_need - half - 0.5
        # Requests from the front vehicle of each queue.
        req_dist = np.maximum(20.0, self.v**2 / 4.0 + 10.0)
        prio = net.priority[self.path[rows, k_need]]
        req_dist = np.where(prio > 0, np.maximum(req_dist, 30.0), req_dist)
        want = np.flatnonzero(has & (gap < req_dist) & (lead_rear > d_need - 0.5))
        if len(want):
            order = sorted(want, key=lambda i: (-prio[i], self._wait(i, int(self.path[i, k_need[i]])), i))
            for i in order:
                k = int(k_need[i])
                lane = int(self.path[i, k])
                exit_lane = int(self.path[i, k + 1]) if k + 1 < self.path.shape[1] else -1
                if self._grantable(i, lane, exit_lane):
                    self.holds[i][lane] = exit_lane
                    self.holders.setdefault(lane, set()).add(i)
                    self.wait_since.pop(i, None)
                    gap[i] = np.inf
        # Vehicles that already hold their next junction lane see no stop there.
        return gap

    def _wait(self, i: int, lane: int) -> int:
        rec = self.wait_since.get(i)
        if rec is None or rec[0] != lane:
            self.wait_since[i] = (lane, self.step_count)
            return self.step_count
        return rec[1]

    def _grantable(self, i: int, lane: int, exit_lane: int) -> bool:
        net = self.net
        for c in net.lanes[lane].conflicts:
            if c in self.ego_claims:
                return False
            hs = self.holders.get(c)
            if hs and (len(hs) > 1 or i not in hs):
                return False
        if exit_lane < 0 or net.is_junction[exit_lane]:
            return True
        # Room after the junction: rear of the last vehicle already on the exit lane, minus what
        # the other reservation holders heading there will occupy.
        on_exit = self.lane == exit_lane
        rear = float(np.min(self.s[on_exit] - self.length[on_exit] / 2.0)) if on_exit.any() else np.inf
        demand = 0.0
        for h, hold in enumerate(self.holds):
            if h != i and exit_lane in hold.values() and self.lane[h] != exit_lane:
                demand += self.length[h] + 2.5
        return rear - demand >= self.length[i] + 2.5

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
    def conflicting_holders(self, lane: int) -> list[int]:
        """NPC ids holding a reservation of a junction lane that conflicts with ``lane``."""
        out: list[int] = []
        for c in self.net.lanes[lane].conflicts:
            out.extend(self.holders.get(c, ()))
        return out
