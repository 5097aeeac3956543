"""The slope training town: town01's roads over rolling terrain, graded like the hills test
town but not it, never a test suite, and drivable by the expert (so its data is demonstrations)."""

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
