"""Ground-truth actor boxes: ``SimEnv.actor_boxes`` against the world's own traffic and
pedestrians, and ``dgp collect`` storing them per step."""

from __future__ import annotations

import numpy as np
import pytest

from clients.harness.collect import collect_episode
from clients.sim.env import ACTOR_COLUMNS, ACTOR_KIND, SimEnv
from clients.sim.expert import Expert
from clients.sim.pedestrians import PED_LENGTH_M, PED_WIDTH_M, WAIT


def _expected_rows(env: SimEnv, radius_m: float) -> np.ndarray:
    """Every NPC vehicle and pedestrian within ``radius_m`` of the ego, as documented rows."""
    w = env.world
    tr, pd = w.traffic, w.pedestrians
    rows = [
        [*tr.xy[i], tr.yaw[i], tr.length[i], tr.width[i], tr.v[i], ACTOR_KIND["vehicle"]] for i in range(tr.n)
    ]
    rows += [
        [*pd.xy[i], pd.yaw[i], PED_LENGTH_M, PED_WIDTH_M, 0.0 if pd.mode[i] == WAIT else pd.speed[i], 2]
        for i in range(pd.n)
    ]
    rows = np.array(rows, dtype=float).reshape(-1, 7)
    dist = np.hypot(rows[:, 0] - w.ego.x, rows[:, 1] - w.ego.y)
    return rows[dist <= radius_m]


@pytest.fixture(scope="module")
def env() -> SimEnv:
    env = SimEnv("town01", 0, 0, render=False)
    obs = env.reset()
    expert = Expert(env, noise_std=0.0)
    for _ in range(40):  # let traffic and pedestrians move (and some walk, some wait)
        obs, _ = env.step(expert.act(obs))
    return env


def test_columns_and_kinds_are_the_documented_ones() -> None:
    assert ACTOR_COLUMNS == ("x_m", "y_m", "yaw_rad", "length_m", "width_m", "speed_mps", "kind")
    assert ACTOR_KIND == {"none": 0, "vehicle": 1, "pedestrian": 2}


@pytest.mark.parametrize(
    ("max_actors", "radius_m", "cut"),
    [(48, 60.0, False), (5, 60.0, True), (48, 25.0, False), (48, 1e4, True), (200, 1e4, False)],
)
def test_actor_boxes_are_the_nearest_actors_first_with_the_documented_columns(
    env: SimEnv, max_actors: int, radius_m: float, cut: bool
) -> None:
    boxes = env.actor_boxes(max_actors=max_actors, radius_m=radius_m)
    assert boxes.shape == (max_actors, 7) and boxes.dtype == np.float32
    expected = _expected_rows(env, radius_m)
    n = min(len(expected), max_actors)
    assert n >= 1  # the scene has actors near the ego
    assert (len(expected) > max_actors) == cut  # where it is cut, the nearest max_actors are kept
    real = boxes[boxes[:, 6] > 0]
    assert len(real) == n and (boxes[:n, 6] > 0).all()
    assert not boxes[n:].any()  # padding rows are zeros (kind 0)
    # nearest first
    dist = np.hypot(real[:, 0] - env.world.ego.x, real[:, 1] - env.world.ego.y)
    assert np.all(np.diff(dist) >= -1e-3) and dist.max() <= radius_m + 1e-3
    # the n nearest of the world's actors, each row exactly one of them
    order = np.argsort(
        np.hypot(expected[:, 0] - env.world.ego.x, expected[:, 1] - env.world.ego.y), kind="stable"
    )
    np.testing.assert_allclose(real, expected[order[:n]].astype(np.float32), rtol=1e-6, atol=1e-4)


def test_both_kinds_and_pedestrian_boxes(env: SimEnv) -> None:
    boxes = env.actor_boxes(max_actors=400, radius_m=1e4)
    vehicles, peds = boxes[boxes[:, 6] == 1], boxes[boxes[:, 6] == 2]
    assert len(vehicles) == env.world.traffic.n and len(peds) == env.world.pedestrians.n
    assert len(vehicles) > 0 and len(peds) > 0
    np.testing.assert_allclose(peds[:, 3:5], [[PED_LENGTH_M, PED_WIDTH_M]] * len(peds), atol=1e-6)
    assert (vehicles[:, 3] > 3.0).all() and (vehicles[:, 4] > 1.0).all()  # car-sized
    # a waiting pedestrian's speed is 0 (its walking speed is kept for when it walks on)
    pd = env.world.pedestrians
    mode = pd.mode.copy()
    try:
        pd.mode[0] = WAIT
        assert pd.speed[0] > 0.0
        waiting = env.actor_boxes(max_actors=400, radius_m=1e4)
    finally:
        pd.mode[:] = mode
    row = np.flatnonzero((waiting[:, 6] == 2) & np.all(np.abs(waiting[:, :2] - pd.xy[0]) < 1e-3, axis=1))
    assert len(row) == 1 and waiting[row[0], 5] == 0.0
    walking = np.flatnonzero((peds[:, 6] == 2) & np.all(np.abs(peds[:, :2] - pd.xy[0]) < 1e-3, axis=1))
    assert peds[walking[0], 5] == pytest.approx(pd.speed[0])


def test_collect_stores_the_actor_boxes_of_each_observed_step() -> None:
    arrays, meta = collect_episode("town01", 3, images=False, max_steps=12)
    actors = arrays["actors"]
    assert actors.shape == (meta["steps"], 48, 7) == (12, 48, 7) and actors.dtype == np.float32
    assert (actors[0, :, 6] == 1).any()
    # the same drive again (the expert without noise, as collect drives): step t's boxes are
    # those of the world that observation t saw, before its command was applied
    env = SimEnv("town01", 3, 3, render=False, max_steps=12)
    obs = env.reset()
    expert = Expert(env, noise_std=0.0)
    for t in range(meta["steps"]):
        np.testing.assert_array_equal(actors[t], env.actor_boxes(), err_msg=f"step {t}")
        np.testing.assert_allclose(arrays["ego_states"][t], obs.ego.as_array())
        obs, info = env.step(expert.act(obs))
    assert info.done
    assert not np.array_equal(actors[0], actors[-1])  # the boxes move with the traffic
