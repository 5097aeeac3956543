"""SimEnv API: observations, determinism, scene description, privileged state."""

from __future__ import annotations

import numpy as np
import pytest

from clients.sim.env import DEFAULT_CAMERA, SimEnv
from clients.sim.expert import Expert
from services.core.types import NormalisedControl


def rollout(
    suite: str, route: int, seed: int, steps: int, noise: float = 0.1
) -> tuple[np.ndarray, np.ndarray]:
    env = SimEnv(suite, route, seed, render=False)
    obs = env.reset()
    expert = Expert(env, noise_std=noise, seed=5)
    ego, npc = [], []
    for _ in range(steps):
        obs, info = env.step(expert.act(obs))
        ego.append(obs.ego.as_array())
        npc.append(env.world.traffic.xy.copy())
        if info.done:
            break
    return np.array(ego), np.array(npc)


def test_same_episode_and_controls_give_identical_trajectories():
    a = rollout("roundabouts", 1, 3, 150)
    b = rollout("roundabouts", 1, 3, 150)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    c = rollout("roundabouts", 1, 4, 150)
    assert c[1].shape != a[1].shape or not np.allclose(c[1], a[1])  # another seed, other traffic


def test_observation_contents():
    env = SimEnv("hills", 1, 0, render=False, history=10)
    obs = env.reset()
    assert obs.step == 0 and obs.sim_time_s == 0.0 and obs.image is None
    assert obs.last_control is None  # nothing applied yet
    assert obs.camera == DEFAULT_CAMERA
    assert obs.ego_history.shape == (10, 4) and np.allclose(obs.ego_history, obs.ego.as_array())
    for k in range(30):
        command = NormalisedControl(0.6, 0.0, 0.01 * k)
        obs, info = env.step(command)
        assert obs.last_control == command  # the command that led to this state
    assert env.reset().last_control is None
    for _ in range(30):
        obs, info = env.step(NormalisedControl(0.6, 0.0, 0.0))
    assert obs.step == 30 and obs.sim_time_s == pytest.approx(1.5)
    assert np.allclose(obs.ego_history[-1], obs.ego.as_array())
    assert np.all(np.diff(obs.ego_history[:, 2]) >= 0.0)  # accelerating from rest
    wps = obs.waypoints_xy_m
    assert wps.shape == (20, 2)
    assert np.allclose(np.linalg.norm(np.diff(wps, axis=0), axis=1), 2.0, atol=0.05)
    assert np.linalg.norm(wps[0] - [obs.ego.x_m, obs.ego.y_m]) < 0.5
    assert obs.route.waypoints_xy_m.shape == (20, 2)
    assert 3.0 < obs.target_speed_mps <= 9.0
    assert obs.ego_z_m != 0.0  # hills
    assert info.route_progress > 0.0 and info.distance_m > 0.0


def test_scene_description_for_the_renderer():
    env = SimEnv("hills", 2, 1, render=False)
    env.reset()
    sd = env.scene_description()
    w = env.world
    g = sd.ground
    assert g.rgb.dtype == np.uint8 and g.rgb.ndim == 3 and g.resolution_m == pytest.approx(0.1)
    x0, y0, x1, y1 = w.town.bounds
    assert (
        g.rgb.shape[1] * g.resolution_m >= x1 - x0 - 1e-6
        and g.rgb.shape[0] * g.resolution_m >= y1 - y0 - 1e-6
    )
    assert g.elevation_m is not None and g.elevation_m.shape[1] * g.elevation_resolution_m >= x1 - x0 - 1e-6
    # The asphalt under the ego is darker than the grass far away.
    j, i = int((w.ego.x - x0) / g.resolution_m), int((w.ego.y - y0) / g.resolution_m)
    assert g.rgb[i, j].mean() < 90
    assert len(sd.boxes) == w.traffic.n + w.pedestrians.n
    assert np.all(sd.boxes.sizes_lwh_m > 0) and sd.boxes.colors_rgb.dtype == np.uint8
    z_ground = float(w.town.terrain.height(w.ego.x, w.ego.y))
    assert sd.camera_pose.z_m == pytest.approx(z_ground + DEFAULT_CAMERA.mount_z_m, abs=0.2)
    assert sd.weather.name in ("clear_noon", "overcast", "wet_sunset", "night")
    assert SimEnv("town01", 0, 0, render=False).reset() is not None
    flat = SimEnv("town01", 0, 0, render=False)
    flat.reset()
    assert flat.scene_description().ground.elevation_m is None


def test_privileged_state_for_the_expert():
    env = SimEnv("busy_town", 0, 0, render=False)
    env.reset()
    pv = env.privileged()
    assert pv.route_lanes[0] == pv.route.lanes[0]
    assert pv.traffic.n >= 95 and pv.actuation.max_steer_rad > 0.55
    assert pv.route_s_m == pytest.approx(0.0, abs=0.5)
    with pytest.raises(RuntimeError):
        SimEnv("busy_town", 0, 0, render=False).step(NormalisedControl(0.0, 0.0, 0.0))
    with pytest.raises(KeyError):
        SimEnv("nowhere", 0, 0)


def test_render_true_gives_camera_images():
    pytest.importorskip("numba")
    env = SimEnv("town01", 0, 0, render=True)
    obs = env.reset()
    assert (
        obs.image.shape == (DEFAULT_CAMERA.height_px, DEFAULT_CAMERA.width_px, 3)
        and obs.image.dtype == np.uint8
    )
    obs, _ = env.step(NormalisedControl(0.5, 0.0, 0.0))
    assert obs.image.std() > 5.0  # road, sky and grass, not a blank frame
