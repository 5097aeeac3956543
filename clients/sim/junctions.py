"""Junction management: arrival-order tickets and conflict-zone yielding.

Every pair of conflicting junction lanes ``(A, B)`` (centre lines closer than 3.4 m) has a
*conflict zone*: the arc-length interval ``[a_in, a_out]`` of ``A`` within 3.4 m of ``B``
(and ``[b_in, b_out]`` on ``B``). A vehicle must hold a *ticket* for a junction lane before
entering it; tickets are issued in arrival order (a global counter) to the front vehicle of
each approach when it is within ``max(15, v^2 / 3 + 10)`` m of the lane (25 m for roundabout
circulating lanes, so circulating traffic is registered first and entering traffic yields),
and only when the lane after the junction has room for it and for every other ticket
holder heading there.

Rule: a vehicle with ticket ``t`` on ``A`` stops (front bumper) 0.5 m before ``a_in`` while
a vehicle with an earlier ticket on a conflicting ``B`` has not yet cleared that zone (its rear
before ``b_out + 1`` m). Because every vehicle only ever waits for earlier tickets, the
waiting relation has no cycles (no deadlock) and two vehicles are never inside the same
conflict zone at once (no collision). Overtaking: a waiting vehicle may go first when *all*
its blockers are NPCs still approaching that cannot reach their zones until 1.5 s after it has
cleared them and can stop comfortably before them; the order of those pairs is then swapped
(the overtaker never waits again, so no cycle can form). A vehicle already on a junction lane without a ticket
(the ego barging in) is given the earliest ticket, so everyone else yields to it. Tickets
are dropped once the vehicle's rear has left the lane; the ego's also lapse when the lane
leaves its route window, or after 3 s unused while it stands still.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from clients.sim.network import RoadNetwork

if TYPE_CHECKING:
    from clients.sim.traffic import Traffic

__all__ = ["EGO_ID", "EgoInput", "JunctionManager"]

EGO_ID = -1
"""Id of the ego in the ticket tables."""
_SLOTS = 3
_FORCED = -1


@dataclass(frozen=True)
class EgoInput:
    """What the traffic needs to know about the ego in one step.

    Attributes:
        objects: ``(lane, s, speed along the lane, length)`` for every lane whose centre line passes
            within 2.1 m of the ego's centre (NPCs on those lanes treat the ego as an obstacle).
        window: route junction lanes the ego is approaching or in (its tickets outside it lapse).
        rear_on: arc length of the ego's rear on each ``window`` lane [m] (negative before it).
        request: the next route junction lane the ego asks a ticket for (-1: none),
            ``exit_lane`` the lane after it, ``request_dist_m`` its front's distance to that lane.
        stationary_s: how long the ego has been standing still [s].
        length_m: ego body length [m]; speed_mps its speed.
    """

    objects: list[tuple[int, float, float, float]]
    window: set[int] = field(default_factory=set)
    rear_on: dict[int, float] = field(default_factory=dict)
    request: int = -1
    exit_lane: int = -1
    request_dist_m: float = 0.0
    stationary_s: float = 0.0
    length_m: float = 4.6
    speed_mps: float = 0.0


def _time_to_cover(d: float, v: float, a: float, v_max: float) -> float:
    """Time [s] to travel ``d`` m from speed ``v`` accelerating at ``a`` up to ``v_max``."""
    if d <= 0.0:
        return 0.0
    v = min(max(v, 0.0), v_max)
    d_acc = (v_max * v_max - v * v) / (2.0 * a)
    if d <= d_acc:
        return (-v + np.sqrt(v * v + 2.0 * a * d)) / a
    return (v_max - v) / a + (d - d_acc) / v_max


class JunctionManager:
    """Tickets of the NPCs (``(N, 3)`` slots) and of the ego, and the yielding they imply."""

    def __init__(self, network: RoadNetwork, n: int):
        self.net = network
        # zones[A] = [(B, a_in, b_out)] for every lane B conflicting with A.
        self.zones: list[list[tuple[int, float, float]]] = [
            [(b, ln.conflict_span[b][0], network.lanes[b].conflict_span[ln.id][1]) for b in sorted(ln.conflicts)]
            for ln in network.lanes
        ]
        self.lane = np.full((n, _SLOTS), -1, dtype=np.int64)
        self.ticket = np.full((n, _SLOTS), -1, dtype=np.int64)
        self.exit = np.full((n, _SLOTS), -1, dtype=np.int64)
        self.ego: dict[int, tuple[int, int]] = {}  # lane -> (ticket, step issued)
        self.ego_stop: dict[int, float] = {}  # lane -> arc length where the ego must stop yielding
        self._rear: dict[tuple[int, int], float] = {}  # (vehicle, lane) -> rear arc length on the lane
        self._front: dict[tuple[int, int], float] = {}  # (vehicle, lane) -> front distance to the lane start
        self.precede: set[tuple[int, int, int, int]] = set()  # (first, second, lane of first, lane of second)
        self.counter = 0
        self.step = 0

    # ------------------------------------------------------------- tables
    def registrants(self) -> dict[int, list[tuple[int, int]]]:
        """lane -> [(ticket, vehicle id)] (ego id -1)."""
        regs: dict[int, list[tuple[int, int]]] = {}
        rows, cols = np.nonzero(self.lane >= 0)
        for i, c in zip(rows.tolist(), cols.tolist(), strict=True):
            regs.setdefault(int(self.lane[i, c]), []).append((int(self.ticket[i, c]), i))
        for lane, (t, _) in self.ego.items():
            regs.setdefault(lane, []).append((t, EGO_ID))
        return regs

    def holds(self, i: int, lane: int) -> bool:
        """Whether NPC ``i`` (or the ego, ``EGO_ID``) has a ticket for ``lane``."""
        if i == EGO_ID:
            return lane in self.ego
        return bool(np.any(self.lane[i] == lane))

    def _add(self, i: int, lane: int, ticket: int, exit_lane: int) -> None:
        free = np.flatnonzero(self.lane[i] < 0)
        k = int(free[0]) if len(free) else int(np.argmin(self.ticket[i]))
        self.lane[i, k], self.ticket[i, k], self.exit[i, k] = lane, ticket, exit_lane

    # --------------------------------------------------------------- step
    def update(self, tr: Traffic, D: np.ndarray, lead_rear: np.ndarray, ego: EgoInput) -> np.ndarray:
        """Update tickets for one step; return each NPC's gap [m] (front bumper) to where it must stop."""
        self.step += 1
        net, n = self.net, tr.n
        half = tr.length / 2.0
        # Drop tickets of lanes the vehicle has left; give one to a vehicle on a junction lane without.
        keep = (self.lane == tr.lane[:, None]) | ((self.lane == tr.prev[:, None]) & (tr.s < half + 1.0)[:, None])
        keep |= (self.lane[:, :, None] == tr.path[:, None, 1:]).any(axis=2)
        keep &= self.lane >= 0
        self.lane[~keep] = -1
        self.exit[~keep] = -1
        for i in np.flatnonzero(net.is_junction[tr.lane] & ~(self.lane == tr.lane[:, None]).any(axis=1)):
            self._add(int(i), int(tr.lane[i]), _FORCED, int(tr.path[i, 1]))
        self._update_ego(ego)
        # First junction lane ahead without a ticket.
        has_ticket = (tr.path[:, :, None] == self.lane[:, None, :]).any(axis=2)
        need = net.is_junction[tr.path] & ~has_ticket
        need[:, 0] = False
        has = need.any(axis=1)
        k_need = np.argmax(need, axis=1)
        rows = np.arange(n)
        d_need = np.where(has, D[rows, k_need], np.inf)
        gap = d_need - half - 0.5
        lane_need = tr.path[rows, k_need]
        prio = net.priority[lane_need]
        reach = np.maximum(15.0, tr.v**2 / 3.0 + 10.0)
        reach = np.where(prio > 0, np.maximum(reach, 25.0), reach)
        want = has & (gap < reach) & (lead_rear > d_need - 0.5)
        requests = [(-int(prio[i]), float(gap[i]), int(i)) for i in np.flatnonzero(want)]
        if ego.request >= 0 and ego.request not in self.ego:
            requests.append((-int(net.priority[ego.request]), ego.request_dist_m, EGO_ID))
        for _, _, i in sorted(requests):
            if i == EGO_ID:
                lane, exit_lane, length = ego.request, ego.exit_lane, ego.length_m
            else:
                k = int(k_need[i])
                lane = int(lane_need[i])
                exit_lane = int(tr.path[i, k + 1]) if k + 1 < tr.path.shape[1] else -1
                length = float(tr.length[i])
            if not self._room(tr, i, exit_lane, length):
                continue
            self.counter += 1
            if i == EGO_ID:
                self.ego[lane] = (self.counter, self.step)
            else:
                self._add(i, lane, self.counter, exit_lane)
                gap[i] = np.inf
        # Yield to earlier tickets inside conflict zones (or overtake far-away ones).
        regs = self.registrants()
        self.precede = {p for p in self.precede if self._has(regs, p[0], p[2]) and self._has(regs, p[1], p[3])}
        rows_t, cols_t = np.nonzero(self.lane >= 0)
        t_lane = self.lane[rows_t, cols_t]
        match = tr.path[rows_t] == t_lane[:, None]
        on_path = match.any(axis=1)
        k = np.argmax(match, axis=1)
        front = D[rows_t, k] - half[rows_t]  # front bumper's distance to the lane start (< 0 once on it)
        leaving = tr.prev[rows_t] == t_lane
        rear = np.where(on_path, -(front + tr.length[rows_t]),
                        np.where(leaving, net.length[t_lane] + tr.s[rows_t] - half[rows_t], -np.inf))
        self._rear = {(i, ln): r for i, ln, r in zip(rows_t.tolist(), t_lane.tolist(), rear.tolist(), strict=True)}
        self._front = {}
        plans: dict[int, list[tuple[int, int, float]]] = {}  # id -> [(lane, ticket, front distance to its start)]
        usable = on_path & ~(has[rows_t] & (k > k_need[rows_t]))  # not beyond an unticketed junction lane
        for i, ln, c, f, ok in zip(rows_t.tolist(), t_lane.tolist(), cols_t.tolist(), front.tolist(), usable.tolist(), strict=True):
            if ok:
                self._front[(i, ln)] = f
                plans.setdefault(i, []).append((ln, int(self.ticket[i, c]), f))
        for lane, (tk, _) in self.ego.items():
            r = ego.rear_on[lane] if lane in ego.rear_on else self._ego_phys_rear(lane, ego)
            self._rear[(EGO_ID, lane)] = r
            self._front[(EGO_ID, lane)] = -(r + ego.length_m)
            plans.setdefault(EGO_ID, []).append((lane, tk, -(r + ego.length_m)))
        self.ego_stop = {}
        for vid, lanes in plans.items():
            blockers = self._blockers(vid, lanes, regs)
            if not blockers:
                continue
            if (self.step + vid) % 4 == 0 and self._can_overtake(vid, blockers, tr, ego):
                for b in blockers:
                    self.precede.add((vid, b[1], b[2], b[3]))
                continue
            first = min(blockers)
            if vid == EGO_ID:
                self.ego_stop[first[2]] = first[4]
            elif first[0] > 0.0:
                gap[vid] = min(gap[vid], max(first[0] - 0.5, 0.0))
        return gap

    # --------------------------------------------------------- yielding
    @staticmethod
    def _has(regs: dict, vid: int, lane: int) -> bool:
        return any(j == vid for _, j in regs.get(lane, ()))

    def _first(self, j: int, tj: int, lane_j: int, i: int, ti: int, lane_i: int) -> bool:
        """Whether ``j`` (ticket ``tj`` on ``lane_j``) passes the shared zone before ``i``."""
        if (i, j, lane_i, lane_j) in self.precede:
            return False
        if (j, i, lane_j, lane_i) in self.precede:
            return True
        return (tj, j) < (ti, i)

    def _blockers(self, vid: int, lanes: list, regs: dict) -> list[tuple]:
        """``(front distance to the zone, other vehicle, lane, other lane, a_in)`` for every conflict zone
        ahead of ``vid`` that a vehicle passing first has not cleared yet."""
        out = []
        rear = self._rear
        swapped = bool(self.precede)
        for lane, tk, dist in lanes:
            me = (tk, vid)
            for other, a_in, b_out in self.zones[lane]:
                for t2, j in regs.get(other, ()):
                    if j == vid or rear.get((j, other), -np.inf) >= b_out + 1.0:
                        continue
                    first = self._first(j, t2, other, vid, tk, lane) if swapped else (t2, j) < me
                    if first:
                        out.append((dist + a_in, j, lane, other, a_in))
        return out

    def _can_overtake(self, vid: int, blockers: list, tr: Traffic, ego: EgoInput) -> bool:
        """``vid`` may go first if every blocker is an NPC still approaching that cannot reach its zone
        until 1.5 s after ``vid`` has cleared all of them (optimistic 2.5 m/s^2 for the blocker,
        cautious 1 m/s^2 for ``vid``) and can stop comfortably (3 m/s^2) before it."""
        v_me = ego.speed_mps if vid == EGO_ID else float(tr.v[vid])
        length = ego.length_m if vid == EGO_ID else float(tr.length[vid])
        t_clear = 0.0
        for dist, _j, lane, other, _a in blockers:
            a_out = self.net.lanes[lane].conflict_span[other][1]
            d_clear = dist - self.net.lanes[lane].conflict_span[other][0] + a_out + 1.0 + length
            t_clear = max(t_clear, _time_to_cover(d_clear, v_me, 1.0, 8.0))
        for _dist, j, lane, other, _a in blockers:
            if j == EGO_ID:
                return False
            d_j = self._front.get((j, other), -np.inf) + self.net.lanes[other].conflict_span[lane][0]
            v_j = float(tr.v[j])
            if not d_j > 0.0 or d_j - v_j * v_j / 6.0 < 2.0:
                return False
            if _time_to_cover(d_j, v_j, 2.5, 12.0) < t_clear + 1.5:
                return False
        return True

    def _update_ego(self, ego: EgoInput) -> None:
        phys = {lane for lane, *_ in ego.objects if self.net.is_junction[lane]}
        for lane in list(self.ego):
            _, issued = self.ego[lane]
            idle = ego.stationary_s > 1.0 and self.step - issued > 60 and lane not in phys
            if (lane not in ego.window and lane not in phys) or idle:
                del self.ego[lane]
        if not (phys & set(self.ego)):  # on junction lanes without any ticket: barging in
            for lane in phys:
                self.ego[lane] = (_FORCED - 1, self.step)

    @staticmethod
    def _ego_phys_rear(lane: int, ego: EgoInput) -> float:
        for ln, s, _v, length in ego.objects:
            if ln == lane:
                return s - length / 2.0
        return -np.inf

    def _room(self, tr: Traffic, i: int, exit_lane: int, length: float) -> bool:
        """Room after the junction: the rear of the last vehicle on the exit lane, minus the space the
        other ticket holders heading there will take, must leave ``length + 2.5`` m."""
        if exit_lane < 0 or self.net.is_junction[exit_lane]:
            return True
        on_exit = tr.lane == exit_lane
        rear = float(np.min(tr.s[on_exit] - tr.length[on_exit] / 2.0)) if on_exit.any() else np.inf
        heading = (self.exit == exit_lane).any(axis=1) & (tr.lane != exit_lane)
        if i >= 0:
            heading[i] = False
        demand = float(np.sum(tr.length[heading] + 2.5))
        return rear - demand >= length + 2.5
