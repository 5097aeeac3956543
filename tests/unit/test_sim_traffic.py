"""Traffic rules: car following, junction tickets, crosswalks, pedestrians."""

from __future__ import annotations

import numpy as np
import pytest

from clients.sim.env import SimEnv
from clients.sim.geometry import boxes_overlap
from clients.sim.pedestrians import CROSS, PED_LENGTH_M, PED_WIDTH_M
from clients.sim.world import World
from services.core.types import NormalisedControl

BRAKE = NormalisedControl(0.0, 1.0, 0.0)


def overlaps(xy_a, yaw_a, len_a, wid_a, xy_b, yaw_b, len_b, wid_b, same: bool) -> set[tuple[int, int]]:
    """All overlapping (a, b) box pairs: bounding-circle prefilter, then the SAT test."""
    d = np.hypot(xy_a[:, None, 0] - xy_b[None, :, 0], xy_a[:, None, 1] - xy_b[None, :, 1])
    reach = 0.5 * (np.hypot(len_a, wid_a)[:, None] + np.hypot(len_b, wid_b)[None, :])
    cand = d <= reach
    if same:
        cand &= np.triu(np.ones_like(cand), 1).astype(bool)
    out = set()
    for i, j in zip(*np.nonzero(cand), strict=True):
        if boxes_overlap(
            xy_a[i],
            yaw_a[i],
            len_a[i],
            wid_a[i],
            xy_b[j : j + 1],
            yaw_b[j : j + 1],
            len_b[j : j + 1],
            wid_b[j : j + 1],
        )[0]:
            out.add((int(i), int(j)))
    return out


def _run_busy_town(steps: int, min_travel_m: float) -> None:
    w = World("busy_town", 3, 0)
    tr, pd = w.traffic, w.pedestrians
    assert tr.n >= 95 and pd.n >= 80
    start = tr.xy.copy()
    travelled = np.zeros(tr.n)
    bad: set[tuple[int, int]] = set()
    ped_hits: set[tuple[int, int]] = set()
    pl, pw = np.full(pd.n, PED_LENGTH_M), np.full(pd.n, PED_WIDTH_M)
    for k in range(steps):
        prev = tr.xy.copy()
        w.step(BRAKE)  # the ego stays parked at its origin
        travelled += np.hypot(*(tr.xy - prev).T)
        if k % 2 == 0:
            box = (tr.xy, tr.yaw, tr.length, tr.width)
            bad |= overlaps(*box, *box, same=True)
            ped_hits |= overlaps(*box, pd.xy, pd.yaw, pl, pw, same=False)
    assert not bad
    assert not ped_hits
    assert np.mean(travelled > min_travel_m) > 0.9, "traffic should keep flowing (no gridlock)"
    assert not np.allclose(start, tr.xy)


def test_no_npc_collisions_in_busy_town_short_run():
    _run_busy_town(400, 20.0)


@pytest.mark.slow
def test_no_npc_collisions_and_no_gridlock_in_busy_town_2000_steps():
    _run_busy_town(2000, 100.0)


def _send_npc_down(tr, lane: int, s_m: float, speed_mps: float) -> None:
    """Put NPC 0 on ``lane`` at arc length ``s_m`` driving ``speed_mps``, its path the lane's
    first successors."""
    tr.lane[0], tr.path[0, 0], tr.s[0], tr.v[0], tr.prev[0] = lane, lane, s_m, speed_mps, -1
    nxt = tr.net.lanes[lane].successors[0]
    after = tr.net.lanes[nxt].successors[0]
    tr.path[0, 1:] = [nxt, after, tr.net.lanes[after].successors[0]]


def test_npc_follows_and_stops_behind_the_parked_ego():
    env = SimEnv("town01", 0, 0, render=False)
    env.reset()
    w = env.world
    tr = w.traffic
    lane = w.route.lanes[0]
    s_ego = w.route_s - w.route.lane_start_s[0]
    _send_npc_down(tr, lane, max(s_ego - 25.0, 0.5), 8.0)
    for _ in range(300):
        _, info = env.step(BRAKE)
        assert not info.done
    gap = (s_ego + 1.35 - 2.3) - (tr.s[0] + tr.length[0] / 2.0)
    assert tr.lane[0] == lane and tr.v[0] < 0.05
    assert 1.0 < gap < 4.0


def test_npc_stops_for_an_ego_standing_across_its_lane_with_only_its_nose_in_it():
    """The ego stands at right angles to the route's first lane, its centre 2.6 m from the lane's
    centre line (beyond the 2.1 m a centre-only test would catch) and its front bumper 0.3 m past
    it: an NPC coming down that lane at 8 m/s stops short of the body instead of ramming it."""
    import math

    from clients.sim.world import EGO_LANE_RADIUS_M

    env = SimEnv("town01", 0, 0, render=False)
    env.reset()
    w = env.world
    tr = w.traffic
    lane = w.route.lanes[0]
    s_ego = float(w.route_s - w.route.lane_start_s[0])
    (px, py), hdg = (v[0] for v in w.net.polys.sample(np.array([lane]), np.array([s_ego])))
    nx, ny = -math.sin(hdg), math.cos(hdg)  # left of the lane
    centre = np.array([px + 2.6 * nx, py + 2.6 * ny])
    ego = w.ego
    ego.yaw, ego.v = float(hdg - math.pi / 2.0), 0.0  # nose pointing at the lane
    ego.x, ego.y = float(centre[0] + 1.35 * nx), float(centre[1] + 1.35 * ny)
    np.testing.assert_allclose(ego.center(), centre, atol=1e-9)
    lanes_c, *_ = w.net.lanes_near(centre, EGO_LANE_RADIUS_M)
    assert lane not in lanes_c  # the centre alone would not block the lane
    w._update_ego_context()
    assert lane in [obj[0] for obj in w.ego_objects]
    # send an NPC down that lane
    _send_npc_down(tr, lane, max(s_ego - 25.0, 0.5), 8.0)
    for _ in range(300):
        _, info = env.step(BRAKE)
        assert not any(hit.kind == "vehicle" and hit.index == 0 for hit in info.events.collisions)
        if info.done:
            break
    assert tr.lane[0] == lane and tr.v[0] < 0.05
    assert tr.s[0] + tr.length[0] / 2.0 < s_ego - 0.3
    assert tr.lead_is_ego[0]  # what it stopped for is the ego's body (the diagnosis reads this)


def test_vehicles_stop_for_an_occupied_crosswalk_and_pedestrians_stay_off_the_road():
    w = World("town01", 1, 2)
    tr, pd = w.traffic, w.pedestrians
    cw = w.town.crosswalks[5]
    lane, s_cw = cw.lanes[0]
    # Pin pedestrian 0 in the middle of the crosswalk.
    path = pd.n_sidewalks + cw.id
    pd.mode[0], pd.path[0], pd.s[0], pd.dir[0], pd.speed[0] = CROSS, path, pd.paths.length[path] / 2, 1.0, 0.0
    pd.occupancy[cw.id] += 1
    tr.lane[0], tr.path[0, 0], tr.s[0], tr.v[0], tr.prev[0] = lane, lane, max(s_cw - 35.0, 0.0), 7.0, -1
    nxt = tr.net.lanes[lane].successors[0]
    tr.path[0, 1:] = [
        nxt,
        tr.net.lanes[nxt].successors[0],
        tr.net.lanes[tr.net.lanes[nxt].successors[0]].successors[0],
    ]
    stop = s_cw - 1.5 - 1.0
    on_road = w.invasions.rasters.is_drivable
    for _ in range(300):
        w.step(BRAKE)
        if tr.lane[0] == lane:
            assert tr.s[0] + tr.length[0] / 2.0 <= stop + 1e-6
        walking = pd.mode != CROSS
        assert not np.any(on_road(pd.xy[walking]))
    assert tr.lane[0] == lane and tr.v[0] < 0.05


def test_npcs_listed_as_yielding_to_the_ego_wait_at_a_zone_of_an_ego_ticket_lane():
    """The expert drives busy_town; every step, each NPC in ``yielding_to_ego`` (the diagnosis's
    "yields to the ego") holds or asks for a junction lane that conflicts with a lane the ego holds
    a ticket for, and stands or slows rather than entering; at least one NPC yields in the run."""
    from clients.sim.expert import Expert

    env = SimEnv("busy_town", 1, 3, render=False)
    obs = env.reset()
    expert = Expert(env, noise_std=0.0, seed=0)
    junctions = env.world.traffic.junctions
    net = env.world.net
    seen = 0
    for _ in range(600):
        obs, info = env.step(expert.act(obs))
        ego_lanes = set(junctions.ego)
        for vid in junctions.yielding_to_ego:
            ahead = set(int(x) for x in env.world.traffic.path[vid]) | {int(env.world.traffic.lane[vid])}
            conflicting = {b for lane in ego_lanes for b in net.lanes[lane].conflicts}
            assert ahead & conflicting, (vid, ahead, ego_lanes)
            seen += 1
        if info.done:
            break
    assert seen > 0


def test_npcs_yielding_to_the_ego_keep_the_ego_margin_before_its_zone():
    """The expert drives busy_town; every NPC that stands (below 0.05 m/s) yielding to the ego has
    its front bumper at least ``EGO_YIELD_MARGIN_M`` before the nearest conflict zone with a lane
    the ego holds a ticket for (0.5 m is the NPC-NPC distance; without the margin they stand
    there), and at least one such stop happens in the run."""
    from clients.sim.expert import Expert
    from clients.sim.junctions import EGO_YIELD_MARGIN_M

    assert EGO_YIELD_MARGIN_M >= 1.0
    env = SimEnv("busy_town", 0, 1, render=False)  # NPCs stand for the ego here
    obs = env.reset()
    expert = Expert(env, noise_std=0.0, seed=0)
    tr, junctions, net = env.world.traffic, env.world.traffic.junctions, env.world.net
    stops = 0
    for _ in range(600):
        obs, info = env.step(expert.act(obs))
        for vid in junctions.yielding_to_ego:
            if tr.v[vid] > 0.05:
                continue
            to_zone = [
                front + net.lanes[lane].conflict_span[ego_lane][0]
                for (i, lane), front in junctions._front.items()
                if i == vid
                for ego_lane in junctions.ego
                if ego_lane in net.lanes[lane].conflicts
            ]
            to_zone = [d for d in to_zone if d > 0.0]
            assert to_zone and min(to_zone) >= EGO_YIELD_MARGIN_M, (vid, to_zone)
            stops += 1
        if info.done:
            break
    assert stops > 0


def test_lead_ids_name_whom_each_npc_follows_and_the_queue_check_follows_them():
    """``Traffic.lead_id`` is an NPC id, ``EGO_ID`` or ``NO_LEAD``; ``_queues_behind`` is true
    exactly when the blocker's chain of leads reaches the waiter."""
    from clients.sim.junctions import EGO_ID, NO_LEAD, JunctionManager

    env = SimEnv("busy_town", 0, 1, render=False)
    env.reset()
    tr = env.world.traffic
    for _ in range(40):
        env.world.step(BRAKE)
    ids = tr.lead_id
    assert ids.shape == (tr.n,) and np.all((ids >= 0) | (ids == EGO_ID) | (ids == NO_LEAD))
    assert np.all(ids != np.arange(tr.n))
    # a queue 3 -> 2 -> 1 -> ego (3 follows 2, ...), and 4 follows nothing
    jm = JunctionManager(env.world.net, 5)
    jm._lead = np.array([NO_LEAD, EGO_ID, 1, 2, NO_LEAD])
    jm._lead_gap = np.full(5, 2.0)
    jm._lengths = np.full(5, 4.5)
    blocker = np.array([3, 3, 2, 4, 1, 1])
    waiter = np.array([1, EGO_ID, 3, 1, EGO_ID, 2])
    assert jm._queues_behind(blocker, waiter).tolist() == [True, True, False, False, True, False]
    # a chain of leads longer than _QUEUE_REACH_M (it may run round a block) does not count
    jm._lead_gap = np.full(5, 12.0)
    assert jm._queues_behind(blocker, waiter).tolist() == [False, False, False, False, True, False]


@pytest.mark.parametrize("seed", [117, 118])
def test_the_expert_does_not_wait_at_a_split_for_the_car_queued_behind_it(seed: int):
    """roundabouts r03: the ego waits to leave the ring where its exit and the next ring lane
    diverge; the car behind it holds the earlier ticket for the other branch and follows the ego.
    Before the queue check the two waited for each other until the step limit."""
    from clients.sim.expert import Expert

    env = SimEnv("roundabouts", 3, seed, render=False, max_steps=1500)
    obs = env.reset()
    expert = Expert(env, noise_std=0.0, seed=0)
    while True:
        obs, info = env.step(expert.act(obs))
        if info.done:
            break
    assert info.reason == "success", (info.reason, obs.step)
