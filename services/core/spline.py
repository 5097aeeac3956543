"""Route centre line as a cubic spline parameterised by arc length, with a Frenet interface.

Construction (``CubicSplinePath(waypoints)``), for waypoints ``q_0 .. q_{P-1}`` (``P >= 2``):

1. Chord spline. ``t_i = sum_{k<i} |q_{k+1} - q_k|`` (cumulative chord length); ``x(t)`` and
   ``y(t)`` are cubic splines through ``(t_i, q_i)`` (not-a-knot by default, or natural). Two
   waypoints give a straight line, three a parabola.
2. Arc length. Each chord interval is split into ``m_i`` equal sub-intervals, enough that knots
   are at most ``h = knot_spacing_m`` apart and the heading turns by at most 0.05 rad between
   them; ``s(t) = int_0^t |r'(tau)| dtau`` is integrated on each with 5-point Gauss-Legendre.
3. Re-parameterisation. The path used everywhere is the C2 cubic spline ``r(s)`` through the dense
   knots ``(s_j, r(t_j))`` with the ends clamped to the unit tangents, so ``|dr/ds| = 1`` up to the
   interpolation error (below 1e-5, typically 1e-7).

Extrapolation: for ``s < 0`` or ``s > L`` the path continues along straight rays,
``r(s) = r(c) + (s - c) r'(c)`` with ``c = clip(s, 0, L)``; there the heading is the end heading and
the curvature is 0. So goals past the route end keep a valid Frenet frame.

Frenet frame: ``t(s) = r'(s) / |r'(s)|``, left normal ``n(s) = [-t_y, t_x]``,
``from_frenet(s, d) = r(s) + d n(s)``. ``to_frenet(p)`` is the closest point of the extended path
(curve plus both rays): ``s* = argmin_s |p - r(s)|``, ``d = n(s*) . (p - r(s*))`` (positive left).

Closest-point search (one numba kernel, compiled on first use and cached on disk): the rays are
solved in closed form; a seed piece beside the nearest knot is refined by safeguarded Newton on
``g(s) = (r(s) - p) . r'(s) = 0``. If the result is stationary and closer than the path's *reach*
``tau`` (a lower bound computed at construction: ``min(1 / max|kappa|, bottleneck / 2)``), it is
the global closest point (Federer). Otherwise a branch and bound refines every piece whose
distance lower bound (distance to its chord minus its sagitta bound ``h^2 max|r''| / 8``) is below
the best distance found; pieces come in groups of 8 with bounding circles. The search therefore
returns the global closest point on hairpins too (checked against brute force in the tests).

Validity domain: ``(s, d) -> p -> (s, d)`` is the identity where the closest point is unique:
``|d| < tau`` is sufficient (:attr:`CubicSplinePath.reach_m`; ``tau <= 1 / max|kappa|``, and on
hairpins ``tau`` is at most half the gap between the branches), for ``s`` on the route or on the
rays up to ``max(1 km, 10 L)`` beyond it. ``p -> (s, d) -> p`` is the identity for every finite
``p``: the extended path is C1 without ends, so its closest point is stationary and ``p - r(s)`` is
normal to it. At points equidistant from two branches (the medial axis) either closest point may
be returned.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

__all__ = ["CubicSplinePath"]

_DUPLICATE_TOL_M = 1e-9
"""Consecutive waypoints closer than this [m] are treated as one point (the later is dropped)."""
_GROUP_SIZE = 8
"""Cubic pieces per bounding circle in the closest-point search."""
_CUSP_SPEED = 1e-3
"""Chord-parameter speed ``|dr/dt|`` (about 1 normally) below which the spline has a cusp."""
_PROBES = 16
"""Tangent probes per chord interval used to place the arc-length knots."""
_MAX_KNOT_TURN_RAD = 0.05
"""Largest heading change between arc-length knots [rad]; keeps ``| |dr/ds| - 1 |`` below ~1e-6."""
_REACH_MAX_KNOTS = 4000
"""Above this many knots the bottleneck check (quadratic in knots) is skipped: no reach shortcut."""
_GAUSS_X, _GAUSS_W = np.polynomial.legendre.leggauss(5)


class CubicSplinePath:
    """Cubic-spline centre line through ``(P, 2)`` waypoints, parameterised by arc length ``s`` [m].

    Args:
        waypoints_xy_m: ``(P, 2)`` world-frame points ``[x_m, y_m]`` in route order, ``P >= 2``,
            finite. Consecutive exact duplicates are dropped.
        knot_spacing_m: largest spacing of the arc-length knots [m] (accuracy/speed trade-off);
            tight curves get denser knots (at most 0.05 rad of heading change apart).
        bc_type: end condition of the chord spline, ``"not-a-knot"`` (default: reproduces a
            cubic, keeps curvature at the ends) or ``"natural"`` (zero curvature at the ends).

    All queries are vectorised over leading axes: ``s_m`` of shape ``S`` gives ``position`` of shape
    ``S + (2,)``; ``xy`` of shape ``S + (2,)`` gives ``to_frenet`` arrays of shape ``S``.

    >>> path = CubicSplinePath([[0.0, 0.0], [10.0, 0.0]])
    >>> round(path.length_m, 9), path.position(12.0).tolist()
    (10.0, [12.0, 0.0])
    >>> [round(float(v), 9) for v in path.to_frenet(np.array([3.0, -1.5]))]
    [3.0, -1.5]
    """

    def __init__(
        self,
        waypoints_xy_m: Any,
        *,
        knot_spacing_m: float = 0.5,
        bc_type: str = "not-a-knot",
    ) -> None:
        pts = _validated_waypoints(waypoints_xy_m)
        if not (math.isfinite(knot_spacing_m) and knot_spacing_m > 0.0):
            raise ValueError(f"knot_spacing_m must be finite and > 0, got {knot_spacing_m}")
        if bc_type not in ("not-a-knot", "natural"):
            raise ValueError(f"bc_type must be 'not-a-knot' or 'natural', got {bc_type!r}")
        self._waypoints = pts
        self._origin = pts.mean(axis=0)
        q = pts - self._origin  # work near the origin: no cancellation in the search

        # 1. chord-length spline
        chord = np.linalg.norm(np.diff(q, axis=0), axis=1)
        t = np.concatenate([[0.0], np.cumsum(chord)])
        chord_coef = _fit_cubic(t, q, bc_type, bc_type)

        def chord_spline(x: np.ndarray) -> np.ndarray:
            return _eval_cubic(t, chord_coef, x, 0)

        def chord_speed(x: np.ndarray) -> np.ndarray:
            return _eval_cubic(t, chord_coef, x, 1)

        # 2. dense knots in t: per chord interval, equidistribute the cost
        #    (arc length / h + heading change / _MAX_KNOT_TURN_RAD), so knots are at most ~h apart
        #    and turn by at most ~0.05 rad; then the arc length per sub-interval by Gauss-Legendre
        u = np.linspace(0.0, 1.0, _PROBES + 1)
        t_probe = t[:-1, None] + chord[:, None] * u[None, :]  # (P-1, K+1)
        d_probe = chord_speed(t_probe)
        if np.min(np.linalg.norm(d_probe, axis=-1)) < _CUSP_SPEED:
            raise ValueError("the route doubles back on itself (the spline through it has a cusp)")
        angle = np.unwrap(np.arctan2(d_probe[..., 1], d_probe[..., 0]), axis=1)
        step = np.linalg.norm(np.diff(chord_spline(t_probe), axis=1), axis=-1)
        cost = step / knot_spacing_m + np.abs(np.diff(angle, axis=1)) / _MAX_KNOT_TURN_RAD
        cum = np.concatenate([np.zeros((chord.size, 1)), np.cumsum(cost, axis=1)], axis=1)
        m = np.maximum(1, np.ceil(cum[:, -1] - 1e-9)).astype(int)
        seg = np.repeat(np.arange(chord.size), m)
        k = np.arange(seg.size) - np.repeat(np.cumsum(m) - m, m)
        # global monotone cost curve (interval i spans [i, i + 1)) inverted at each knot's level
        levels = seg + k / m[seg]
        curve = (np.arange(chord.size)[:, None] + cum / cum[:, -1:]).ravel()
        t_knots = np.concatenate([np.interp(levels, curve, t_probe.ravel()), [t[-1]]])
        t_knots[np.cumsum(m) - m] = t[:-1]  # knots on the waypoints exactly
        dt = np.diff(t_knots)
        mid, half = t_knots[:-1] + 0.5 * dt, 0.5 * dt
        speed = np.linalg.norm(chord_speed(mid[:, None] + half[:, None] * _GAUSS_X[None, :]), axis=-1)
        s_knots = np.concatenate([[0.0], np.cumsum(half * (speed @ _GAUSS_W))])

        # 3. arc-length spline, clamped to unit end tangents
        r_knots = chord_spline(t_knots)
        d_knots = chord_speed(t_knots)
        u_start = d_knots[0] / np.linalg.norm(d_knots[0])
        u_end = d_knots[-1] / np.linalg.norm(d_knots[-1])
        # coef[j, axis, p]: coefficient of u**p, u = s - s_j in [0, h_j]
        self._coef = np.ascontiguousarray(_fit_cubic(s_knots, r_knots, u_start, u_end))
        self._knots = np.ascontiguousarray(s_knots)
        self._knot_xy = np.ascontiguousarray(r_knots)
        self._length = float(s_knots[-1])
        self._search = _search_tables(self._knots, self._knot_xy, self._coef)
        self._max_curvature: float | None = None

    # ------------------------------------------------------------------ properties
    @property
    def length_m(self) -> float:
        """Arc length of the route between the first and last waypoint [m]."""
        return self._length

    @property
    def waypoints_xy_m(self) -> np.ndarray:
        """The waypoints the path was built from (duplicates dropped), ``(P, 2)`` [m]."""
        return self._waypoints.copy()

    @property
    def knots_s_m(self) -> np.ndarray:
        """Arc-length knots of the spline, ``(J + 1,)`` [m], from 0 to ``length_m``."""
        return self._knots.copy()

    @property
    def reach_m(self) -> float:
        """Lower bound ``tau`` [m] on the reach of the extended path; 0 when none was established.

        Every point closer than ``tau`` to the path has a unique closest point, so Frenet
        coordinates with ``|d_m| < reach_m`` round-trip exactly. ``inf`` for a straight path.
        """
        return float(self._search[-1][9])

    @property
    def max_abs_curvature_per_m(self) -> float:
        """Largest ``|curvature|`` over ``[0, L]`` [1/m] (sampled 8 times per knot interval)."""
        if self._max_curvature is None:
            u = np.linspace(0.0, 1.0, 9)[:-1]
            h = np.diff(self._knots)
            s = (self._knots[:-1, None] + h[:, None] * u[None, :]).ravel()
            s = np.concatenate([s, [self._length]])
            self._max_curvature = float(np.max(np.abs(self.curvature(s))))
        return self._max_curvature

    # ------------------------------------------------------------------ evaluation
    def _local(self, s_m: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(e, r, r', r'')``: ``r`` and its derivatives at ``c = clip(s, 0, L)`` (origin-relative),
        and ``e = s - c`` (the distance travelled along a ray)."""
        s = np.asarray(s_m, dtype=float)
        c = np.clip(s, 0.0, self._length)
        j = np.clip(np.searchsorted(self._knots, c, side="right") - 1, 0, self._knots.size - 2)
        u = (c - self._knots[j])[..., None]
        a = np.take(self._coef, j, axis=0)  # (..., 2, 4); np.take: 5x faster than self._coef[j] here
        r = ((a[..., 3] * u + a[..., 2]) * u + a[..., 1]) * u + a[..., 0]
        d1 = (3.0 * a[..., 3] * u + 2.0 * a[..., 2]) * u + a[..., 1]
        d2 = 6.0 * a[..., 3] * u + 2.0 * a[..., 2]
        return s - c, r, d1, d2

    def position(self, s_m: Any) -> np.ndarray:
        """World position ``r(s)`` [m], shape ``s.shape + (2,)`` (linear beyond the ends)."""
        e, r, d1, _ = self._local(s_m)
        return self._origin + r + e[..., None] * d1

    def tangent(self, s_m: Any) -> np.ndarray:
        """Unit tangent ``t(s) = r'(s) / |r'(s)|``, shape ``s.shape + (2,)``."""
        _, _, d1, _ = self._local(s_m)
        return d1 / np.linalg.norm(d1, axis=-1, keepdims=True)

    def frame(self, s_m: Any) -> tuple[np.ndarray, np.ndarray]:
        """``(position r(s), unit tangent t(s))`` [m], [-], each ``s.shape + (2,)``: :meth:`position`
        and :meth:`tangent` from one evaluation of the spline."""
        e, r, d1, _ = self._local(s_m)
        return self._origin + r + e[..., None] * d1, d1 / np.linalg.norm(d1, axis=-1, keepdims=True)

    def heading(self, s_m: Any) -> np.ndarray:
        """Heading of the path ``atan2(y'(s), x'(s))`` [rad] in ``(-pi, pi]``, shape ``s.shape``."""
        _, _, d1, _ = self._local(s_m)
        return np.arctan2(d1[..., 1], d1[..., 0])

    def curvature(self, s_m: Any) -> np.ndarray:
        """Signed curvature ``(x' y'' - y' x'') / |r'|^3`` [1/m], positive turning left; 0 beyond the ends."""
        e, _, d1, d2 = self._local(s_m)
        cross = d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0]
        k = cross / np.linalg.norm(d1, axis=-1) ** 3
        return np.where(e == 0.0, k, 0.0)

    def from_frenet(self, s_m: Any, d_m: Any) -> np.ndarray:
        """World point ``r(s) + d n(s)`` [m] for arc length ``s`` and left offset ``d``; broadcasts."""
        s, d = np.broadcast_arrays(np.asarray(s_m, dtype=float), np.asarray(d_m, dtype=float))
        e, r, d1, _ = self._local(s)
        t = d1 / np.linalg.norm(d1, axis=-1, keepdims=True)
        normal = np.stack([-t[..., 1], t[..., 0]], axis=-1)
        return self._origin + r + e[..., None] * d1 + d[..., None] * normal

    def to_frenet(self, xy_m: Any) -> tuple[np.ndarray, np.ndarray]:
        """Closest-point projection of world points ``(..., 2)`` onto the extended path.

        Returns ``(s_m, d_m)``, each of shape ``xy.shape[:-1]``: arc length of the closest point
        (negative before the start, above ``length_m`` past the end) and the signed lateral offset
        ``n(s) . (p - r(s))`` (positive to the left). Non-finite points give NaN.
        """
        p = np.asarray(xy_m, dtype=float)
        if p.ndim == 0 or p.shape[-1] != 2:
            raise ValueError(f"points must have shape (..., 2), got {p.shape}")
        flat = np.ascontiguousarray(p.reshape(-1, 2) - self._origin)
        s = np.empty(flat.shape[0])
        d = np.empty(flat.shape[0])
        _kernel()(flat, *self._search, s, d)
        return s.reshape(p.shape[:-1]), d.reshape(p.shape[:-1])

    # HighwayEnv-style aliases
    def local_coordinates(self, xy_m: Any) -> tuple[np.ndarray, np.ndarray]:
        """Alias of :meth:`to_frenet` (HighwayEnv's lane interface)."""
        return self.to_frenet(xy_m)

    def position_lateral(self, s_m: Any, d_m: Any) -> np.ndarray:
        """Alias of :meth:`from_frenet` (HighwayEnv's ``lane.position(longitudinal, lateral)``)."""
        return self.from_frenet(s_m, d_m)

    def __repr__(self) -> str:
        return (
            f"CubicSplinePath(waypoints={self._waypoints.shape[0]}, length_m={self._length:.3f}, "
            f"knots={self._knots.size})"
        )


def _fit_cubic(x: np.ndarray, y: np.ndarray, start: Any, end: Any) -> np.ndarray:
    """Coefficients ``(n - 1, D, 4)`` (``[j, axis, p]``: of ``u**p``, ``u = x - x_j``) of the C2
    cubic spline through ``(x_i, y_i)``, ``y (n, D)``, ``x`` strictly increasing, ``n >= 2``.

    Each end condition is ``"not-a-knot"`` (third derivative continuous at the second / last
    but one knot), ``"natural"`` (zero second derivative) or a ``(D,)`` first derivative
    (clamped). The knot slopes ``m_i`` solve the tridiagonal system (``h_i = x_{i+1} - x_i``,
    ``delta_i = (y_{i+1} - y_i) / h_i``)::

        h_i m_{i-1} + 2 (h_{i-1} + h_i) m_i + h_{i-1} m_{i+1} = 3 (h_i delta_{i-1} + h_{i-1} delta_i)

    for the interior knots, with the end rows of the conditions; then per interval
    ``c_0 = y_j``, ``c_1 = m_j``, ``c_2 = (3 delta_j - 2 m_j - m_{j+1}) / h_j`` and
    ``c_3 = (m_j + m_{j+1} - 2 delta_j) / h_j^2``. Two points give the straight line, and three
    with not-a-knot at both ends the parabola through them: the conventions of
    ``scipy.interpolate.CubicSpline``, against which the tests check it (scipy's input checks
    cost about 0.5 ms a fit; this fit runs twice per route spline, in goal-flow and in mpc, on
    every step).
    """
    n = x.size
    h = np.diff(x)
    delta = np.diff(y, axis=0) / h[:, None]
    start_kind, end_kind = (_bc_kind(bc) for bc in (start, end))
    if n == 2:  # not-a-knot needs three points: the chord's slope there (two give the line)
        if start_kind == "not-a-knot":
            start, start_kind = delta[0], "slope"
        if end_kind == "not-a-knot":
            end, end_kind = delta[0], "slope"
    lower, diag, upper = np.zeros(n), np.zeros(n), np.zeros(n)
    rhs = np.empty_like(y, dtype=float)
    diag[1:-1] = 2.0 * (h[:-1] + h[1:])
    upper[1:-1] = h[:-1]
    lower[1:-1] = h[1:]
    rhs[1:-1] = 3.0 * (h[1:, None] * delta[:-1] + h[:-1, None] * delta[1:])
    if n == 3 and start_kind == end_kind == "not-a-knot":  # the parabola through the three points
        diag[0], upper[0], rhs[0] = 1.0, 1.0, 2.0 * delta[0]
        lower[-1], diag[-1], rhs[-1] = 1.0, 1.0, 2.0 * delta[1]
    else:
        if start_kind == "not-a-knot":
            span = x[2] - x[0]
            diag[0], upper[0] = h[1], span
            rhs[0] = ((h[0] + 2.0 * span) * h[1] * delta[0] + h[0] ** 2 * delta[1]) / span
        elif start_kind == "natural":
            diag[0], upper[0], rhs[0] = 2.0, 1.0, 3.0 * delta[0]
        else:
            diag[0], upper[0], rhs[0] = 1.0, 0.0, np.asarray(start, dtype=float)
        if end_kind == "not-a-knot":
            span = x[-1] - x[-3]
            lower[-1], diag[-1] = span, h[-2]
            rhs[-1] = (h[-1] ** 2 * delta[-2] + (2.0 * span + h[-1]) * h[-2] * delta[-1]) / span
        elif end_kind == "natural":
            lower[-1], diag[-1], rhs[-1] = 1.0, 2.0, 3.0 * delta[-1]
        else:
            lower[-1], diag[-1], rhs[-1] = 0.0, 1.0, np.asarray(end, dtype=float)
    m = _tridiagonal_solver()(lower, diag, upper, rhs)
    coef = np.empty((n - 1, y.shape[1], 4))
    bend = (m[:-1] + m[1:] - 2.0 * delta) / h[:, None]
    coef[:, :, 0] = y[:-1]
    coef[:, :, 1] = m[:-1]
    coef[:, :, 2] = (delta - m[:-1]) / h[:, None] - bend
    coef[:, :, 3] = bend / h[:, None]
    return coef


def _bc_kind(bc: Any) -> str:
    """``"not-a-knot"``, ``"natural"`` or ``"slope"`` (a first derivative given as an array)."""
    return bc if isinstance(bc, str) else "slope"


def _eval_cubic(x: np.ndarray, coef: np.ndarray, at: np.ndarray, nu: int) -> np.ndarray:
    """Value (``nu = 0``) or first derivative (``nu = 1``) ``at.shape + (D,)`` of the spline
    :func:`_fit_cubic` gave, extrapolating the end pieces."""
    j = np.clip(np.searchsorted(x, at, side="right") - 1, 0, x.size - 2)
    u = (at - x[j])[..., None]
    a = np.take(coef, j, axis=0)
    if nu == 0:
        return ((a[..., 3] * u + a[..., 2]) * u + a[..., 1]) * u + a[..., 0]
    return (3.0 * a[..., 3] * u + 2.0 * a[..., 2]) * u + a[..., 1]


_TRIDIAGONAL: Callable[..., np.ndarray] | None = None


def _tridiagonal_solver() -> Callable[..., np.ndarray]:
    """The numba-compiled :func:`_solve_tridiagonal` (compiled on first use, cached on disk)."""
    global _TRIDIAGONAL
    if _TRIDIAGONAL is None:
        import numba  # lazy: no numba import or compilation at module import

        _TRIDIAGONAL = numba.njit(cache=True, nogil=True)(_solve_tridiagonal)
    return _TRIDIAGONAL


def _solve_tridiagonal(lower: np.ndarray, diag: np.ndarray, upper: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """``X (n, D)`` with ``lower_i X_{i-1} + diag_i X_i + upper_i X_{i+1} = rhs_i`` (Thomas
    algorithm, no pivoting: the spline systems are diagonally dominant except for a not-a-knot
    end row, whose elimination leaves the next pivot at ``h_0 + h_1 > 0``)."""
    n, d = rhs.shape
    c = np.empty(n)
    x = np.empty((n, d))
    pivot = diag[0]
    c[0] = upper[0] / pivot
    for k in range(d):
        x[0, k] = rhs[0, k] / pivot
    for i in range(1, n):
        pivot = diag[i] - lower[i] * c[i - 1]
        c[i] = upper[i] / pivot
        for k in range(d):
            x[i, k] = (rhs[i, k] - lower[i] * x[i - 1, k]) / pivot
    for i in range(n - 2, -1, -1):
        for k in range(d):
            x[i, k] -= c[i] * x[i + 1, k]
    return x


def _validated_waypoints(waypoints_xy_m: Any) -> np.ndarray:
    """Waypoints as float ``(P, 2)``, finite, with consecutive duplicates dropped; else ValueError."""
    try:
        pts = np.array(waypoints_xy_m, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"waypoints must be a numeric (P, 2) array: {exc}") from exc
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"waypoints must have shape (P, 2), got {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise ValueError("waypoints must be finite (found NaN or inf)")
    if pts.shape[0] >= 2:
        step = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        pts = pts[np.concatenate([[True], step > _DUPLICATE_TOL_M])]
    if pts.shape[0] < 2:
        raise ValueError(f"a path needs at least 2 distinct waypoints, got {pts.shape[0]}")
    return pts


def _search_tables(knots: np.ndarray, knot_xy: np.ndarray, coef: np.ndarray) -> tuple[Any, ...]:
    """Arrays for the closest-point kernel: pieces, sagitta bounds, bounding circles, rays, reach."""
    h = np.diff(knots)
    chord = np.diff(knot_xy, axis=0)
    inv_chord2 = 1.0 / np.sum(chord**2, axis=1)
    # |r''| is linear on a piece, so its maximum is at an end: 2 a2 at u=0, 6 a3 h + 2 a2 at u=h.
    # A piece stays within h^2 max|r''| / 8 of its chord (interpolation error of the chord).
    acc0 = np.linalg.norm(2.0 * coef[:, :, 2], axis=1)
    acc1 = np.linalg.norm(6.0 * coef[:, :, 3] * h[:, None] + 2.0 * coef[:, :, 2], axis=1)
    acc = np.maximum(acc0, acc1)
    sagitta = h**2 / 8.0 * acc * 1.01 + 1e-12
    n_pieces = h.size
    bounds = np.append(np.arange(0, n_pieces, _GROUP_SIZE), n_pieces).astype(np.int64)
    starts, ends = bounds[:-1], bounds[1:]  # group g holds pieces starts[g] .. ends[g] - 1
    lo = np.minimum(np.minimum.reduceat(knot_xy[:-1], starts, axis=0), knot_xy[ends])
    hi = np.maximum(np.maximum.reduceat(knot_xy[:-1], starts, axis=0), knot_xy[ends])
    centres = 0.5 * (lo + hi)
    group = np.repeat(np.arange(starts.size), np.diff(bounds))
    spread = np.maximum(
        np.maximum.reduceat(np.linalg.norm(knot_xy[:-1] - centres[group], axis=1), starts),
        np.linalg.norm(knot_xy[ends] - centres, axis=1),
    )
    radii = spread + np.maximum.reduceat(sagitta, starts)
    d_start = coef[0, :, 1] / np.linalg.norm(coef[0, :, 1])
    d_end = _end_tangent(knots, coef)
    reach = _reach_lower_bound(knots, knot_xy, coef, acc)
    extent = _ray_extent(float(knots[-1]))
    rays = np.array([*knot_xy[0], *d_start, *knot_xy[-1], *d_end, knots[-1], reach, extent])
    return (
        knots,
        knot_xy,
        np.ascontiguousarray(coef.reshape(n_pieces, 8)),
        np.ascontiguousarray(knot_xy[:-1, 0]),
        np.ascontiguousarray(knot_xy[:-1, 1]),
        np.ascontiguousarray(chord[:, 0]),
        np.ascontiguousarray(chord[:, 1]),
        inv_chord2,
        sagitta,
        bounds,
        np.ascontiguousarray(centres[:, 0]),
        np.ascontiguousarray(centres[:, 1]),
        radii,
        rays,
    )


def _reach_lower_bound(knots: np.ndarray, knot_xy: np.ndarray, coef: np.ndarray, acc: np.ndarray) -> float:
    """A lower bound on the reach of the extended path (curve plus rays); 0 when none is found.

    The reach ``tau`` (Federer) is the largest radius such that every point closer than it has a
    unique closest point; then a stationary point ``q`` with ``p = q + D n(q)``, ``D < tau``, *is* the
    closest point. ``tau = min(min radius of curvature, half the narrowest bottleneck)``, where a
    bottleneck is a pair of points whose chord is normal to the path at both ends. A double normal
    needs the tangent to turn by at least pi between its ends, so, with the turning bounded per
    piece by ``|kappa| <= |r''| / |r'|^2`` (``r''`` is linear on a piece), only pairs of pieces (or
    a piece and a ray, or the two rays) with at least pi of turning between them are checked, each
    with a distance lower bound (knot distance minus the piece lengths). Routes that turn less
    than pi in total get ``1 / max |kappa|``.
    """
    h = np.diff(knots)
    mid = 0.5 * h[:, None]
    speed = np.linalg.norm((3.0 * coef[:, :, 3] * mid + 2.0 * coef[:, :, 2]) * mid + coef[:, :, 1], axis=1)
    speed_floor = 0.999 * min(float(speed.min()), float(np.linalg.norm(coef[:, :, 1], axis=1).min()))
    kappa = acc / speed_floor**2
    k_max = float(kappa.max())
    tau = math.inf if k_max < 1e-12 else 1.0 / k_max  # a straight path: no curvature limit
    turning = np.concatenate([[0.0], np.cumsum(kappa * h)])  # upper bound on turning from s=0
    if turning[-1] < math.pi * (1.0 - 1e-9):
        return tau
    if knots.size > _REACH_MAX_KNOTS:
        return 0.0
    slack = 1.001 * float(h.max())
    t0, t1 = coef[0, :, 1] / np.linalg.norm(coef[0, :, 1]), _end_tangent(knots, coef)
    p0, p1 = knot_xy[0], knot_xy[-1]
    gaps = [math.inf]
    # piece a (knot a) and piece b > a with turning[b + 1] - turning[a] >= pi
    far = (turning[None, 1:] - turning[:-1, None]) >= math.pi * (1.0 - 1e-9)
    ia, ib = np.nonzero(np.triu(far))
    if ia.size:
        gaps.append(float(np.min(np.linalg.norm(knot_xy[ia] - knot_xy[ib], axis=1))) - 2.0 * slack)
    # start ray (s <= 0) and pieces b with turning[b + 1] >= pi; end ray and pieces a before it
    jb = np.nonzero(turning[1:] >= math.pi * (1.0 - 1e-9))[0]
    if jb.size:
        gaps.append(float(np.min(_ray_distance(knot_xy[jb], p0, -t0))) - slack)
    ja = np.nonzero(turning[-1] - turning[:-1] >= math.pi * (1.0 - 1e-9))[0]
    if ja.size:
        gaps.append(float(np.min(_ray_distance(knot_xy[ja], p1, t1))) - slack)
    # the two rays, truncated at `extent`: 0 if they cross, else an end point's distance to the other
    extent = _ray_extent(float(knots[-1]))
    q0, q1 = p0 - extent * t0, p1 + extent * t1
    cross = t0[0] * t1[1] - t0[1] * t1[0]
    delta = p1 - p0
    if abs(cross) > 1e-12:
        a_ = (delta[0] * t1[1] - delta[1] * t1[0]) / cross  # p0 + a t0 = p1 + b t1
        b_ = (delta[0] * t0[1] - delta[1] * t0[0]) / cross
        if -extent <= a_ <= 0.0 and 0.0 <= b_ <= extent:
            gaps.append(0.0)
    gaps.append(float(np.min(_segment_distance(np.stack([p0, q0]), p1, q1))))
    gaps.append(float(np.min(_segment_distance(np.stack([p1, q1]), p0, q0))))
    return max(0.0, min(tau, 0.5 * min(gaps)))


def _ray_extent(length_m: float) -> float:
    """Length [m] of the rays considered by the reach bound; farther ray points are never certified."""
    return max(1000.0, 10.0 * length_m)


def _segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of ``(n, 2)`` points to the segment ``[a, b]``."""
    ab = b - a
    lam = np.clip((points - a) @ ab / max(float(ab @ ab), 1e-300), 0.0, 1.0)
    return np.linalg.norm(points - a - lam[:, None] * ab, axis=1)


def _ray_distance(points: np.ndarray, origin: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Distance of ``(n, 2)`` points to the ray ``origin + e direction``, ``e >= 0`` (unit direction)."""
    e = np.maximum(0.0, (points - origin) @ direction)
    return np.linalg.norm(points - origin - e[:, None] * direction, axis=1)


def _end_tangent(knots: np.ndarray, coef: np.ndarray) -> np.ndarray:
    """Unit tangent at ``s = L`` (the end of the last piece)."""
    h, last = knots[-1] - knots[-2], coef[-1]
    d = 3.0 * last[:, 3] * h**2 + 2.0 * last[:, 2] * h + last[:, 1]
    return d / np.linalg.norm(d)


_KERNEL: Callable[..., None] | None = None
_newton_jit: Callable[..., None] | None = None  # set by _kernel(); called from the kernel
_bracketed_jit: Callable[..., float] | None = None  # set by _kernel(); called from _newton_pieces


def _kernel() -> Callable[..., None]:
    """The numba-compiled closest-point kernel (compiled on first use, cached on disk)."""
    global _KERNEL, _newton_jit, _bracketed_jit
    if _KERNEL is None:
        import numba  # lazy: no numba import or compilation at module import

        _bracketed_jit = numba.njit(cache=True, nogil=True)(_bracketed_minimum)
        _newton_jit = numba.njit(cache=True, nogil=True)(_newton_pieces)
        _KERNEL = numba.njit(cache=True, nogil=True)(_project_points)
    return _KERNEL


_NEWTON_STEPS = 4
"""Newton steps per piece; from the chord projection (error ~ sagitta, a few mm) 3 reach 1e-12 m."""


def _newton_pieces(
    pts: np.ndarray,
    owner: np.ndarray,
    piece: np.ndarray,
    u: np.ndarray,
    dist2: np.ndarray,
    stationary: np.ndarray,
    knots: np.ndarray,
    coef: np.ndarray,
) -> None:  # pragma: no cover - runs compiled
    """Closest point of piece ``piece[k]`` to point ``pts[owner[k]]``, for every ``k``, in place.

    Safeguarded Newton on ``g(u) = (r(u) - p) . r'(u)``, ``g' = |r'|^2 + (r - p) . r''`` (floored at
    ``0.1 |r'|^2`` beyond the centre of curvature, where the stationary point is not a minimum),
    from ``u[k]`` and clamped to the piece ``[0, h_j]``. Writes ``u``, ``dist2 = |r(u) - p|^2`` and
    ``stationary`` (``p - r(u)`` normal to the path to 1e-8 relative). The loop over ``k`` has
    independent iterations, so the CPU overlaps several of them.
    """
    for _ in range(_NEWTON_STEPS):
        for k in range(piece.shape[0]):
            j = piece[k]
            uk = u[k]
            c1x = coef[j, 1]
            c2x = coef[j, 2]
            c3x = coef[j, 3]
            c1y = coef[j, 5]
            c2y = coef[j, 6]
            c3y = coef[j, 7]
            rx = ((c3x * uk + c2x) * uk + c1x) * uk + coef[j, 0] - pts[owner[k], 0]
            ry = ((c3y * uk + c2y) * uk + c1y) * uk + coef[j, 4] - pts[owner[k], 1]
            vx = (3.0 * c3x * uk + 2.0 * c2x) * uk + c1x
            vy = (3.0 * c3y * uk + 2.0 * c2y) * uk + c1y
            wx = 6.0 * c3x * uk + 2.0 * c2x
            wy = 6.0 * c3y * uk + 2.0 * c2y
            vv = vx * vx + vy * vy
            hess = max(vv + rx * wx + ry * wy, 0.1 * vv)
            u[k] = min(knots[j + 1] - knots[j], max(0.0, uk - (rx * vx + ry * vy) / hess))
    for k in range(piece.shape[0]):
        j = piece[k]
        px = pts[owner[k], 0]
        py = pts[owner[k], 1]
        uk = u[k]
        rx = ((coef[j, 3] * uk + coef[j, 2]) * uk + coef[j, 1]) * uk + coef[j, 0] - px
        ry = ((coef[j, 7] * uk + coef[j, 6]) * uk + coef[j, 5]) * uk + coef[j, 4] - py
        vx = (3.0 * coef[j, 3] * uk + 2.0 * coef[j, 2]) * uk + coef[j, 1]
        vy = (3.0 * coef[j, 7] * uk + 2.0 * coef[j, 6]) * uk + coef[j, 5]
        grad = rx * vx + ry * vy
        is_stationary = grad * grad <= 1e-16 * (vx * vx + vy * vy) * (rx * rx + ry * ry) + 1e-30
        if not is_stationary:  # rare: near a centre of curvature, or the minimum is at an end
            uk = _bracketed_jit(px, py, j, knots, coef)
            u[k] = uk
            rx = ((coef[j, 3] * uk + coef[j, 2]) * uk + coef[j, 1]) * uk + coef[j, 0] - px
            ry = ((coef[j, 7] * uk + coef[j, 6]) * uk + coef[j, 5]) * uk + coef[j, 4] - py
            vx = (3.0 * coef[j, 3] * uk + 2.0 * coef[j, 2]) * uk + coef[j, 1]
            vy = (3.0 * coef[j, 7] * uk + 2.0 * coef[j, 6]) * uk + coef[j, 5]
            grad = rx * vx + ry * vy
            is_stationary = grad * grad <= 1e-16 * (vx * vx + vy * vy) * (rx * rx + ry * ry) + 1e-30
        dist2[k] = rx * rx + ry * ry
        stationary[k] = is_stationary


def _bracketed_minimum(
    px: float, py: float, j: int, knots: np.ndarray, coef: np.ndarray
) -> float:  # pragma: no cover - runs compiled
    """Minimiser ``u`` of ``|r(u) - p|^2`` on piece ``j`` by bracketing its derivative ``g(u)``.

    ``g(0) >= 0`` or ``g(h) <= 0`` puts the minimum at an end (the smaller end when both);
    otherwise ``g(0) < 0 < g(h)`` brackets a minimum, found by Newton steps that fall back to
    bisection whenever they leave the bracket (``rtsafe``), to 1e-13 m.
    """
    h = knots[j + 1] - knots[j]
    c0x = coef[j, 0] - px
    c0y = coef[j, 4] - py
    c1x, c2x, c3x = coef[j, 1], coef[j, 2], coef[j, 3]
    c1y, c2y, c3y = coef[j, 5], coef[j, 6], coef[j, 7]
    g0 = c0x * c1x + c0y * c1y
    rhx = ((c3x * h + c2x) * h + c1x) * h + c0x
    rhy = ((c3y * h + c2y) * h + c1y) * h + c0y
    g1 = rhx * ((3.0 * c3x * h + 2.0 * c2x) * h + c1x) + rhy * ((3.0 * c3y * h + 2.0 * c2y) * h + c1y)
    if g0 >= 0.0 and g1 <= 0.0:
        return 0.0 if c0x * c0x + c0y * c0y <= rhx * rhx + rhy * rhy else h
    if g0 >= 0.0:
        return 0.0
    if g1 <= 0.0:
        return h
    lo = 0.0
    hi = h
    uk = 0.5 * h
    for _ in range(100):
        rx = ((c3x * uk + c2x) * uk + c1x) * uk + c0x
        ry = ((c3y * uk + c2y) * uk + c1y) * uk + c0y
        vx = (3.0 * c3x * uk + 2.0 * c2x) * uk + c1x
        vy = (3.0 * c3y * uk + 2.0 * c2y) * uk + c1y
        wx = 6.0 * c3x * uk + 2.0 * c2x
        wy = 6.0 * c3y * uk + 2.0 * c2y
        g = rx * vx + ry * vy
        if g < 0.0:
            lo = uk
        else:
            hi = uk
        dg = vx * vx + vy * vy + rx * wx + ry * wy
        nxt = uk - g / dg if dg > 0.0 else 0.5 * (lo + hi)
        if not (lo < nxt < hi):
            nxt = 0.5 * (lo + hi)
        if abs(nxt - uk) < 1e-13 or hi - lo < 1e-13:
            return nxt
        uk = nxt
    return uk


def _project_points(
    pts: np.ndarray,
    knots: np.ndarray,
    knot_xy: np.ndarray,
    coef: np.ndarray,
    chord_ax: np.ndarray,
    chord_ay: np.ndarray,
    chord_cx: np.ndarray,
    chord_cy: np.ndarray,
    inv_chord2: np.ndarray,
    sagitta: np.ndarray,
    bounds: np.ndarray,
    centre_x: np.ndarray,
    centre_y: np.ndarray,
    radii: np.ndarray,
    rays: np.ndarray,
    out_s: np.ndarray,
    out_d: np.ndarray,
) -> None:  # pragma: no cover - runs compiled; tested through CubicSplinePath.to_frenet
    """Closest point on the extended path for each row of ``pts`` (origin-relative), in place.

    Branch and bound in batched phases (so that Newton runs on many independent problems at once):

    1. the two rays in closed form, and a seed piece per point (beside the nearest knot of the
       group whose centre is nearest), started at the projection on its chord;
    2. Newton on all seeds; the bound ``D`` is the best of rays and seed. A stationary best with
       ``D`` below the path's reach is the closest point (see ``_reach_lower_bound``): done;
    3. otherwise, candidates: every other piece whose chord lies within ``D + sagitta`` (groups
       whose circle lies beyond ``D`` are skipped whole) -- a closer point can only lie there;
    4. Newton on all candidates, keep the closest per point; then ``s`` and ``d`` of the winner.
    """
    newton = _newton_jit
    n = pts.shape[0]
    n_groups = radii.shape[0]
    n_pieces = knots.shape[0] - 1
    x0, y0, tx0, ty0, x1, y1, tx1, ty1, length, reach, extent = (
        rays[0],
        rays[1],
        rays[2],
        rays[3],
        rays[4],
        rays[5],
        rays[6],
        rays[7],
        rays[8],
        rays[9],
        rays[10],
    )
    certain2 = (0.999 * reach) ** 2
    best = np.empty(n)
    best_piece = np.empty(n, dtype=np.int64)  # -1 start ray, -2 end ray, -3 not finite
    best_u = np.empty(n)
    done = np.zeros(n, dtype=np.bool_)
    seed = np.empty(n, dtype=np.int64)
    seed_u = np.empty(n)
    group_d2 = np.empty(n_groups)
    # 1. rays and seeds
    for i in range(n):
        px = pts[i, 0]
        py = pts[i, 1]
        seed[i] = 0
        seed_u[i] = 0.0
        if not (math.isfinite(px) and math.isfinite(py)):
            best_piece[i] = -3
            done[i] = True
            continue
        e0 = min(0.0, (px - x0) * tx0 + (py - y0) * ty0)
        e1 = max(0.0, (px - x1) * tx1 + (py - y1) * ty1)
        d0 = (px - x0 - e0 * tx0) ** 2 + (py - y0 - e0 * ty0) ** 2
        d1 = (px - x1 - e1 * tx1) ** 2 + (py - y1 - e1 * ty1) ** 2
        if d0 <= d1:
            best[i], best_piece[i], best_u[i] = d0, -1, e0
            # the projection on a ray is stationary; far out on a ray the reach bound does not hold
            done[i] = e0 < 0.0 and d0 < certain2 and 2.0 * math.sqrt(d0) - e0 < extent
        else:
            best[i], best_piece[i], best_u[i] = d1, -2, e1
            done[i] = e1 > 0.0 and d1 < certain2 and 2.0 * math.sqrt(d1) + e1 < extent
        for g in range(n_groups):  # branch-free, vectorisable
            group_d2[g] = (px - centre_x[g]) ** 2 + (py - centre_y[g]) ** 2
        g_seed = 0
        for g in range(1, n_groups):
            if group_d2[g] < group_d2[g_seed]:
                g_seed = g
        k_near = bounds[g_seed]
        near = math.inf
        for k in range(bounds[g_seed], bounds[g_seed + 1] + 1):
            dist2 = (px - knot_xy[k, 0]) ** 2 + (py - knot_xy[k, 1]) ** 2
            if dist2 < near:
                near = dist2
                k_near = k
        # the piece after the nearest knot, or the one before when p lies behind the knot
        j = min(k_near, n_pieces - 1)
        if (
            k_near > 0
            and (px - knot_xy[k_near, 0]) * chord_cx[k_near - 1]
            + (py - knot_xy[k_near, 1]) * chord_cy[k_near - 1]
            < 0.0
        ):
            j = k_near - 1
        lam = ((px - chord_ax[j]) * chord_cx[j] + (py - chord_ay[j]) * chord_cy[j]) * inv_chord2[j]
        seed[i] = j
        seed_u[i] = min(1.0, max(0.0, lam)) * (knots[j + 1] - knots[j])
    # 2. Newton on the seeds
    seed_d2 = np.empty(n)
    seed_stationary = np.empty(n, dtype=np.bool_)
    newton(pts, np.arange(n), seed, seed_u, seed_d2, seed_stationary, knots, coef)
    for i in range(n):
        if best_piece[i] != -3 and seed_d2[i] < best[i]:
            best[i] = seed_d2[i]
            best_piece[i] = seed[i]
            best_u[i] = seed_u[i]
            done[i] = seed_stationary[i] and seed_d2[i] < certain2
    # 3. candidate pieces that may hold a closer point
    capacity = 16
    cand_owner = np.empty(capacity, dtype=np.int64)
    cand_piece = np.empty(capacity, dtype=np.int64)
    cand_u = np.empty(capacity)
    n_cand = 0
    group_pass = np.empty(n_groups, dtype=np.bool_)
    piece_pass = np.empty(bounds[1] - bounds[0], dtype=np.bool_)
    piece_lam = np.empty(bounds[1] - bounds[0])
    for i in range(n):
        if done[i]:
            continue
        px = pts[i, 0]
        py = pts[i, 1]
        bound = math.sqrt(best[i])
        for g in range(n_groups):  # branch-free, vectorisable
            reach_g = radii[g] + bound
            group_pass[g] = (px - centre_x[g]) ** 2 + (py - centre_y[g]) ** 2 <= reach_g * reach_g
        for g in range(n_groups):
            if not group_pass[g]:
                continue
            j0 = bounds[g]
            for j in range(j0, bounds[g + 1]):  # branch-free, vectorisable
                lam = ((px - chord_ax[j]) * chord_cx[j] + (py - chord_ay[j]) * chord_cy[j]) * inv_chord2[j]
                lam = min(1.0, max(0.0, lam))
                ex = px - chord_ax[j] - lam * chord_cx[j]
                ey = py - chord_ay[j] - lam * chord_cy[j]
                reach_j = sagitta[j] + bound
                piece_lam[j - j0] = lam
                piece_pass[j - j0] = ex * ex + ey * ey <= reach_j * reach_j
            for j in range(j0, bounds[g + 1]):
                if not piece_pass[j - j0] or j == seed[i]:
                    continue
                if n_cand == capacity:  # grow the candidate buffers
                    capacity *= 2
                    grown_owner = np.empty(capacity, dtype=np.int64)
                    grown_piece = np.empty(capacity, dtype=np.int64)
                    grown_u = np.empty(capacity)
                    grown_owner[:n_cand] = cand_owner[:n_cand]
                    grown_piece[:n_cand] = cand_piece[:n_cand]
                    grown_u[:n_cand] = cand_u[:n_cand]
                    cand_owner, cand_piece, cand_u = grown_owner, grown_piece, grown_u
                cand_owner[n_cand] = i
                cand_piece[n_cand] = j
                cand_u[n_cand] = piece_lam[j - j0] * (knots[j + 1] - knots[j])
                n_cand += 1
    # 4. Newton on the candidates, keep the closest, then (s, d)
    cand_d2 = np.empty(n_cand)
    cand_stationary = np.empty(n_cand, dtype=np.bool_)
    newton(
        pts, cand_owner[:n_cand], cand_piece[:n_cand], cand_u[:n_cand], cand_d2, cand_stationary, knots, coef
    )
    for k in range(n_cand):
        i = cand_owner[k]
        if cand_d2[k] < best[i]:
            best[i] = cand_d2[k]
            best_piece[i] = cand_piece[k]
            best_u[i] = cand_u[k]
    for i in range(n):
        px = pts[i, 0]
        py = pts[i, 1]
        j = best_piece[i]
        u = best_u[i]
        if j == -3:
            out_s[i] = math.nan
            out_d[i] = math.nan
        elif j == -1:
            out_s[i] = u
            out_d[i] = tx0 * (py - y0) - ty0 * (px - x0)
        elif j == -2:
            out_s[i] = length + u
            out_d[i] = tx1 * (py - y1) - ty1 * (px - x1)
        else:
            rx = ((coef[j, 3] * u + coef[j, 2]) * u + coef[j, 1]) * u + coef[j, 0] - px
            ry = ((coef[j, 7] * u + coef[j, 6]) * u + coef[j, 5]) * u + coef[j, 4] - py
            vx = (3.0 * coef[j, 3] * u + 2.0 * coef[j, 2]) * u + coef[j, 1]
            vy = (3.0 * coef[j, 7] * u + 2.0 * coef[j, 6]) * u + coef[j, 5]
            out_s[i] = knots[j] + u
            out_d[i] = (vy * rx - vx * ry) / math.sqrt(vx * vx + vy * vy)
