"""The training towns beside town01: town01_hills (town01's roads over rolling terrain, graded like
the hills test town but not it) and town01_busy (town01 in dense traffic); never test suites, and
drivable by the expert (so their data is demonstrations)."""

from __future__ import annotations

import numpy as np

from clients.sim.env import SimEnv
from clients.sim.expert import Expert
from clients.sim.suites import SUITES, UNSEEN_SUITES
from clients.sim.towns import get_town, layout


def _grades(town: str) -> np.ndarray:
    return np.concatenate([np.abs(lane.grade) for lane in get_town(town).network.lanes])


def test_town01_hills_has_town01s_roads_on_slopes_like_the_hills_suite_but_is_not_a_test_town() -> None:
    flat, hilly = layout("town01"), layout("town01_hills")
    assert hilly.nodes == flat.nodes and hilly.edges == flat.edges
    assert flat.terrain.flat and not hilly.terrain.flat
    assert hilly.terrain != layout("hills").terrain
    grades, test_grades = _grades("town01_hills"), _grades("hills")
    assert 0.10 < grades.max() <= 1.05 * test_grades.max()  # as steep as the test town, not steeper
    assert np.percentile(grades, 90) > 0.06
    assert "town01_hills" in SUITES and "town01_hills" not in UNSEEN_SUITES
    assert not SUITES["town01_hills"].routes  # sampled routes, like town01


def test_the_expert_drives_a_sampled_route_of_town01_hills_up_and_down_slopes() -> None:
    env = SimEnv("town01_hills", 3, 3, render=False, max_steps=1500)
    obs = env.reset()
    expert = Expert(env)
    heights = []
    while True:
        obs, info = env.step(expert.act(obs))
        heights.append(obs.ego_z_m)
        if info.done:
            break
    assert info.reason == "success", info.reason
    assert max(heights) - min(heights) > 1.0  # it climbed or descended


def _road_km(town: str) -> float:
    # two lanes per road: half the lane length is the road length
    return sum(lane.length_m for lane in get_town(town).network.lanes if not lane.is_junction) / 2000.0


def test_town01_busy_is_town01_with_about_busy_towns_traffic_per_km_of_road() -> None:
    busy, test = SUITES["town01_busy"], SUITES["busy_town"]
    assert busy.town == "town01" and not busy.routes and "town01_busy" not in UNSEEN_SUITES
    per_km = np.array(busy.vehicles) / _road_km("town01")
    test_per_km = np.array(test.vehicles) / _road_km("busy_town")
    assert per_km[0] > 0.8 * test_per_km[0] and per_km[1] < 1.2 * test_per_km[1], (per_km, test_per_km)
    assert SUITES["town01"].vehicles[1] / _road_km("town01") < 0.85 * test_per_km[0]  # town01 itself is light


def test_the_expert_drives_a_sampled_route_of_town01_busy() -> None:
    env = SimEnv("town01_busy", 201, 201, render=False, max_steps=1500)
    obs = env.reset()
    expert = Expert(env)
    while True:
        obs, info = env.step(expert.act(obs))
        if info.done:
            break
    assert info.reason == "success", info.reason
    assert len(env.world.traffic.lane) >= SUITES["town01_busy"].vehicles[0]
