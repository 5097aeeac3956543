"""CubicSplinePath: arc-length parameterisation, geometry, extrapolation, closest-point projection."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from services.core.spline import CubicSplinePath

SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _smooth_route(seed: int, n_points: int, max_turn_rad: float, offset: float = 0.0) -> np.ndarray:
    """Waypoints 1.5-4 m apart whose heading changes by at most ``max_turn_rad`` in total."""
    rng = np.random.default_rng(seed)
    steps = rng.uniform(1.5, 4.0, n_points - 1)
    dh = rng.uniform(-1.0, 1.0, n_points - 1)
    dh *= max_turn_rad / max(np.abs(dh).sum(), 1e-9) * rng.uniform(0.0, 1.0)
    heading = rng.uniform(-np.pi, np.pi) + np.cumsum(dh)
    pts = np.cumsum(steps[:, None] * np.stack([np.cos(heading), np.sin(heading)], axis=1), axis=0)
    return np.concatenate([[[0.0, 0.0]], pts]) + offset


def _hairpin(radius_m: float, straight_m: float) -> np.ndarray:
    """Straight east at y=-R, a half circle of radius R, straight west at y=+R (waypoints ~2 m apart)."""
    n_arc = max(3, math.ceil(math.pi * radius_m / 2.0) + 1)
    th = np.linspace(-np.pi / 2, np.pi / 2, n_arc)
    n_straight = max(2, math.ceil(straight_m / 2.0) + 1)
    xs = np.linspace(0.0, straight_m, n_straight)
    lower = np.stack([xs, np.full_like(xs, -radius_m)], axis=1)[:-1]
    arc = np.stack([straight_m + radius_m * np.cos(th), radius_m * np.sin(th)], axis=1)
    upper = np.stack([xs[::-1], np.full_like(xs, radius_m)], axis=1)[1:]
    return np.concatenate([lower, arc, upper])


def _brute_distance(
    path: CubicSplinePath, xy: np.ndarray, margin_m: float = 60.0
) -> tuple[np.ndarray, np.ndarray]:
    """Distance of each point to the extended path by dense sampling: ``(coarse, fine)``.

    ``coarse`` samples every 1 cm (within 5 mm of the exact distance); ``fine`` resamples every
    10 um around the best coarse sample. Both are upper bounds of the exact distance.
    """
    s = np.arange(-margin_m, path.length_m + margin_m, 0.01)
    samples = path.position(s)
    coarse, fine = [], []
    for p in xy:
        dist = np.linalg.norm(samples - p, axis=1)
        k = int(np.argmin(dist))
        local = path.position(np.linspace(s[k] - 0.01, s[k] + 0.01, 2001))
        coarse.append(dist[k])
        fine.append(np.min(np.linalg.norm(local - p, axis=1)))
    return np.array(coarse), np.array(fine)


def test_two_points_is_a_straight_line() -> None:
    path = CubicSplinePath([[1.0, 2.0], [4.0, 6.0]])
    assert path.length_m == pytest.approx(5.0, abs=1e-12)
    s = np.array([-2.0, 0.0, 2.5, 5.0, 7.0])
    expected = np.array([1.0, 2.0]) + s[:, None] * np.array([0.6, 0.8])
    np.testing.assert_allclose(path.position(s), expected, atol=1e-12)
    np.testing.assert_allclose(path.heading(s), math.atan2(0.8, 0.6), atol=1e-12)
    np.testing.assert_allclose(path.curvature(s), 0.0, atol=1e-12)
    # left of the direction of travel is positive d
    s_out, d_out = path.to_frenet(
        np.array([1.0, 2.0]) + 3.0 * np.array([0.6, 0.8]) + 2.0 * np.array([-0.8, 0.6])
    )
    assert float(s_out) == pytest.approx(3.0, abs=1e-9)
    assert float(d_out) == pytest.approx(2.0, abs=1e-9)


@SETTINGS
@given(seed=st.integers(0, 10_000), n_points=st.integers(2, 40))
def test_unit_speed_and_length(seed: int, n_points: int) -> None:
    """|dr/ds| = 1 along the route, so s is arc length; the length matches a fine polyline."""
    path = CubicSplinePath(_smooth_route(seed, n_points, max_turn_rad=3.0, offset=250.0))
    s = np.linspace(0.0, path.length_m, 4001)
    ds = 1e-6
    speed = np.linalg.norm(path.position(s + ds) - path.position(s - ds), axis=-1) / (2 * ds)
    assert np.max(np.abs(speed - 1.0)) < 1e-4
    fine = path.position(np.linspace(0.0, path.length_m, 20001))
    polyline = np.sum(np.linalg.norm(np.diff(fine, axis=0), axis=1))
    assert polyline == pytest.approx(path.length_m, rel=1e-6)
    # the path interpolates its waypoints
    s_wp, d_wp = path.to_frenet(path.waypoints_xy_m)
    np.testing.assert_allclose(d_wp, 0.0, atol=1e-9)
    assert s_wp[0] == pytest.approx(0.0, abs=1e-9) and s_wp[-1] == pytest.approx(path.length_m, abs=1e-9)


@pytest.mark.parametrize("radius", [5.0, 12.0, 40.0])
def test_circle_arc_length_heading_curvature(radius: float) -> None:
    """Waypoints every ~0.5 m on a 270 deg arc: the spline is the circle to ~1e-6 relative."""
    sweep = 1.5 * np.pi
    th = np.linspace(0.0, sweep, math.ceil(radius * sweep / 0.5) + 1)
    pts = radius * np.stack([np.cos(th), np.sin(th)], axis=1) + np.array([300.0, -40.0])
    path = CubicSplinePath(pts)
    assert path.length_m == pytest.approx(radius * sweep, rel=1e-6)
    s = np.linspace(0.1, 0.9, 50) * path.length_m
    # s is arc length: the point at s sits at angle s / R
    np.testing.assert_allclose(
        path.position(s),
        np.array([300.0, -40.0]) + radius * np.stack([np.cos(s / radius), np.sin(s / radius)], axis=1),
        atol=1e-5 * radius,
    )
    # heading of a counter-clockwise circle: angle + pi/2; curvature +1/R (turning left)
    heading_err = np.angle(np.exp(1j * (path.heading(s) - (s / radius + np.pi / 2))))
    assert np.max(np.abs(heading_err)) < 1e-5
    np.testing.assert_allclose(path.curvature(s), 1.0 / radius, rtol=1e-3)
    # mirrored (clockwise) route turns right: negative curvature
    mirrored = CubicSplinePath(pts * np.array([1.0, -1.0]))
    np.testing.assert_allclose(mirrored.curvature(s), -1.0 / radius, rtol=1e-3)
    assert path.max_abs_curvature_per_m == pytest.approx(1.0 / radius, rel=2e-2)


@SETTINGS
@given(
    seed=st.integers(0, 10_000),
    n_points=st.integers(2, 30),
    s_frac=st.lists(st.floats(-0.2, 1.2), min_size=1, max_size=30),
    d_frac=st.lists(st.floats(-0.9, 0.9), min_size=1, max_size=30),
)
def test_frenet_to_cartesian_to_frenet(
    seed: int, n_points: int, s_frac: list[float], d_frac: list[float]
) -> None:
    """(s, d) -> p -> (s, d) for |d| within the reach, on routes that turn by less than pi."""
    path = CubicSplinePath(_smooth_route(seed, n_points, max_turn_rad=0.9 * np.pi, offset=-1000.0))
    # The spline can turn by more than its polyline; when its end rays cross, no lateral band is
    # certified unique (reach 0) and there is nothing to round-trip.
    assume(path.reach_m > 1e-3)
    k = min(len(s_frac), len(d_frac))
    s = np.array(s_frac[:k]) * path.length_m
    d = np.array(d_frac[:k]) * min(path.reach_m, 6.0)
    s_back, d_back = path.to_frenet(path.from_frenet(s, d))
    np.testing.assert_allclose(s_back, s, atol=1e-6)
    np.testing.assert_allclose(d_back, d, atol=1e-6)


@SETTINGS
@given(seed=st.integers(0, 10_000), n_points=st.integers(2, 30), hairpin=st.booleans())
def test_cartesian_to_frenet_to_cartesian(seed: int, n_points: int, hairpin: bool) -> None:
    """p -> (s, d) -> p for any point, and |d| is the distance to the closest point."""
    rng = np.random.default_rng(seed)
    pts = (
        _hairpin(rng.uniform(3.0, 15.0), rng.uniform(0.0, 30.0))
        if hairpin
        else _smooth_route(seed, n_points, 5.0)
    )
    path = CubicSplinePath(pts)
    xy = path.position(rng.uniform(-10.0, path.length_m + 10.0, 200)) + rng.normal(0.0, 5.0, (200, 2))
    s, d = path.to_frenet(xy)
    np.testing.assert_allclose(path.from_frenet(s, d), xy, atol=1e-6)
    np.testing.assert_allclose(np.abs(d), np.linalg.norm(path.position(s) - xy, axis=-1), atol=1e-6)


@pytest.mark.parametrize(("radius", "straight"), [(4.0, 10.0), (8.0, 25.0), (15.0, 5.0)])
def test_hairpin_projection_is_the_global_closest_point(radius: float, straight: float) -> None:
    path = CubicSplinePath(_hairpin(radius, straight))
    rng = np.random.default_rng(int(radius))
    # points all over the hairpin, its inside, and beyond both ends
    xy = np.concatenate(
        [
            rng.uniform([-15.0, -radius - 6.0], [straight + radius + 6.0, radius + 6.0], (150, 2)),
            rng.uniform([-30.0, -1.0], [0.0, 1.0], (20, 2)) * np.array([1.0, radius]),  # between the rays
        ]
    )
    s, _ = path.to_frenet(xy)
    coarse, fine = _brute_distance(path, xy)
    ours = np.linalg.norm(path.position(s) - xy, axis=-1)
    assert np.all(ours <= fine + 1e-9)  # never farther than any sampled point
    assert np.all(ours >= coarse - 5e-3)  # and not closer than possible
    assert np.median(fine - ours) < 1e-8  # the fine brute force mostly reaches the same point
    # a point just inside the upper branch is attributed to it (s past the turn), not the lower one
    s_up, d_up = path.to_frenet(np.array([straight / 2.0, radius - 1.0]))
    assert float(s_up) > straight + math.pi * radius - 1e-6
    # the upper branch heads west, so the inside is on its left (the spline rings by a few mm)
    assert float(d_up) == pytest.approx(1.0, abs=1e-2)


def _spiral(turn_per_step_rad: float, n_points: int) -> np.ndarray:
    """Waypoints 2 m apart turning at a constant rate: loops over itself for long routes."""
    heading = np.cumsum(np.full(n_points - 1, turn_per_step_rad))
    steps = 2.0 * np.stack([np.cos(heading), np.sin(heading)], axis=1)
    return np.concatenate([[[0.0, 0.0]], np.cumsum(steps, axis=0)])


@pytest.mark.parametrize(
    "waypoints",
    [
        pytest.param(_spiral(0.3, 30), id="loop"),
        pytest.param(_spiral(0.45, 20), id="tight-loop"),
        pytest.param(np.cumsum(np.random.default_rng(4).normal(0.0, 5.0, (10, 2)), axis=0), id="zigzag-a"),
        pytest.param(np.cumsum(np.random.default_rng(9).normal(0.0, 5.0, (6, 2)), axis=0), id="zigzag-b"),
    ],
)
def test_self_overlapping_routes_projection_is_the_global_closest_point(waypoints: np.ndarray) -> None:
    path = CubicSplinePath(waypoints)
    rng = np.random.default_rng(1)
    xy = path.position(rng.uniform(-10.0, path.length_m + 10.0, 200)) + rng.normal(0.0, 4.0, (200, 2))
    s, _ = path.to_frenet(xy)
    coarse, fine = _brute_distance(path, xy)
    ours = np.linalg.norm(path.position(s) - xy, axis=-1)
    assert np.all(ours <= fine + 1e-9)
    assert np.all(ours >= coarse - 5e-3)


def test_reach_bounds() -> None:
    straight = CubicSplinePath([[0.0, 0.0], [10.0, 0.0]])
    assert straight.reach_m == math.inf
    curvy = CubicSplinePath(_smooth_route(11, 20, max_turn_rad=2.0))
    assert 0.0 < curvy.reach_m <= 1.0 / curvy.max_abs_curvature_per_m
    hairpin = CubicSplinePath(_hairpin(6.0, 20.0))
    assert 0.0 < hairpin.reach_m <= 6.0 * 1.01  # limited by the radius and by the 12 m gap / 2
    assert CubicSplinePath(_spiral(0.3, 30)).reach_m == 0.0  # crosses itself


def test_extrapolation_beyond_both_ends() -> None:
    pts = _smooth_route(3, 12, max_turn_rad=1.5)
    path = CubicSplinePath(pts)
    length = path.length_m
    for end, sign in ((0.0, -1.0), (length, 1.0)):
        t = path.tangent(end)
        base = path.position(end)
        e = np.array([0.5, 3.0, 40.0])
        np.testing.assert_allclose(path.position(end + sign * e), base + sign * e[:, None] * t, atol=1e-9)
        np.testing.assert_allclose(path.heading(end + sign * e), path.heading(end), atol=1e-12)
        np.testing.assert_allclose(path.curvature(end + sign * e), 0.0)
        # a goal 20 m past the end, 1.5 m to the left, projects back onto the ray
        goal = base + sign * 20.0 * t + 1.5 * np.array([-t[1], t[0]])
        s_goal, d_goal = path.to_frenet(goal)
        assert float(s_goal) == pytest.approx(end + sign * 20.0, abs=1e-6)
        assert float(d_goal) == pytest.approx(1.5, abs=1e-6)


def test_vectorised_shapes_and_batch_independence() -> None:
    path = CubicSplinePath(_smooth_route(7, 20, max_turn_rad=2.0))
    rng = np.random.default_rng(0)
    xy = path.position(rng.uniform(0, path.length_m, (3, 5))) + rng.normal(0, 2.0, (3, 5, 2))
    s, d = path.to_frenet(xy)
    assert s.shape == (3, 5) and d.shape == (3, 5)
    s1, d1 = path.to_frenet(xy[1, 2])
    assert s1.shape == () and float(s1) == s[1, 2] and float(d1) == d[1, 2]
    assert path.position(s).shape == (3, 5, 2)
    assert path.heading(s).shape == (3, 5) and path.curvature(s).shape == (3, 5)
    assert path.from_frenet(s, 0.0).shape == (3, 5, 2)
    empty_s, empty_d = path.to_frenet(np.zeros((0, 2)))
    assert empty_s.shape == (0,) and empty_d.shape == (0,)
    np.testing.assert_array_equal(path.local_coordinates(xy)[0], s)
    np.testing.assert_array_equal(path.position_lateral(s, d), path.from_frenet(s, d))


def test_non_finite_points_give_nan() -> None:
    path = CubicSplinePath([[0.0, 0.0], [10.0, 0.0], [20.0, 5.0]])
    s, d = path.to_frenet(np.array([[np.nan, 1.0], [5.0, 1.0], [np.inf, 0.0]]))
    assert np.isnan(s[0]) and np.isnan(d[0]) and np.isnan(s[2]) and np.isnan(d[2])
    assert np.isfinite(s[1]) and np.isfinite(d[1])


@pytest.mark.parametrize(
    ("waypoints", "message"),
    [
        ([[0.0, 0.0]], "at least 2"),
        ([[1.0, 1.0], [1.0, 1.0], [1.0, 1.0]], "at least 2"),
        ([[0.0, 0.0], [np.nan, 1.0]], "finite"),
        ([[0.0, 0.0], [np.inf, 1.0]], "finite"),
        ([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]], "shape"),
        ([0.0, 1.0, 2.0], "shape"),
        ([["a", "b"], ["c", "d"]], "numeric"),
        ([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0]], "doubles back"),
    ],
)
def test_bad_waypoints_are_rejected(waypoints: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        CubicSplinePath(waypoints)


def test_bad_options_and_query_shapes_are_rejected() -> None:
    with pytest.raises(ValueError, match="knot_spacing_m"):
        CubicSplinePath([[0.0, 0.0], [1.0, 0.0]], knot_spacing_m=0.0)
    with pytest.raises(ValueError, match="bc_type"):
        CubicSplinePath([[0.0, 0.0], [1.0, 0.0]], bc_type="periodic")
    path = CubicSplinePath([[0.0, 0.0], [1.0, 0.0]])
    with pytest.raises(ValueError, match=r"\(\.\.\., 2\)"):
        path.to_frenet(np.zeros(3))


def test_consecutive_duplicates_are_dropped() -> None:
    pts = [[0.0, 0.0], [5.0, 0.0], [5.0, 0.0], [10.0, 2.0]]
    path = CubicSplinePath(pts)
    assert path.waypoints_xy_m.shape == (3, 2)
    reference = CubicSplinePath([[0.0, 0.0], [5.0, 0.0], [10.0, 2.0]])
    assert path.length_m == reference.length_m


def test_frame_is_position_and_tangent_in_one_evaluation() -> None:
    path = CubicSplinePath([[0.0, 0.0], [5.0, 0.0], [10.0, 2.0], [14.0, 6.0]])
    s = np.linspace(-2.0, path.length_m + 3.0, 57).reshape(3, 19)  # beyond both ends too
    position, tangent = path.frame(s)
    np.testing.assert_array_equal(position, path.position(s))
    np.testing.assert_array_equal(tangent, path.tangent(s))


@pytest.mark.parametrize("n_points", [2, 3, 4, 7, 40])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_spline_fit_equals_scipys_cubic_spline(n_points: int, seed: int) -> None:
    """``_fit_cubic`` (the route spline's own tridiagonal fit) against
    ``scipy.interpolate.CubicSpline`` (the independent reference) for every end condition the
    path uses: not-a-knot, natural, clamped slopes and mixtures; values and first derivatives
    inside and beyond the knots (the end pieces extrapolate)."""
    from scipy.interpolate import CubicSpline

    from services.core.spline import _eval_cubic, _fit_cubic

    rng = np.random.default_rng(seed)
    x = np.concatenate([[0.0], np.cumsum(rng.uniform(0.2, 3.0, n_points - 1))])
    y = rng.normal(0.0, 2.0, (n_points, 2))
    slope0, slope1 = rng.normal(size=2), rng.normal(size=2)
    at = np.linspace(-1.0, x[-1] + 1.0, 301)
    for start, end in [
        ("not-a-knot", "not-a-knot"),
        ("natural", "natural"),
        (slope0, slope1),
        ("not-a-knot", slope1),
        (slope0, "natural"),
    ]:
        ref = CubicSpline(
            x,
            y,
            axis=0,
            bc_type=(
                start if isinstance(start, str) else (1, start),
                end if isinstance(end, str) else (1, end),
            ),
        )
        coef = _fit_cubic(x, y, start, end)
        assert coef.shape == (n_points - 1, 2, 4)
        scale = 1.0 + np.abs(ref(at)).max()
        np.testing.assert_allclose(_eval_cubic(x, coef, at, 0), ref(at), atol=1e-10 * scale)
        np.testing.assert_allclose(_eval_cubic(x, coef, at, 1), ref(at, 1), atol=1e-9 * scale)
        np.testing.assert_allclose(_eval_cubic(x, coef, x, 0), y, atol=1e-12 * scale)  # interpolates
