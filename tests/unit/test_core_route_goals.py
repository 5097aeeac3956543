"""Route goals: the speed ramp and its arc length, stops, lateral offsets, the Gaussian prior."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import norm

from services.core.route_goals import route_goals
from services.core.types import EgoState, Route

STRAIGHT = Route(np.column_stack([np.arange(0.0, 80.0, 2.0), np.zeros(40)]))


@pytest.mark.parametrize(
    ("v0", "target", "v_goal"),
    [
        (4.0, 10.0, 8.0),  # accelerating, capped at a T = 4 m/s
        (4.0, 6.0, 6.0),  # reaches the target within the horizon
        (12.0, 2.0, 6.0),  # braking, capped at b T = 6 m/s
        (12.0, 9.0, 9.0),
        (2.0, 0.0, 0.0),  # a stop
        (-1.0, 3.0, 3.0),  # a negative speed counts as standing still
    ],
)
def test_speed_and_arc_length_follow_the_linear_ramp(v0: float, target: float, v_goal: float) -> None:
    horizon = 2.0
    g = route_goals(
        EgoState(0.0, 0.0, v0, 0.0),
        STRAIGHT,
        target,
        horizon,
        lateral_offsets_m=(0.0,),
        speed_factors=(1.0, 0.75, 0.0),
        accel_mps2=2.0,
        decel_mps2=3.0,
    )
    start = max(v0, 0.0)
    speeds = [v_goal, 0.75 * v_goal, 0.0]
    np.testing.assert_allclose(g.frenet[:, 2], speeds)
    np.testing.assert_allclose(g.frenet[:, 0], [horizon * (start + v) / 2.0 for v in speeds])
    np.testing.assert_allclose(g.frenet[:, 3], 0.0)
    # f = 0 is a stop within the horizon: zero final speed, the braking distance of the ramp
    assert g.frenet[2, 2] == 0.0 and g.frenet[2, 0] == pytest.approx(horizon * start / 2.0)


def test_lateral_offsets_and_cartesian_goals_on_the_route() -> None:
    offsets = (0.0, -0.5, 0.5, -1.0, 1.0)
    g = route_goals(EgoState(0.0, 0.0, 6.0, 0.0), STRAIGHT, 6.0, 2.0, lateral_offsets_m=offsets)
    assert len(g) == 10 and g.frenet.shape == (10, 4) and g.cartesian.shape == (10, 4)
    # speed-factor major, lateral offset minor
    np.testing.assert_allclose(g.frenet[:, 1], list(offsets) * 2)
    np.testing.assert_allclose(g.frenet[:, 2], [6.0] * 5 + [4.5] * 5)
    np.testing.assert_allclose(g.frenet[:, 0], [12.0] * 5 + [10.5] * 5)
    # the straight route along +x: x = s, y = d (+y left), heading and speed of the goal
    np.testing.assert_allclose(g.cartesian[:, 0], g.frenet[:, 0], atol=1e-6)
    np.testing.assert_allclose(g.cartesian[:, 1], g.frenet[:, 1], atol=1e-6)
    np.testing.assert_allclose(g.cartesian[:, 2], g.frenet[:, 2])
    np.testing.assert_allclose(g.cartesian[:, 3], 0.0, atol=1e-6)


def test_goals_follow_a_route_heading_north() -> None:
    north = Route(np.column_stack([np.full(30, 5.0), np.arange(0.0, 60.0, 2.0)]))
    g = route_goals(
        EgoState(5.0, 0.0, 5.0, math.pi / 2), north, 5.0, 2.0, lateral_offsets_m=(1.0,), speed_factors=(1.0,)
    )
    # 10 m along the route, 1 m to its left (-x when heading north)
    np.testing.assert_allclose(g.cartesian[0, :2], [4.0, 10.0], atol=1e-6)
    assert g.cartesian[0, 3] == pytest.approx(math.pi / 2, abs=1e-6)


def test_log_prob_is_the_stated_independent_gaussian_prior() -> None:
    offsets, factors = (0.0, -0.7, 1.3), (1.0, 0.6, 0.0)
    sd, sv = 0.4, 1.5
    g = route_goals(
        EgoState(0.0, 0.0, 5.0, 0.0),
        STRAIGHT,
        9.0,
        2.0,
        lateral_offsets_m=offsets,
        speed_factors=factors,
        lateral_sigma_m=sd,
        speed_sigma_mps=sv,
    )
    v_goal = 9.0
    expected = [
        norm.logpdf(d, 0.0, sd) + norm.logpdf(f * v_goal, v_goal, sv) for f in factors for d in offsets
    ]
    np.testing.assert_allclose(g.log_prob, expected, rtol=1e-12)
    assert int(np.argmax(g.log_prob)) == 0  # the nominal goal is the most likely


def test_harness_remote_reexports_the_same_function() -> None:
    from clients.harness import remote

    assert remote.route_goals is route_goals
