"""Planar geometry for the built-in simulator: polylines, Frenet projection, oriented boxes.

Conventions: world frame x east, y north [m]; headings from +x towards +y [rad]; the
lateral Frenet offset ``d`` is positive to the *left* of a polyline's direction.

* Polylines are ``(N, 2)`` float arrays with distinct consecutive points; their arc length
  ``s_i = sum_{k<i} |p_{k+1} - p_k|``.
* :class:`PolylineSet` packs many polylines so that positions of many ``(id, s)`` pairs are
  interpolated in one vectorised call (what the actor updates use).
* :func:`boxes_overlap` is the separating-axis test for oriented rectangles.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "PolylineSet",
    "arc_points",
    "arclength",
    "bezier",
    "boxes_overlap",
    "fillet_polyline",
    "offset_polyline",
    "project_to_polyline",
    "resample",
    "tangents",
]


def arclength(points: np.ndarray) -> np.ndarray:
    """Cumulative arc length ``(N,)`` [m] of an ``(N, 2)`` polyline, starting at 0."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def resample(points: np.ndarray, spacing_m: float) -> np.ndarray:
    """Resample a polyline at (nearly) equal spacing ``<= spacing_m``, keeping both ends.

    >>> resample(np.array([[0.0, 0.0], [10.0, 0.0]]), 2.5)[:, 0].tolist()
    [0.0, 2.5, 5.0, 7.5, 10.0]
    """
    s = arclength(points)
    n = max(int(math.ceil(s[-1] / spacing_m)), 1)
    si = np.linspace(0.0, s[-1], n + 1)
    return np.stack([np.interp(si, s, points[:, 0]), np.interp(si, s, points[:, 1])], axis=1)


def tangents(points: np.ndarray) -> np.ndarray:
    """Unit tangents ``(N, 2)``: central differences inside, one-sided at the ends."""
    g = np.gradient(points, axis=0)
    return g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)


def offset_polyline(points: np.ndarray, offset_m: float) -> np.ndarray:
    """Points shifted by ``offset_m`` along the left normal ``n = [-t_y, t_x]`` (right if < 0)."""
    t = tangents(points)
    return points + offset_m * np.stack([-t[:, 1], t[:, 0]], axis=1)


def arc_points(
    center: np.ndarray, radius_m: float, a0_rad: float, a1_rad: float, spacing_m: float
) -> np.ndarray:
    """Points on the circle ``center + r [cos a, sin a]`` for ``a`` from ``a0`` to ``a1`` (either sign)."""
    n = max(int(math.ceil(abs(a1_rad - a0_rad) * radius_m / spacing_m)), 2)
    a = np.linspace(a0_rad, a1_rad, n + 1)
    return np.asarray(center, dtype=float) + radius_m * np.stack([np.cos(a), np.sin(a)], axis=1)


def fillet_polyline(
    vertices: np.ndarray, radius_m: float | list[float], spacing_m: float = 1.0
) -> np.ndarray:
    """Round every interior corner of a polygonal path with a circular arc of ``radius_m``.

    At an interior vertex ``v`` with incoming unit direction ``u0``, outgoing ``u1`` and turn
    angle ``phi = angle(u0, u1)``, the arc is tangent to both legs at distance
    ``r tan(|phi| / 2)`` from ``v``; its curvature is exactly ``1 / r``. Raises ``ValueError``
    when two neighbouring fillets would overlap (legs too short for the radius).

    Returns the dense path (spacing ``<= spacing_m``) from the first to the last vertex.
    """
    v = np.asarray(vertices, dtype=float)
    n = len(v)
    radii = [radius_m] * n if np.isscalar(radius_m) else [0.0, *radius_m, 0.0]
    pieces: list[np.ndarray] = []
    cursor = v[0]
    for i in range(1, n - 1):
        u0 = (v[i] - v[i - 1]) / np.linalg.norm(v[i] - v[i - 1])
        u1 = (v[i + 1] - v[i]) / np.linalg.norm(v[i + 1] - v[i])
        phi = math.atan2(u0[0] * u1[1] - u0[1] * u1[0], float(u0 @ u1))
        r = float(radii[i])
        if abs(phi) < 1e-9 or r <= 0.0:
            continue
        cut = r * math.tan(abs(phi) / 2.0)
        p0 = v[i] - cut * u0
        if (p0 - cursor) @ u0 < -1e-6:
            raise ValueError(f"fillet at vertex {i} overlaps the previous one (radius {r} m too large)")
        if np.linalg.norm(v[i + 1] - v[i]) < cut - 1e-6:
            raise ValueError(f"leg after vertex {i} is shorter than the fillet cut {cut:.2f} m")
        side = 1.0 if phi > 0 else -1.0  # left turn: centre on the left
        normal = np.array([-u0[1], u0[0]]) * side
        centre = p0 + r * normal
        a0 = math.atan2(p0[1] - centre[1], p0[0] - centre[0])
        pieces.append(resample(np.stack([cursor, p0]), spacing_m))
        pieces.append(arc_points(centre, r, a0, a0 + phi, spacing_m))
        cursor = v[i] + cut * u1
    pieces.append(resample(np.stack([cursor, v[-1]]), spacing_m))
    out = np.concatenate(pieces)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(out, axis=0), axis=1) > 1e-6])
    return resample(out[keep], spacing_m)


def bezier(
    p0: np.ndarray, h0: np.ndarray, h1: np.ndarray, p1: np.ndarray, spacing_m: float = 1.0
) -> np.ndarray:
    """Cubic Bezier ``B(t) = (1-t)^3 p0 + 3(1-t)^2 t h0 + 3(1-t) t^2 h1 + t^3 p1``, resampled by arc length."""
    t = np.linspace(0.0, 1.0, 200)[:, None]
    pts = (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * h0 + 3 * (1 - t) * t**2 * h1 + t**3 * p1
    return resample(pts, spacing_m)


def project_to_polyline(
    points: np.ndarray, query_xy: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest point on a polyline for each query point.

    Args:
        points: ``(N, 2)`` polyline, ``N >= 2``.
        query_xy: ``(M, 2)`` or ``(2,)`` points.

    Returns:
        ``(s, d, dist)``, each ``(M,)`` (or scalars for one point): arc length of the closest
        point [m], signed lateral offset (left positive) relative to the closest segment, and
        the Euclidean distance [m]. Beyond the ends the end segments are not extended (``s`` is
        clamped to ``[0, L]``; ``d`` is still measured against the end segment's direction).
    """
    q = np.atleast_2d(np.asarray(query_xy, dtype=float))
    a = points[:-1]
    ab = points[1:] - a
    seg_len = np.linalg.norm(ab, axis=1)
    u = ab / seg_len[:, None]
    rel = q[:, None, :] - a[None, :, :]  # (M, S, 2)
    t = np.clip(np.einsum("msk,sk->ms", rel, u), 0.0, seg_len[None, :])
    closest = a[None] + t[..., None] * u[None]
    dist2 = np.sum((q[:, None, :] - closest) ** 2, axis=2)
    k = np.argmin(dist2, axis=1)
    rows = np.arange(len(q))
    s0 = np.concatenate([[0.0], np.cumsum(seg_len)])
    s = s0[k] + t[rows, k]
    r = rel[rows, k]
    d = u[k, 0] * r[:, 1] - u[k, 1] * r[:, 0]
    dist = np.sqrt(dist2[rows, k])
    if np.ndim(query_xy) == 1:
        return float(s[0]), float(d[0]), float(dist[0])
    return s, d, dist


class PolylineSet:
    """Many polylines packed for vectorised sampling at ``(id, s)`` pairs.

    Each polyline ``k`` keeps its points ``xy``, arc length ``s``, unit tangents and optional
    per-point scalar attributes; sampling interpolates linearly between the two points that
    bracket ``s`` (``s`` is clamped to ``[0, L_k]``). Internally a monotone key
    ``offset_k + s`` (offsets separated by gaps) lets one ``searchsorted`` serve all polylines.
    """

    def __init__(self, polylines: list[np.ndarray], attributes: dict[str, list[np.ndarray]] | None = None):
        self.count = len(polylines)
        sizes = np.array([len(p) for p in polylines])
        if np.any(sizes < 2):
            raise ValueError("every polyline needs at least two points")
        self.start = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        self.stop = self.start + sizes  # exclusive
        self.xy = np.concatenate(polylines).astype(float)
        s_list = [arclength(p) for p in polylines]
        self.length = np.array([s[-1] for s in s_list])
        self.offset = np.concatenate([[0.0], np.cumsum(self.length + 10.0)[:-1]])
        self.key = np.concatenate([s + o for s, o in zip(s_list, self.offset, strict=True)])
        self.tangent = np.concatenate([tangents(p) for p in polylines])
        self.attributes = {
            name: np.concatenate([np.asarray(v, dtype=float) for v in values])
            for name, values in (attributes or {}).items()
        }

    def _locate(self, ids: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s = np.clip(s, 0.0, self.length[ids])
        key = self.offset[ids] + s
        idx = np.searchsorted(self.key, key, side="right") - 1
        idx = np.clip(idx, self.start[ids], self.stop[ids] - 2)
        t = (key - self.key[idx]) / (self.key[idx + 1] - self.key[idx])
        return idx, t

    def sample(self, ids: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions ``(M, 2)`` and headings ``(M,)`` [rad] at arc lengths ``s`` on polylines ``ids``."""
        idx, t = self._locate(np.asarray(ids), np.asarray(s, dtype=float))
        tt = t[:, None]
        xy = self.xy[idx] * (1.0 - tt) + self.xy[idx + 1] * tt
        tan = self.tangent[idx] * (1.0 - tt) + self.tangent[idx + 1] * tt
        return xy, np.arctan2(tan[:, 1], tan[:, 0])

    def attribute(self, name: str, ids: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Linear interpolation of a per-point attribute at ``(ids, s)``."""
        idx, t = self._locate(np.asarray(ids), np.asarray(s, dtype=float))
        a = self.attributes[name]
        return a[idx] * (1.0 - t) + a[idx + 1] * t


def boxes_overlap(
    a_xy: np.ndarray,
    a_yaw: float,
    a_len: float,
    a_wid: float,
    b_xy: np.ndarray,
    b_yaw: np.ndarray,
    b_len: np.ndarray,
    b_wid: np.ndarray,
) -> np.ndarray:
    """Separating-axis test between one oriented rectangle ``a`` and ``M`` rectangles ``b``.

    Two convex rectangles are disjoint iff their projections onto one of the four edge
    normals (two per box) do not overlap. For an axis ``n``, box ``i`` with half sizes
    ``(hl, hw)`` and axes ``(e_l, e_w)`` projects to radius ``hl |e_l.n| + hw |e_w.n|``
    around ``c_i.n``; overlap on the axis iff ``|(c_b - c_a).n| <= r_a + r_b``.

    Returns a boolean ``(M,)``: True where ``b`` overlaps ``a`` (touching counts as overlap).
    """
    b_xy = np.atleast_2d(b_xy)
    ca, sa = math.cos(a_yaw), math.sin(a_yaw)
    cb, sb = np.cos(b_yaw), np.sin(b_yaw)
    dx = b_xy[:, 0] - a_xy[0]
    dy = b_xy[:, 1] - a_xy[1]
    ha_l, ha_w = a_len / 2.0, a_wid / 2.0
    hb_l, hb_w = np.asarray(b_len) / 2.0, np.asarray(b_wid) / 2.0
    ok = np.ones(len(b_xy), dtype=bool)
    # Axes of a: (ca, sa) and (-sa, ca).
    for nx, ny in ((ca, sa), (-sa, ca)):
        ra = ha_l * abs(ca * nx + sa * ny) + ha_w * abs(-sa * nx + ca * ny)
        rb = hb_l * np.abs(cb * nx + sb * ny) + hb_w * np.abs(-sb * nx + cb * ny)
        ok &= np.abs(dx * nx + dy * ny) <= ra + rb
    # Axes of each b.
    for nx, ny in ((cb, sb), (-sb, cb)):
        ra = ha_l * np.abs(ca * nx + sa * ny) + ha_w * np.abs(-sa * nx + ca * ny)
        rb = hb_l * np.abs(cb * nx + sb * ny) + hb_w * np.abs(-sb * nx + cb * ny)
        ok &= np.abs(dx * nx + dy * ny) <= ra + rb
    return ok
