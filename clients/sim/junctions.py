"""Junction management: arrival-order tickets and conflict-zone yielding.

Every pair of conflicting junction lanes ``(A, B)`` (centre lines closer than
:data:`~clients.sim.network.CONFLICT_DISTANCE_M` = 3 m, which with NPC widths below 1.95 m
keeps bodies apart) has a *conflict zone*: the arc-length interval ``[a_in, a_out]`` of ``A``
within that distance of ``B`` (and ``[b_in, b_out]`` on ``B``). A vehicle must hold a *ticket* for a junction lane before
entering it; tickets are issued in arrival order (a global counter) to the front vehicle of
each approach when it is within ``max(15, v^2 / 3 + 10)`` m of the lane (25 m for roundabout
circulating lanes, so circulating traffic is registered first and entering traffic yields),
and only when the lane after the junction has room for it and for every other ticket
holder heading there.

Rule: a vehicle with ticket ``t`` on ``A`` stops (front bumper) 0.5 m before ``a_in`` while
a vehicle with an earlier ticket on a conflicting ``B`` has not yet cleared that zone (its rear
before ``b_out + 1`` m); when that vehicle is the ego, the NPC stops
:data:`EGO_YIELD_MARGIN_M` (2 m) earlier. The 3 m zone keeps the bodies of two centre-line
followers apart; the ego is not one. It drives up to a lane's half width off the centre line, and
in a junction turn its front corner sweeps ~0.7 m outside its rear axle's path. An NPC stopped
3.5 m from the centre line of the ego's lane can then stand a few centimetres from the ego's
swept body: the ego's planner rightly sees no room, the NPC waits for the ego, and both wait
until the step limit (the junction deadlock of models/README.md, sixteenth round).

Because every vehicle only ever waits for earlier tickets, the waiting for zones has no cycles,
and two vehicles are never inside the same conflict zone at once (no collision). Following the
vehicle ahead adds waits this argument does not cover. One such cycle is removed: a vehicle never
waits for an earlier ticket holder that queues behind it (follows it through up to
:data:`_CHAIN` lead links, ``VehicleArrays.lead_id``), which cannot reach its zone before the
waiter moves: the pair's order is swapped as for an overtake, so the one behind then waits for
the zone (it no longer follows the waiter once their lanes part). Before 2026-12-25 this
happened where two lanes diverge: the ego, or an NPC that merged in front of it, waited at the
split for the car behind, and the expert timed out in roundabouts r03 s117 and s118
(models/README.md, seventeenth round). Other NPC gridlocks round a full roundabout ring can
still happen (sixteenth round). Overtaking: a waiting vehicle may go first when *all*
its blockers are NPCs still approaching that cannot reach their zones until 1.5 s after it has
cleared them and can stop comfortably before them; the order of those pairs is then swapped
(the overtaker never waits again, so no cycle can form). A vehicle found on a junction lane
without a ticket (the ego barging in) gets the earliest ticket, so everyone else yields to it. Tickets
are dropped once the vehicle's rear has left the lane; the ego's also lapse when the lane
leaves its route window, or after 3 s unused while it stands still.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from clients.sim.network import RoadNetwork

__all__ = ["EGO_ID", "NO_LEAD", "EgoInput", "JunctionManager", "VehicleArrays"]


class VehicleArrays(Protocol):
    """What the junction rules read of the NPC vehicles (:class:`clients.sim.traffic.Traffic`
    has these): one entry per vehicle, ``n`` of them.

    Attributes:
        n: number of vehicles.
        lane: ``(n,)`` lane index each is on; ``prev`` the lane before it (-1: none).
        path: ``(n, P)`` lane indices ahead, ``path[:, 0] == lane``.
        s: ``(n,)`` arc length of the body centre along ``lane`` [m].
        v: ``(n,)`` speed [m/s].
        length: ``(n,)`` body length [m].
        lead_id: ``(n,)`` whom each follows this step (an NPC id, :data:`EGO_ID`, or
            :data:`NO_LEAD`); ``lead_gap_m`` the gap to it [m].
    """

    n: int
    lane: np.ndarray
    prev: np.ndarray
    path: np.ndarray
    s: np.ndarray
    v: np.ndarray
    length: np.ndarray
    lead_id: np.ndarray
    lead_gap_m: np.ndarray


EGO_ID = -1
"""Id of the ego in the ticket tables."""
NO_LEAD = -2
"""``lead_id`` of an NPC that follows nothing."""
EGO_YIELD_MARGIN_M = 2.0
"""Extra distance [m] an NPC keeps before a conflict zone when it yields to the ego (module
docstring): the zone is drawn for centre-line followers, and the ego is not one."""
_SLOTS = 3
_FORCED = -1
_CHAIN = 8
"""How many lead links :meth:`JunctionManager._queues_behind` follows to find that a blocker
queues behind the vehicle it would hold up ..."""
_QUEUE_REACH_M = 30.0
"""... within this many metres of queue (gaps plus body lengths); a longer chain of leads can run
round a block and back to the waiter from the front."""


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


@dataclass(frozen=True)
class _TicketRows:
    """Every ticket held, one row each (NPC tickets first, then the ego's): holder ``ids``
    (:data:`EGO_ID` for the ego), ``lane``, ``ticket`` number, the holder's ``rear`` and ``front``
    relative to the lane's start [m] (the front as a distance to it, < 0 once on the lane), and
    whether its stop needs computing (``usable``)."""

    ids: np.ndarray
    lane: np.ndarray
    ticket: np.ndarray
    rear: np.ndarray
    front: np.ndarray
    usable: np.ndarray


def _expand(starts: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For ranges ``[starts[i], starts[i] + counts[i])``: owner index and element index of every member."""
    counts = np.asarray(counts, dtype=np.int64)
    owner = np.repeat(np.arange(len(counts)), counts)
    offset = np.repeat(np.cumsum(counts) - counts, counts)
    return owner, np.arange(int(counts.sum())) - offset + np.repeat(
        np.asarray(starts, dtype=np.int64), counts
    )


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
            [
                (b, ln.conflict_span[b][0], network.lanes[b].conflict_span[ln.id][1])
                for b in sorted(ln.conflicts)
            ]
            for ln in network.lanes
        ]
        self.last_entry = np.array([max((z[1] for z in zs), default=-np.inf) for zs in self.zones])
        flat = [z for zs in self.zones for z in zs]  # the same zones as flat arrays, grouped by lane
        self.zone_ptr = np.concatenate([[0], np.cumsum([len(zs) for zs in self.zones])]).astype(np.int64)
        self.zone_b = np.array([z[0] for z in flat], dtype=np.int64)
        self.zone_ain = np.array([z[1] for z in flat], dtype=float)
        self.zone_bout = np.array([z[2] for z in flat], dtype=float)
        self.lane = np.full((n, _SLOTS), -1, dtype=np.int64)
        self.ticket = np.full((n, _SLOTS), -1, dtype=np.int64)
        self.exit = np.full((n, _SLOTS), -1, dtype=np.int64)
        self.ego: dict[int, tuple[int, int]] = {}  # lane -> (ticket, step issued)
        self.ego_stop: dict[int, float] = {}  # lane -> arc length where the ego must stop yielding
        self.yielding_to_ego: set[int] = set()  # NPCs whose nearest stop this step is for the ego
        self._lead: np.ndarray | None = None  # whom each NPC follows this step (VehicleArrays.lead_id)
        self._lead_gap: np.ndarray | None = None
        self._lengths: np.ndarray | None = None
        self._front: dict[tuple[int, int], float] = {}  # (vehicle, lane) -> front distance to the lane start
        self.precede: set[tuple[int, int, int, int]] = set()  # (first, second, lane of first, lane of second)
        self.counter = 0
        self.step = 0

    # ------------------------------------------------------------- tables
    def _add(self, i: int, lane: int, ticket: int, exit_lane: int) -> None:
        free = np.flatnonzero(self.lane[i] < 0)
        k = int(free[0]) if len(free) else int(np.argmin(self.ticket[i]))
        self.lane[i, k], self.ticket[i, k], self.exit[i, k] = lane, ticket, exit_lane

    # --------------------------------------------------------------- step
    def update(self, tr: VehicleArrays, D: np.ndarray, lead_rear: np.ndarray, ego: EgoInput) -> np.ndarray:
        """Update tickets for one step; return each NPC's gap [m] (front bumper) to where it must stop."""
        self.step += 1
        self._lead, self._lead_gap, self._lengths = tr.lead_id, tr.lead_gap_m, tr.length
        net, n = self.net, tr.n
        half = tr.length / 2.0
        # Drop tickets of lanes the vehicle has left; give one to a vehicle on a junction lane without.
        keep = (self.lane == tr.lane[:, None]) | (
            (self.lane == tr.prev[:, None]) & (tr.s < half + 1.0)[:, None]
        )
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
        if requests:
            self._room_tables(tr)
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
            if exit_lane >= 0:
                self._demand[exit_lane] += length + 2.5
            if i == EGO_ID:
                self.ego[lane] = (self.counter, self.step)
            else:
                self._add(i, lane, self.counter, exit_lane)
                gap[i] = np.inf
        self._yield(tr, D, half, has, k_need, gap, ego)
        return gap

    def _yield(self, tr: VehicleArrays, D, half, has, k_need, gap: np.ndarray, ego: EgoInput) -> None:
        """Stop gaps (written into ``gap``) and ``ego_stop`` from the conflict zones, vectorised over
        every (ticket, zone, other ticket) triple; overtakes are tried for a quarter of the waiting
        vehicles each step."""
        rows = self._npc_ticket_rows(tr, D, half, has, k_need)
        if self.ego:
            rows = self._with_ego_rows(rows, ego)
        self._refresh_fronts(rows)
        m = np.flatnonzero(rows.usable)
        if len(m) == 0 or len(rows.ids) < 2:
            return
        triples = self._blocking_triples(rows, m)
        if triples is None:
            return
        self._apply_stops(rows, *triples, tr, ego, gap)

    def _npc_ticket_rows(
        self, tr: VehicleArrays, D: np.ndarray, half: np.ndarray, has: np.ndarray, k_need: np.ndarray
    ) -> _TicketRows:
        """One row per NPC ticket: the holder's front and rear relative to the ticket's lane [m],
        and whether its stop needs computing."""
        rows_t, cols_t = np.nonzero(self.lane >= 0)
        t_lane = self.lane[rows_t, cols_t]
        match = tr.path[rows_t] == t_lane[:, None]
        on_path = match.any(axis=1)
        k = np.argmax(match, axis=1)
        front = D[rows_t, k] - half[rows_t]  # front bumper's distance to the lane start (< 0 once on it)
        leaving = tr.prev[rows_t] == t_lane
        rear = np.where(
            on_path,
            -(front + tr.length[rows_t]),
            np.where(leaving, self.net.length[t_lane] + tr.s[rows_t] - half[rows_t], -np.inf),
        )
        # Lanes whose zone entries are all behind the front (it can no longer stop), or that lie
        # beyond an unticketed junction lane, need no yielding.
        usable = on_path & ~(has[rows_t] & (k > k_need[rows_t])) & (-front < self.last_entry[t_lane] + 0.5)
        return _TicketRows(
            ids=rows_t.astype(np.int64),
            lane=t_lane,
            ticket=self.ticket[rows_t, cols_t],
            rear=rear,
            front=front,
            usable=usable,
        )

    def _with_ego_rows(self, rows: _TicketRows, ego: EgoInput) -> _TicketRows:
        """``rows`` followed by one row per ego ticket (always usable)."""
        e_lane = np.array(list(self.ego), dtype=np.int64)
        e_rear = np.array([ego.rear_on.get(ln, self._ego_phys_rear(ln, ego)) for ln in e_lane.tolist()])
        return _TicketRows(
            ids=np.concatenate([rows.ids, np.full(len(e_lane), EGO_ID)]),
            lane=np.concatenate([rows.lane, e_lane]),
            ticket=np.concatenate([rows.ticket, [self.ego[ln][0] for ln in e_lane.tolist()]]),
            rear=np.concatenate([rows.rear, e_rear]),
            front=np.concatenate([rows.front, -(e_rear + ego.length_m)]),
            usable=np.concatenate([rows.usable, np.ones(len(e_lane), dtype=bool)]),
        )

    def _refresh_fronts(self, rows: _TicketRows) -> None:
        """Record every ticket holder's front, drop the overtakes of tickets no longer held and
        clear ``ego_stop``."""
        self._front = {
            (i, ln): f
            for i, ln, f in zip(rows.ids.tolist(), rows.lane.tolist(), rows.front.tolist(), strict=True)
        }
        live = {(i, ln) for i, ln in self._front}
        self.precede = {p for p in self.precede if (p[0], p[2]) in live and (p[1], p[3]) in live}
        self.ego_stop = {}
        self.yielding_to_ego = set()

    def _blocking_triples(
        self, rows: _TicketRows, m: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """``(pm, z, r)``: every usable row ``pm`` (of ``m``), zone ``z`` of its lane and row ``r``
        on the zone's other lane that goes first and has not cleared the zone; None if there are none."""
        ids, t_lane = rows.ids, rows.lane
        # (plan entry, zone) pairs, then (plan entry, zone, ticket on the zone's other lane) triples.
        pm, z = _expand(self.zone_ptr[t_lane[m]], self.zone_ptr[t_lane[m] + 1] - self.zone_ptr[t_lane[m]])
        pm = m[pm]
        by_lane = np.argsort(t_lane, kind="stable")
        lane_sorted = t_lane[by_lane]
        other = self.zone_b[z]
        lo = np.searchsorted(lane_sorted, other, side="left")
        hi = np.searchsorted(lane_sorted, other, side="right")
        q, r = _expand(lo, hi - lo)
        r = by_lane[r]
        pm, z = pm[q], z[q]
        t_me, t_it = rows.ticket[pm], rows.ticket[r]
        first = (t_it < t_me) | ((t_it == t_me) & (ids[r] < ids[pm]))
        if self.precede:
            for n_ in range(len(pm)):
                a, b, la, lb = int(ids[pm[n_]]), int(ids[r[n_]]), int(t_lane[pm[n_]]), int(t_lane[r[n_]])
                if (a, b, la, lb) in self.precede:
                    first[n_] = False
                elif (b, a, lb, la) in self.precede:
                    first[n_] = True
        behind = first & self._queues_behind(ids[r], ids[pm])
        if behind.any():  # the waiter goes first, and the one behind then waits for it
            for x in np.flatnonzero(behind):
                if (int(ids[r[x]]), int(ids[pm[x]]), int(t_lane[r[x]]), int(t_lane[pm[x]])) in self.precede:
                    behind[x] = False  # never both orders
            first &= ~behind
            self.precede.update(
                (int(ids[pm[x]]), int(ids[r[x]]), int(t_lane[pm[x]]), int(t_lane[r[x]]))
                for x in np.flatnonzero(behind)
            )
        block = first & (ids[r] != ids[pm]) & (rows.rear[r] < self.zone_bout[z] + 1.0)
        if not block.any():
            return None
        return pm[block], z[block], r[block]

    def _apply_stops(
        self,
        rows: _TicketRows,
        pm: np.ndarray,
        z: np.ndarray,
        r: np.ndarray,
        tr: VehicleArrays,
        ego: EgoInput,
        gap: np.ndarray,
    ) -> None:
        """Per blocked vehicle, nearest zone first: an overtake if one is tried and allowed, else
        its stop before the nearest blocked zone (``gap`` [m] of an NPC, ``ego_stop`` of the ego)."""
        ids, t_lane = rows.ids, rows.lane
        dist = rows.front[pm] + self.zone_ain[z]
        order = np.lexsort((dist, ids[pm]))
        pm, z, r, dist = pm[order], z[order], r[order], dist[order]
        starts = np.flatnonzero(np.concatenate([[True], ids[pm][1:] != ids[pm][:-1]]))
        ends = np.append(starts[1:], len(pm))
        for s0, s1 in zip(starts.tolist(), ends.tolist(), strict=True):
            vid = int(ids[pm[s0]])
            if (self.step + vid) % 4 == 0:
                blockers = [
                    (
                        float(dist[x]),
                        int(ids[r[x]]),
                        int(t_lane[pm[x]]),
                        int(t_lane[r[x]]),
                        float(self.zone_ain[z[x]]),
                    )
                    for x in range(s0, s1)
                ]
                if self._can_overtake(vid, blockers, tr, ego):
                    self.precede.update((vid, b[1], b[2], b[3]) for b in blockers)
                    continue
            if vid == EGO_ID:
                self.ego_stop[int(t_lane[pm[s0]])] = float(self.zone_ain[z[s0]])
            elif dist[s0] > 0.0:
                for_ego = ids[r[s0:s1]] == EGO_ID
                stop = dist[s0:s1] - 0.5 - np.where(for_ego, EGO_YIELD_MARGIN_M, 0.0)
                gap[vid] = min(gap[vid], max(float(stop.min()), 0.0))
                if for_ego[stop == stop.min()].any():
                    self.yielding_to_ego.add(vid)

    def _queues_behind(self, blocker: np.ndarray, waiter: np.ndarray) -> np.ndarray:
        """Whether NPC ``blocker[x]`` follows ``waiter[x]`` (an NPC or the ego) through at most
        :data:`_CHAIN` lead links and :data:`_QUEUE_REACH_M` of queue: it cannot reach its zone
        before the waiter moves, so the waiter must not wait for it (that wait, with the queue,
        is a cycle: module docstring)."""
        out = np.zeros(len(blocker), dtype=bool)
        if self._lead is None or len(blocker) == 0:
            return out
        cur = np.where(blocker >= 0, blocker, NO_LEAD)
        reach = np.zeros(len(blocker))
        for _ in range(_CHAIN):
            npc = cur >= 0
            if not npc.any():
                break
            at = np.maximum(cur, 0)
            reach = reach + np.where(npc, self._lead_gap[at] + self._lengths[at], 0.0)
            cur = np.where(npc & (reach <= _QUEUE_REACH_M), self._lead[at], NO_LEAD)
            out |= (cur != NO_LEAD) & (cur == waiter)
        return out

    # --------------------------------------------------------- yielding
    def _can_overtake(self, vid: int, blockers: list, tr: VehicleArrays, ego: EgoInput) -> bool:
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

    def _room_tables(self, tr: VehicleArrays) -> None:
        """Per lane: the rear of the last NPC on it, and the length the ticket holders heading there
        (not yet on it) will take, ``sum(length + 2.5)``."""
        n_lanes = len(self.net.lanes)
        self._rear_min = np.full(n_lanes, np.inf)
        np.minimum.at(self._rear_min, tr.lane, tr.s - tr.length / 2.0)
        rows, cols = np.nonzero(self.exit >= 0)
        e = self.exit[rows, cols]
        heading = tr.lane[rows] != e
        self._demand = np.zeros(n_lanes)
        np.add.at(self._demand, e[heading], tr.length[rows[heading]] + 2.5)

    def _room(self, tr: VehicleArrays, i: int, exit_lane: int, length: float) -> bool:
        """Room after the junction: the rear of the last vehicle on the exit lane, minus the space the
        other ticket holders heading there will take, must leave ``length + 2.5`` m."""
        if exit_lane < 0 or self.net.is_junction[exit_lane]:
            return True
        demand = self._demand[exit_lane]
        if i >= 0 and tr.lane[i] != exit_lane and np.any(self.exit[i] == exit_lane):
            demand -= tr.length[i] + 2.5
        return bool(self._rear_min[exit_lane] - demand >= length + 2.5)
