"""Event detection: collisions (SAT), lane invasions (counted once each), episode ends."""

from __future__ import annotations

import math

import numpy as np
import pytest

from clients.sim.env import SimEnv
from clients.sim.events import CLEAR_STEPS, LaneInvasionDetector, find_collisions
from clients.sim.raster import event_rasters
from clients.sim.towns import get_town
from services.core.types import NormalisedControl

BRAKE = NormalisedControl(0.0, 1.0, 0.0)
L, W = 4.6, 1.9


def detector() -> LaneInvasionDetector:
    return LaneInvasionDetector(get_town("town01").network, event_rasters("town01"))


def test_find_collisions_hand_built():
    xy = np.array([[4.0, 0.0], [4.7, 0.0], [0.0, 1.8], [0.0, 2.0], [3.4, 3.4]])
    yaw = np.array([0.0, 0.0, 0.0, 0.0, math.pi / 4])
    hits = find_collisions((0.0, 0.0), 0.0, L, W, xy, yaw, np.full(5, 4.6), np.full(5, 1.9))
    # 0.6 m nose overlap; 0.1 m gap; 0.1 m side overlap; 0.1 m side gap; diagonal box clear of the corner.
    assert hits.tolist() == [0, 2]
    assert (
        find_collisions((0.0, 0.0), 0.0, L, W, np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0)).size
        == 0
    )


@pytest.mark.parametrize(
    ("cx", "cy", "yaw", "kind"),
    [
        (71.75, 30.0, math.pi / 2, ""),  # centred in its lane (road n10 -> n11, solid centre line at x = 70)
        (70.6, 30.0, math.pi / 2, "solid_line"),  # left corners over the solid centre line
        (68.25, 30.0, math.pi / 2, "wrong_side"),  # in the opposing lane
        (73.75, 30.0, math.pi / 2, "off_road"),  # right corners over the kerb
        (100.0, -0.6, 0.0, ""),  # corners over a *dashed* centre line are fine (road n10 -> n20)
        (100.0, 0.5, 0.0, "wrong_side"),  # ... but not the centre
        (70.0, 0.0, 0.3, ""),  # inside a junction box
        (35.0, -30.0, 0.0, "off_road"),  # on the grass
    ],
)
def test_lane_invasion_kinds(cx, cy, yaw, kind):
    assert detector().check(cx, cy, yaw, L, W) == kind


def test_each_invasion_counts_once():
    det = detector()
    seq = (
        [71.75] * 5
        + [70.6] * 10
        + [71.75] * (CLEAR_STEPS + 5)
        + [70.6] * 3
        + [71.75] * 3
        + [70.6] * 2
        + [71.75] * 4
    )
    new = [det.update(x, 30.0, math.pi / 2, L, W) for x in seq]
    assert det.count == 2
    assert sum(bool(k) for k in new) == 2


def _env(seed: int = 0) -> SimEnv:
    env = SimEnv("town01", 0, seed, render=False)
    env.reset()
    return env


def test_collision_with_a_vehicle_ends_the_episode():
    env = _env()
    w = env.world
    tr = w.traffic
    lane = w.route.lanes[0]
    s_ego = w.route_s - w.route.lane_start_s[0]  # rear axle on the first route lane
    tr.lane[0], tr.path[0, 0], tr.s[0], tr.v[0], tr.prev[0] = lane, lane, s_ego + 1.35 + 3.0, 0.0, -1
    tr.path[0, 1:] = [tr.net.lanes[lane].successors[0], *tr.path[0, 2:]]
    tr._update_pose()
    _, info = env.step(BRAKE)
    assert info.done and info.reason == "collision" and info.collisions == 1
    assert info.events.collisions[0].kind == "vehicle" and info.events.collisions[0].index == 0
    with pytest.raises(RuntimeError):
        env.step(BRAKE)


def test_collision_with_a_pedestrian_ends_the_episode():
    env = _env()
    w = env.world
    pd = w.pedestrians
    cx, cy = w.ego.center()
    pd.mode[:] = 0
    pd.speed[:] = 0.0

    def place(*_args, **_kw):
        pd.xy[0] = (cx + 1.0, cy)

    pd._update_pose = place  # pin pedestrian 0 onto the ego's bonnet
    _, info = env.step(BRAKE)
    assert info.reason == "collision" and info.events.collisions[0].kind == "pedestrian"


def test_timeout_and_distance():
    env = SimEnv("hills", 0, 0, render=False, max_steps=80)
    env.reset()
    for _ in range(80):
        _, info = env.step(NormalisedControl(0.6, 0.0, 0.0))
    assert info.done and info.reason == "timeout" and info.step == 80
    assert 5.0 < info.distance_m < 40.0
    assert 0.0 < info.route_progress < 0.2
