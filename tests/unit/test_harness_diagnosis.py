"""Episode diagnosis: stuck/blocked detection, fail-safe streaks, collision geometry, lane
invasion detail and the cause classification (pure functions, no simulator loop)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from clients.harness.agents import FAIL_SAFE, AgentStep
from clients.harness.diagnosis import (
    CAUSES,
    STEP_S,
    STUCK_MIN_STEPS,
    EpisodeDiagnosis,
    classify,
    collision_geometry,
    fail_safe_streaks,
    hit_side,
    lane_blocker,
    nearest_blocker,
    runs,
    stuck_intervals,
)

EGO_LW = (4.6, 1.9)
CAR_LW = (4.4, 1.8)


def test_step_matches_the_simulator():
    from clients.sim.world import DT_S

    assert STEP_S == DT_S


def test_runs_and_fail_safe_streaks():
    assert runs([]) == []
    assert runs([False, True, True, False, True]) == [(1, 2), (4, 1)]
    assert runs([True] * 3) == [(0, 3)]
    flags = [False] * 5 + [True] * 7 + [False] * 3 + [True]
    assert fail_safe_streaks(flags, first_step=0) == [
        {"start_step": 5, "steps": 7},
        {"start_step": 15, "steps": 1},
    ]
    assert fail_safe_streaks([False] * 10) == []


def test_stuck_needs_more_than_five_seconds_below_half_a_metre_per_second():
    moving = [5.0] * 10
    exactly = moving + [0.2] * STUCK_MIN_STEPS + moving
    assert stuck_intervals(exactly, [""] * len(exactly)) == []
    over = moving + [0.49] * (STUCK_MIN_STEPS + 1) + moving
    (interval,) = stuck_intervals(over, [""] * len(over), first_step=1)
    assert interval["start_step"] == 11 and interval["steps"] == STUCK_MIN_STEPS + 1
    assert interval["blocked"] is False and interval["blocker"] is None
    assert stuck_intervals([0.5] * 300, [""] * 300) == []  # 0.5 m/s is not below 0.5 m/s


def test_stuck_blocked_is_judged_on_the_last_five_seconds():
    speeds = [0.0] * 300
    blocked = ["vehicle 3"] * 300
    (a,) = stuck_intervals(speeds, blocked)
    assert a["blocked"] and a["blocker"] == "vehicle 3" and a["blocked_fraction"] == 1.0
    # Blocked for 200 steps, then the road cleared and the ego stood 5 s more: inertia.
    cleared = ["vehicle 3"] * 200 + [""] * 100
    (b,) = stuck_intervals(speeds, cleared)
    assert not b["blocked"] and b["blocker"] is None
    assert b["blocked_fraction"] == pytest.approx(200 / 300, abs=1e-3)
    # The most frequent blocker of the final window is named.
    mixed = [""] * 200 + ["pedestrian 1"] * 30 + ["junction 7: no ticket"] * 70
    (c,) = stuck_intervals(speeds, mixed)
    assert c["blocked"] and c["blocker"] == "junction 7: no ticket"


def test_two_stuck_intervals_are_separate():
    speeds = [0.0] * 120 + [3.0] * 20 + [0.1] * 150
    blockers = ["vehicle 1"] * 120 + [None] * 20 + [""] * 150
    a, b = stuck_intervals(speeds, blockers, first_step=1)
    assert (a["start_step"], a["steps"], a["blocked"]) == (1, 120, True)
    assert (b["start_step"], b["steps"], b["blocked"]) == (141, 150, False)


@pytest.mark.parametrize(
    ("xy", "yaw", "side"),
    [
        ((4.2, 0.0), 0.0, "front"),  # a car just ahead
        ((-4.2, 0.3), 0.0, "rear"),  # rear-ended
        ((0.5, 1.7), 0.0, "left"),  # alongside, left
        ((-0.5, -1.7), math.pi, "right"),  # oncoming, scraping the right side
        ((3.0, 1.5), -math.pi / 2, "front"),  # crossing from the left just in front of the bumper
        ((0.0, 2.0), -math.pi / 2, "left"),  # T-boned from the left
    ],
)
def test_hit_side(xy, yaw, side):
    assert hit_side(*EGO_LW, np.array(xy), yaw, CAR_LW) == side


def test_collision_geometry_in_the_ego_frame():
    # Ego heading north (yaw pi/2) at 5 m/s; a stopped car 4.3 m ahead of its centre, pointing east.
    geo = collision_geometry(
        "vehicle", 7, (10.0, 20.0), math.pi / 2, 5.0, EGO_LW, (10.0, 24.3), 0.0, 0.0, CAR_LW
    )
    assert geo["kind"] == "vehicle" and geo["index"] == 7
    assert geo["x_m"] == pytest.approx(4.3) and geo["y_m"] == pytest.approx(0.0, abs=1e-9)
    assert geo["rel_heading_rad"] == pytest.approx(-math.pi / 2, abs=1e-3)  # rounded to 0.1 mrad
    assert geo["closing_speed_mps"] == pytest.approx(5.0)
    assert geo["ego_speed_mps"] == 5.0 and geo["other_speed_mps"] == 0.0
    assert geo["side"] == "front"
    # A faster car from behind closes in: positive closing speed, rear hit.
    geo = collision_geometry("vehicle", 1, (0.0, 0.0), 0.0, 2.0, EGO_LW, (-4.3, 0.0), 0.0, 6.0, CAR_LW)
    assert geo["x_m"] == pytest.approx(-4.3) and geo["closing_speed_mps"] == pytest.approx(4.0)
    assert geo["side"] == "rear"
    # Moving apart: negative closing speed.
    geo = collision_geometry("pedestrian", 2, (0.0, 0.0), 0.0, 1.0, EGO_LW, (2.5, 0.0), 0.0, 3.0, (0.5, 0.6))
    assert geo["closing_speed_mps"] == pytest.approx(-2.0)


def test_nearest_blocker():
    assert (
        nearest_blocker([(10.0, "vehicle 1"), (3.0, "pedestrian 2"), (5.0, "crosswalk 4")]) == "pedestrian 2"
    )
    assert nearest_blocker([(9.0, "vehicle 1")]) is None
    assert nearest_blocker([]) is None


def test_classify_every_cause():
    assert classify("success", 300) == (None, None)
    assert classify("error", 57) == ("error", 57)
    assert classify("collision", 300, collision_kind="vehicle") == ("collision_vehicle", 300)
    assert classify("collision", 300, collision_kind="pedestrian") == ("collision_pedestrian", 300)
    # Deadline misses over the 2 s before the collision: the fail-safe brakes dominate.
    fs = [False] * 260 + [True] * 40
    assert classify("collision", 300, collision_kind="vehicle", fail_safe=fs) == ("fail_safe", 300)
    # Stuck at the end: blocked or free; the failure step is the interval's start.
    final = {"start_step": 181, "steps": 120, "blocked": True, "blocker": "vehicle 2"}
    assert classify("timeout", 300, stuck=[final]) == ("stuck_blocked", 181)
    assert classify("timeout", 300, stuck=[{**final, "blocked": False}]) == ("stuck_free", 181)
    # An earlier stuck interval does not make a moving timeout stuck.
    early = {"start_step": 10, "steps": 120, "blocked": False, "blocker": None}
    assert classify("timeout", 300, stuck=[early]) == ("slow", 300)
    assert classify("timeout", 300) == ("slow", 300)
    # Stuck under deadline-miss brakes, or under the services' own fail-safe controls.
    misses = [False] * 180 + [True] * 120
    assert classify("timeout", 300, stuck=[final], fail_safe=misses) == ("fail_safe", 181)
    assert classify("timeout", 300, stuck=[final], service_fail_safe=misses) == ("service_fail_safe", 181)
    # A few misses do not dominate.
    assert (
        classify("timeout", 300, stuck=[final], fail_safe=[False] * 290 + [True] * 10)[0] == "stuck_blocked"
    )
    for termination in ("error", "collision", "timeout"):
        assert classify(termination, 300, collision_kind="vehicle")[0] in CAUSES


def _fake_env(x=0.0, y=0.0, v=5.0, yaw=0.0, route_s=12.0):
    ego = SimpleNamespace(
        x=x,
        y=y,
        v=v,
        yaw=yaw,
        length_m=4.6,
        width_m=1.9,
        center=lambda: (x + 1.35 * math.cos(yaw), y + 1.35 * math.sin(yaw)),
    )
    traffic = SimpleNamespace(
        xy=np.array([[x + 1.35 + 4.4, y]]),
        yaw=np.array([0.0]),
        v=np.array([1.0]),
        length=np.array([4.4]),
        width=np.array([1.8]),
    )
    return SimpleNamespace(world=SimpleNamespace(ego=ego, route_s=route_s, traffic=traffic, pedestrians=None))


def _info(step, invasion="", collisions=()):
    events = SimpleNamespace(lane_invasion=invasion, collisions=collisions)
    return SimpleNamespace(step=step, events=events)


def test_accumulator_records_invasions_collision_and_streaks():
    from clients.sim.events import CollisionHit
    from services.core.types import NormalisedControl

    d = EpisodeDiagnosis()
    go = AgentStep(control=NormalisedControl(0.5, 0.0, 0.0))
    miss = AgentStep(control=FAIL_SAFE, fail_safe=True)
    planner_stop = AgentStep(control=FAIL_SAFE, service_fail_safe=True)
    env = _fake_env()
    d.observe(env, None, go, _info(1))
    d.observe(env, None, miss, _info(2, invasion="solid_line"))
    d.observe(env, None, miss, _info(3))
    d.observe(env, None, planner_stop, _info(4))
    d.observe(env, None, go, _info(5, collisions=(CollisionHit("vehicle", 0),)))
    out = d.result("collision", 5)
    assert out["cause"] == "collision_vehicle" and out["failure_step"] == 5
    assert out["lane_invasions_detail"] == [
        {"step": 2, "kind": "solid_line", "x_m": 0.0, "y_m": 0.0, "route_s_m": 12.0}
    ]
    assert out["fail_safe_streaks"] == [{"start_step": 1, "steps": 2}]
    assert out["service_fail_safes"] == 1
    geo = out["collision"]
    assert geo["kind"] == "vehicle" and geo["side"] == "front" and geo["others"] == 0
    assert geo["x_m"] == pytest.approx(4.4) and geo["closing_speed_mps"] == pytest.approx(4.0)
    assert out["stuck_intervals"] == []


def test_a_diagnosis_bug_does_not_end_the_episode():
    d = EpisodeDiagnosis()
    d.observe(SimpleNamespace(world=None), None, AgentStep(control=FAIL_SAFE), _info(1))
    assert d.broken and d.result("timeout", 1) == {}


def test_lane_blocker_sees_vehicles_and_pedestrians_on_the_route_ahead():
    from clients.sim.env import SimEnv

    env = SimEnv("hills", 0, 0, render=False)
    env.reset()
    w = env.world
    tr, pd = w.traffic, w.pedestrians
    tr.xy[:] = 1e4  # everyone far away
    pd.xy[:] = -1e4
    assert lane_blocker(w) is None
    front = w.route_s + w.ego.front_offset_m()
    heading = w.route.heading_at(front + 5.0)
    tr.xy[3] = w.route.point_at(front + 2.0 + tr.length[3] / 2.0)  # 2 m ahead of the bumper
    tr.yaw[3] = heading
    assert lane_blocker(w) == "vehicle 3"
    tr.junctions.yielding_to_ego = {3}  # it stands for the ego at a junction: a deadlock
    assert lane_blocker(w) == "vehicle 3 (yields to the ego)"
    tr.junctions.yielding_to_ego = set()
    tr.xy[3] = w.route.point_at(front + 12.0 + tr.length[3] / 2.0)  # 12 m ahead: free
    assert lane_blocker(w) is None
    side = np.array([-math.sin(heading), math.cos(heading)])
    tr.xy[3] = w.route.point_at(front + 3.0) + 4.0 * side  # beside the route: free
    assert lane_blocker(w) is None
    pd.xy[5] = w.route.point_at(front + 1.5)
    assert lane_blocker(w) == "pedestrian 5"


def test_lane_blocker_names_a_car_that_stands_across_the_ego_s_path_for_its_body():
    """A car standing 3 m in front of the ego's bumper, 2.5 m to the side of the route and at right
    angles to it, is outside the route corridor: free road, unless the object it follows is the
    ego's body (the ego took a junction out of turn and the two stand nose to nose)."""
    from clients.sim.env import SimEnv

    env = SimEnv("hills", 0, 0, render=False)
    env.reset()
    w = env.world
    tr, pd = w.traffic, w.pedestrians
    tr.xy[:] = 1e4
    pd.xy[:] = -1e4
    tr.v[:] = 0.0
    front = w.route_s + w.ego.front_offset_m()
    heading = w.route.heading_at(front)
    side = np.array([-math.sin(heading), math.cos(heading)])
    tr.xy[3] = w.route.point_at(front + 3.0 + tr.length[3] / 2.0) - 2.5 * side
    tr.yaw[3] = heading + math.pi / 2.0
    from clients.sim.junctions import EGO_ID, NO_LEAD

    tr.lead_id[:] = NO_LEAD
    assert lane_blocker(w) is None
    tr.lead_id[3] = EGO_ID
    assert lane_blocker(w) == "vehicle 3 (stopped by the ego's body)"
    tr.v[3] = 2.0  # moving: not standing for the ego
    assert lane_blocker(w) is None
    tr.v[3] = 0.0
    tr.yaw[3] = heading  # the same heading: a car queued ahead, not one the ego cut off
    assert lane_blocker(w) is None
