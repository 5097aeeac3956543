r"""Bird's-eye-view occupancy of other road users, now and a few instants ahead, and the
clearance of candidate trajectories against it.

Grid. An :class:`OccupancyGrid` holds probabilities ``p[c, i, j]`` in ``[0, 1]`` that the cell
``(i, j)`` of a top-down grid is covered by a vehicle or pedestrian at the time
``times_s[c]`` after the observation. The grid lives in the **vehicle frame of the
observation** (rear axle, x forward, y left): cell ``(i, j)`` spans
``x in [x_min + i r, x_min + (i + 1) r)``, ``y in [y_min + j r, y_min + (j + 1) r)`` with
``r = resolution_m`` (the default, :data:`DEFAULT_SPEC`, is perception's BEV grid: 0..40 m ahead,
±20 m, 0.5 m cells, at 0, 0.5, 1, 1.5 and 2 s). The pose ``(x, y, yaw)`` of that frame in the
world travels with the grid, so a consumer with world-frame states can look cells up.

Labels. :func:`rasterize_boxes` marks the cells whose centres lie inside oriented boxes (the
simulator's ground truth, :meth:`clients.sim.env.SimEnv.actor_boxes`), dilated by half a cell so
that a box thinner than a cell still marks the cells it crosses.

Clearance. For a candidate trajectory ``x_0..x_N`` (world frame, ``dt`` apart) the ego body is
covered by ``D`` discs of radius ``rho`` centred on its axis (:class:`EgoFootprint`); at state
``k`` the grid channel ``c(k) = argmin_c |t_c - k dt|`` is used. With ``E_c`` the Euclidean
distance transform of the occupied set ``{p_c >= threshold}`` (distance from each cell centre to
the nearest occupied cell centre, in metres), the candidate's clearance is

.. math::
    \mathrm{clr} = \min_{k, d} \; E_{c(k)}(\text{disc}_{k,d}) - \rho - r / 2,

the smallest gap between the ego's discs and any occupied cell's half-cell, over the horizon.
Disc centres outside the grid (behind the rear axle, beyond its extent) see no obstacle: the
grid is all the planner knows. Cost: one distance transform per channel per message, then one
lookup per disc and state.

>>> import numpy as np
>>> spec = OccupancySpec(times_s=(0.0,))
>>> boxes = np.array([[12.0, 0.0, 0.0, 4.0, 2.0, 0.0, 1.0]])  # a car 12 m ahead (world = vehicle frame)
>>> grid = rasterize_boxes(spec, (0.0, 0.0, 0.0), [boxes])
>>> states = np.zeros((2, 3, 4)); states[0, :, 0] = [0.0, 2.0, 4.0]; states[1, :, 0] = [0.0, 5.0, 10.0]
>>> clr = grid.clearance(states, dt_s=1.0, horizon_s=2.0)
>>> bool(clr[0] > 1.0), bool(clr[1] < 0.0)
(True, True)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

__all__ = ["DEFAULT_SPEC", "EgoFootprint", "OccupancyGrid", "OccupancySpec", "rasterize_boxes"]


@dataclass(frozen=True)
class OccupancySpec:
    """Geometry and time channels of an occupancy grid.

    Attributes:
        x_min_m, x_max_m: forward extent in the vehicle frame [m].
        y_min_m, y_max_m: lateral extent [m], +y to the left.
        resolution_m: cell side [m].
        times_s: the instants after the observation the channels describe [s], increasing.
    """

    x_min_m: float = 0.0
    x_max_m: float = 40.0
    y_min_m: float = -20.0
    y_max_m: float = 20.0
    resolution_m: float = 0.5
    times_s: tuple[float, ...] = (0.0, 0.5, 1.0, 1.5, 2.0)

    def __post_init__(self) -> None:
        if not (self.resolution_m > 0 and math.isfinite(self.resolution_m)):
            raise ValueError(f"resolution_m must be positive, got {self.resolution_m}")
        for lo, hi, axis in ((self.x_min_m, self.x_max_m, "x"), (self.y_min_m, self.y_max_m, "y")):
            cells = (hi - lo) / self.resolution_m
            if not (cells >= 1 and abs(cells - round(cells)) < 1e-6):
                raise ValueError(f"{axis} extent [{lo}, {hi}] must be a positive multiple of the resolution")
        t = np.asarray(self.times_s, dtype=float)
        if t.ndim != 1 or len(t) < 1 or not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0) or t[0] < 0:
            raise ValueError(f"times_s must be non-negative and increasing, got {self.times_s}")

    @property
    def nx(self) -> int:
        """Cells along x (forward)."""
        return round((self.x_max_m - self.x_min_m) / self.resolution_m)

    @property
    def ny(self) -> int:
        """Cells along y (lateral)."""
        return round((self.y_max_m - self.y_min_m) / self.resolution_m)

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(channels, nx, ny)``."""
        return (len(self.times_s), self.nx, self.ny)

    def cell_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """``(x (nx,), y (ny,))`` cell-centre coordinates in the vehicle frame [m]."""
        r = self.resolution_m
        return self.x_min_m + r * (np.arange(self.nx) + 0.5), self.y_min_m + r * (np.arange(self.ny) + 0.5)


DEFAULT_SPEC = OccupancySpec()
"""Perception's BEV grid (0..40 m ahead, ±20 m, 0.5 m) at 0, 0.5, 1, 1.5 and 2 s."""


@dataclass(frozen=True)
class EgoFootprint:
    """The ego body as discs along its axis, positions measured from the rear axle [m].

    The defaults cover a 4.6 m x 1.9 m car whose rear bumper is 1.0 m behind the rear axle
    (the built-in simulator's ego): three discs at -0.1, 1.35 and 2.8 m of radius 1.2 m reach
    the corners within a few centimetres.
    """

    offsets_m: tuple[float, ...] = (-0.1, 1.35, 2.8)
    radius_m: float = 1.2


def _world_to_vehicle(xy: np.ndarray, pose: Sequence[float]) -> np.ndarray:
    x0, y0, yaw = (float(v) for v in pose)
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = xy[..., 0] - x0, xy[..., 1] - y0
    return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)


def rasterize_boxes(
    spec: OccupancySpec, pose: Sequence[float], boxes_per_time: Sequence[np.ndarray]
) -> OccupancyGrid:
    """Ground-truth occupancy: channel ``c`` marks the cells covered by ``boxes_per_time[c]``.

    Args:
        spec: the grid (``len(boxes_per_time)`` must equal ``len(spec.times_s)``).
        pose: ``(x_m, y_m, yaw_rad)`` of the vehicle frame in the world (the observation's ego).
        boxes_per_time: per channel, ``(A, >=5)`` rows ``[x_m, y_m, yaw_rad, length_m, width_m, ...]``
            of box centres in the world frame (rows with a zero length are ignored).

    A cell is marked when its centre lies within the box grown by half a cell on every side.
    """
    if len(boxes_per_time) != len(spec.times_s):
        raise ValueError(f"{len(boxes_per_time)} box sets for {len(spec.times_s)} time channels")
    xc, yc = spec.cell_centres()
    half_cell = spec.resolution_m / 2.0
    out = np.zeros(spec.shape, dtype=np.float32)
    _, _, yaw0 = (float(v) for v in pose)
    for c, boxes in enumerate(boxes_per_time):
        b = np.asarray(boxes, dtype=float).reshape(-1, np.asarray(boxes).shape[-1] if np.size(boxes) else 7)
        b = b[b[:, 3] > 0] if len(b) else b
        if len(b) == 0:
            continue
        centre = _world_to_vehicle(b[:, :2], pose)
        yaw = b[:, 2] - yaw0
        hl, hw = b[:, 3] / 2.0 + half_cell, b[:, 4] / 2.0 + half_cell
        reach = np.hypot(hl, hw)
        for k in range(len(b)):
            cx, cy = centre[k]
            ix = np.flatnonzero(np.abs(xc - cx) <= reach[k])
            iy = np.flatnonzero(np.abs(yc - cy) <= reach[k])
            if len(ix) == 0 or len(iy) == 0:
                continue
            dx = xc[ix][:, None] - cx
            dy = yc[iy][None, :] - cy
            cs, sn = math.cos(yaw[k]), math.sin(yaw[k])
            along = cs * dx + sn * dy
            across = -sn * dx + cs * dy
            inside = (np.abs(along) <= hl[k]) & (np.abs(across) <= hw[k])
            sub = out[c][np.ix_(ix, iy)]
            sub[inside] = 1.0
            out[c][np.ix_(ix, iy)] = sub
    return OccupancyGrid(spec=spec, probs=out, pose=tuple(float(v) for v in pose))


@dataclass
class OccupancyGrid:
    """Occupancy probabilities ``probs (C, nx, ny)`` of ``spec`` in the vehicle frame at ``pose``.

    Attributes:
        spec: geometry and time channels.
        probs: ``(C, nx, ny)`` float32 probabilities in [0, 1].
        pose: ``(x_m, y_m, yaw_rad)`` of the grid's vehicle frame in the world.
    """

    spec: OccupancySpec
    probs: np.ndarray
    pose: tuple[float, float, float]
    _distance: dict[float, np.ndarray] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        p = np.asarray(self.probs, dtype=np.float32)
        if p.shape != self.spec.shape:
            raise ValueError(f"probs must have shape {self.spec.shape}, got {p.shape}")
        if not np.all(np.isfinite(p)) or p.min(initial=0.0) < 0.0 or p.max(initial=0.0) > 1.0:
            raise ValueError("occupancy probabilities must be finite and within [0, 1]")
        if len(self.pose) != 3 or not all(math.isfinite(v) for v in self.pose):
            raise ValueError(f"pose must be three finite numbers, got {self.pose}")
        self.probs = p

    def distance_maps(self, threshold: float) -> np.ndarray:
        """``(C, nx, ny)`` distance [m] from each cell centre to the nearest cell with
        ``p >= threshold`` (``inf`` where a channel has none); cached per threshold."""
        cached = self._distance.get(threshold)
        if cached is None:
            from scipy.ndimage import distance_transform_edt

            occupied = self.probs >= threshold
            cached = np.full(self.probs.shape, np.inf, dtype=np.float32)
            for c in range(occupied.shape[0]):
                if occupied[c].any():
                    cached[c] = distance_transform_edt(~occupied[c]) * self.spec.resolution_m
            self._distance[threshold] = cached
        return cached

    def clearance(
        self,
        states: np.ndarray,
        dt_s: float,
        *,
        threshold: float = 0.5,
        footprint: EgoFootprint | None = None,
        horizon_s: float | None = None,
    ) -> np.ndarray:
        """Clearance [m] of each candidate ``states (K, N + 1, >=4)`` (world ``[x, y, v, yaw]``,
        ``dt_s`` apart from the observation's time) against the cells with ``p >= threshold``
        (see the module docstring); ``inf`` when nothing occupied is near. Only states up to
        ``horizon_s`` (default: the last channel's time) are checked."""
        fp = footprint or EgoFootprint()
        spec = self.spec
        st = np.asarray(states, dtype=float)
        if st.ndim != 3 or st.shape[-1] < 4:
            raise ValueError(f"states must be (K, N + 1, >=4), got {st.shape}")
        k_count, n1 = st.shape[:2]
        t = dt_s * np.arange(n1)
        limit = spec.times_s[-1] if horizon_s is None else horizon_s
        keep = t <= limit + 1e-9
        st, t = st[:, keep], t[keep]
        dist = self.distance_maps(threshold)
        channel = np.abs(np.asarray(spec.times_s)[None, :] - t[:, None]).argmin(axis=1)  # (n,)
        offsets = np.asarray(fp.offsets_m)
        cx = st[..., 0:1] + offsets * np.cos(st[..., 3:4])  # (K, n, D)
        cy = st[..., 1:2] + offsets * np.sin(st[..., 3:4])
        local = _world_to_vehicle(np.stack([cx, cy], axis=-1), self.pose)
        i = np.floor((local[..., 0] - spec.x_min_m) / spec.resolution_m).astype(np.int64)
        j = np.floor((local[..., 1] - spec.y_min_m) / spec.resolution_m).astype(np.int64)
        inside = (i >= 0) & (i < spec.nx) & (j >= 0) & (j < spec.ny)
        ch = np.broadcast_to(channel[None, :, None], i.shape)
        d = np.full(i.shape, np.inf)
        d[inside] = dist[ch[inside], i[inside], j[inside]]
        gap = d - fp.radius_m - spec.resolution_m / 2.0
        return gap.reshape(k_count, -1).min(axis=1) if gap.size else np.full(k_count, np.inf)
