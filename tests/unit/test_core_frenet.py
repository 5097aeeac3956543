"""Full-state Frenet transforms: round trips, angle wrapping, shapes, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.core.frenet import frenet_to_states, states_to_frenet
from services.core.spline import CubicSplinePath
from services.core.types import wrap_angle

SETTINGS = settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _route(seed: int, n_points: int) -> CubicSplinePath:
    """A route with waypoints 2-4 m apart turning by less than 0.9 pi in total."""
    rng = np.random.default_rng(seed)
    dh = rng.uniform(-1.0, 1.0, n_points - 1)
    dh *= 0.9 * np.pi / max(np.abs(dh).sum(), 1e-9) * rng.uniform(0.0, 1.0)
    heading = rng.uniform(-np.pi, np.pi) + np.cumsum(dh)
    steps = rng.uniform(2.0, 4.0, n_points - 1)[:, None] * np.stack(
        [np.cos(heading), np.sin(heading)], axis=1
    )
    return CubicSplinePath(
        np.concatenate([[[0.0, 0.0]], np.cumsum(steps, axis=0)]) + rng.uniform(-500, 500, 2)
    )


def _angle_diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs(np.asarray(wrap_angle(np.asarray(a) - np.asarray(b))))


@SETTINGS
@given(seed=st.integers(0, 10_000), n_points=st.integers(2, 25), k=st.integers(1, 64))
def test_frenet_cartesian_frenet_round_trip(seed: int, n_points: int, k: int) -> None:
    """Frenet -> world -> Frenet is exact in the validity domain: |d| < reach, s on the route or rays."""
    path = _route(seed, n_points)
    rng = np.random.default_rng(seed + 1)
    frenet = np.stack(
        [
            rng.uniform(-5.0, path.length_m + 5.0, k),
            rng.uniform(-0.9, 0.9, k) * min(path.reach_m, 5.0),
            rng.uniform(0.0, 20.0, k),
            rng.uniform(-np.pi, np.pi, k),
        ],
        axis=-1,
    )
    back = states_to_frenet(path, frenet_to_states(path, frenet))
    np.testing.assert_allclose(back[:, :3], frenet[:, :3], atol=1e-6)
    assert np.all(_angle_diff(back[:, 3], frenet[:, 3]) < 1e-9)


@SETTINGS
@given(seed=st.integers(0, 10_000), n_points=st.integers(2, 25))
def test_cartesian_frenet_cartesian_round_trip(seed: int, n_points: int) -> None:
    """World -> Frenet -> world is exact for any state, even far from the route."""
    path = _route(seed, n_points)
    rng = np.random.default_rng(seed + 2)
    xy = path.position(rng.uniform(-10.0, path.length_m + 10.0, 50)) + rng.normal(0.0, 8.0, (50, 2))
    states = np.concatenate(
        [xy, rng.uniform(0, 20, (50, 1)), rng.uniform(-4 * np.pi, 4 * np.pi, (50, 1))], axis=1
    )
    back = frenet_to_states(path, states_to_frenet(path, states))
    np.testing.assert_allclose(back[:, :3], states[:, :3], atol=1e-6)
    assert np.all(_angle_diff(back[:, 3], states[:, 3]) < 1e-9)
    assert np.all(np.abs(back[:, 3]) <= np.pi)  # yaw comes back wrapped


def test_known_values_on_a_straight_route_and_wrapping() -> None:
    path = CubicSplinePath([[0.0, 0.0], [0.0, 10.0]])  # heading north, pi/2
    state = np.array([-2.0, 3.0, 7.5, np.pi / 2 + 0.2])  # 2 m west = left of a northbound route
    np.testing.assert_allclose(states_to_frenet(path, state), [3.0, 2.0, 7.5, 0.2], atol=1e-9)
    # dyaw is wrapped into (-pi, pi]: heading south relative to a north route is +pi
    south = states_to_frenet(path, np.array([0.0, 5.0, 1.0, -np.pi / 2]))
    assert south[3] == pytest.approx(np.pi, abs=1e-12)
    # yaw = wrap(heading + dyaw)
    world = frenet_to_states(path, np.array([4.0, -1.0, 2.0, 3.0]))
    np.testing.assert_allclose(world[:3], [1.0, 4.0, 2.0], atol=1e-9)
    assert world[3] == pytest.approx(wrap_angle(np.pi / 2 + 3.0), abs=1e-12)
    # past the end: s > L on the extension ray
    beyond = states_to_frenet(path, np.array([0.5, 25.0, 3.0, np.pi / 2]))
    np.testing.assert_allclose(beyond, [25.0, -0.5, 3.0, 0.0], atol=1e-9)


def test_shapes_are_preserved() -> None:
    path = CubicSplinePath([[0.0, 0.0], [10.0, 0.0], [20.0, 5.0], [25.0, 15.0]])
    rng = np.random.default_rng(0)
    states = np.concatenate([rng.uniform(0, 20, (8, 40, 2)), rng.uniform(0, 10, (8, 40, 2))], axis=-1)
    frenet = states_to_frenet(path, states)
    assert frenet.shape == (8, 40, 4)
    assert frenet_to_states(path, frenet).shape == (8, 40, 4)
    single = states_to_frenet(path, states[3, 7])
    assert single.shape == (4,)
    np.testing.assert_array_equal(single, frenet[3, 7])
    assert states_to_frenet(path, np.zeros((0, 4))).shape == (0, 4)


def test_non_finite_positions_give_nan() -> None:
    path = CubicSplinePath([[0.0, 0.0], [10.0, 0.0]])
    out = states_to_frenet(path, np.array([[np.nan, 0.0, 1.0, 0.0], [1.0, 1.0, 1.0, 0.0]]))
    assert np.all(np.isnan(out[0, [0, 1, 3]])) and out[0, 2] == 1.0
    assert np.all(np.isfinite(out[1]))


@pytest.mark.parametrize("bad", [np.zeros(3), np.zeros((5, 2)), math.pi])
def test_bad_shapes_are_rejected(bad: object) -> None:
    path = CubicSplinePath([[0.0, 0.0], [10.0, 0.0]])
    with pytest.raises(ValueError, match=r"\(\.\.\., 4\)"):
        states_to_frenet(path, bad)
    with pytest.raises(ValueError, match=r"\(\.\.\., 4\)"):
        frenet_to_states(path, bad)
