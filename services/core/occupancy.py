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

from services.core.checks import require_non_negative

__all__ = [
    "DEFAULT_SPEC",
    "EgoFootprint",
    "NearRangeMemory",
    "OccupancyGrid",
    "OccupancySpec",
    "rasterize_boxes",
]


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
    _distance: dict[float, np.ndarray] = field(default_factory=dict, init=False, repr=False, compare=False)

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

    def cell_index(self, xy_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(i, j, inside)``: the cell indices of world points ``xy_m (..., 2)`` [m] in this grid
        (``inside`` False where they fall outside it; ``i``, ``j`` are then out of range)."""
        spec = self.spec
        local = _world_to_vehicle(np.asarray(xy_m, dtype=float), self.pose)
        i = np.floor((local[..., 0] - spec.x_min_m) / spec.resolution_m).astype(np.int64)
        j = np.floor((local[..., 1] - spec.y_min_m) / spec.resolution_m).astype(np.int64)
        return i, j, (i >= 0) & (i < spec.nx) & (j >= 0) & (j < spec.ny)

    def cell_world_xy(self, i: np.ndarray, j: np.ndarray) -> np.ndarray:
        """World coordinates ``(M, 2)`` [m] of the centres of the cells ``(i, j)``."""
        xc, yc = self.spec.cell_centres()
        x0, y0, yaw = self.pose
        c, s = math.cos(yaw), math.sin(yaw)
        lx, ly = xc[i], yc[j]
        return np.column_stack([x0 + c * lx - s * ly, y0 + s * lx + c * ly])

    def clearance(
        self,
        states: np.ndarray,
        dt_s: float,
        *,
        threshold: float = 0.5,
        footprint: EgoFootprint | None = None,
        horizon_s: float | None = None,
        speed_margin_s: float = 0.0,
    ) -> np.ndarray:
        """Clearance [m] of each candidate ``states (K, N + 1, >=4)`` (world ``[x, y, v, yaw]``,
        ``dt_s`` apart from the observation's time) against the cells with ``p >= threshold``
        (see the module docstring); ``inf`` when nothing occupied is near. Only states up to
        ``horizon_s`` (default: the last channel's time) are checked.

        ``speed_margin_s`` > 0 charges each state its speed: the clearance is
        ``min_k (gap_k - speed_margin_s * max(v_k, 0))``, so that passing an occupied cell at speed
        ``v`` needs ``speed_margin_s * v`` metres more room than passing it slowly (the distance
        covered in that reaction time; a near miss at 7 m/s is not as safe as one at 1 m/s)."""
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
        i, j, inside = self.cell_index(np.stack([cx, cy], axis=-1))
        ch = np.broadcast_to(channel[None, :, None], i.shape)
        d = np.full(i.shape, np.inf)
        d[inside] = dist[ch[inside], i[inside], j[inside]]
        gap = d - fp.radius_m - spec.resolution_m / 2.0
        if speed_margin_s > 0.0:
            gap = gap - speed_margin_s * np.maximum(st[..., 2:3], 0.0)
        return gap.reshape(k_count, -1).min(axis=1) if gap.size else np.full(k_count, np.inf)


@dataclass
class NearRangeMemory:
    r"""Keeps what the camera saw of the road just ahead after it can no longer see it.

    Why. The camera cannot see the ground closer than about 4 m ahead of the rear axle (the
    built-in simulator's camera: 1.4 m high, 29 degrees below the horizon at the image's bottom
    row). On held-out town01 frames the occupancy network's recall at ``p >= 0.5`` is 0.28 at
    0-5 m ahead against 0.83 at 5-8 m (models/README.md), and a standing car the ego closes in
    on fades and recedes in the prediction: seen at 7 m with its rear edge half a metre too
    far, at 5 m it is placed 1-2 m too far at ``p ~ 0.4``, then not at all, and the planner
    crawls into it. What was seen further out is still there.

    Rule, one call per grid ``P`` (channel 0, the present). The *zone* is
    ``Z = {x < near_m, |y| < corridor_half_width_m}`` of the vehicle frame (the road just ahead).
    The memory is a set of world-frame points, one per zone cell the network saw with
    ``P >= support_p`` at some call: the cell centre's world position, its probability and the
    time it was seen (kept in the world frame, never resampled, so a car closing in at a
    centimetre per step moves through the grid as it should). At each call a remembered point
    counts when

    * it lies in the zone (points that fall behind the ego or out of the corridor are dropped),
    * the new grid still sees something near it, ``P >= support_p`` within
      ``support_radius_m`` (a car or pedestrian that has gone leaves no support and is forgotten
      at once), and
    * it is younger than ``max_hold_s`` (a hallucination that the network keeps half-seeing
      cannot block the road for good);

    the remembered grid ``M`` is the largest probability of the counting points per cell, and
    every time channel of the fused grid is ``max(P_c, M)`` (what is remembered is taken to stand
    still over the grid's 2 s). Then the zone cells of ``P`` with ``P >= support_p`` join the
    memory (at most ``max_points`` points, the oldest dropped first). A gap of more than
    ``max_gap_s`` between grids, or time going backwards, restarts the memory.

    ``near_m = 0`` turns it off (the grid passes through unchanged).
    """

    near_m: float = 8.0
    corridor_half_width_m: float = 2.0
    support_p: float = 0.2
    support_radius_m: float = 2.0
    max_hold_s: float = 10.0
    max_gap_s: float = 0.5
    max_points: int = 20000
    _points: np.ndarray | None = field(default=None, repr=False)  # (n, 4) [x_m, y_m, p, seen_s], world
    _time_s: float | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        require_non_negative(
            self,
            (
                "near_m",
                "corridor_half_width_m",
                "support_p",
                "support_radius_m",
                "max_hold_s",
                "max_gap_s",
            ),
        )

    def reset(self) -> None:
        """Forget everything (a new episode)."""
        self._points, self._time_s = None, None

    def fuse(self, grid: OccupancyGrid, time_s: float | None) -> OccupancyGrid:
        """The grid with the remembered zone added (see the class docstring).

        ``time_s``: the grid's time [s]; ``None`` uses no memory (and keeps none).
        """
        if self.near_m <= 0.0 or time_s is None:
            self.reset()
            return grid
        spec = grid.spec
        res = spec.resolution_m
        xc, yc = spec.cell_centres()
        rows = np.flatnonzero(xc < self.near_m)
        cols = np.flatnonzero(np.abs(yc) < self.corridor_half_width_m)
        if not len(rows) or not len(cols):
            self.reset()
            return grid
        now = grid.probs[0]
        zone = np.ix_(rows, cols)
        remembered = np.zeros((len(rows), len(cols)), dtype=np.float32)
        points = self._points
        fresh = (
            points is not None and self._time_s is not None and 0.0 <= time_s - self._time_s <= self.max_gap_s
        )
        seen = now >= self.support_p
        if fresh and points is not None and len(points) and seen.any():
            from scipy.ndimage import distance_transform_edt

            i, j, _ = grid.cell_index(points[:, :2])
            inside = (i >= rows[0]) & (i <= rows[-1]) & (j >= cols[0]) & (j <= cols[-1])
            young = time_s - points[:, 3] <= self.max_hold_s
            keep = inside & young
            if keep.any():
                gap_m = distance_transform_edt(~seen) * res
                keep[keep] &= gap_m[i[keep], j[keep]] <= self.support_radius_m
            points = points[keep]
            np.maximum.at(remembered, (i[keep] - rows[0], j[keep] - cols[0]), points[:, 2].astype(np.float32))
        else:
            points = np.zeros((0, 4))
        # what the network sees now in the zone joins the memory, at its world position
        block = now[zone]
        ii, jj = np.nonzero(block >= self.support_p)
        if len(ii):
            added = np.column_stack(
                [grid.cell_world_xy(rows[ii], cols[jj]), block[ii, jj], np.full(len(ii), float(time_s))]
            )
            points = np.concatenate([points, added])[-self.max_points :]
        self._points, self._time_s = points, float(time_s)
        if not remembered.any():
            return grid
        probs = grid.probs.copy()
        channels = np.ix_(np.arange(probs.shape[0]), rows, cols)
        probs[channels] = np.maximum(probs[channels], remembered[None])
        return OccupancyGrid(spec=spec, probs=probs, pose=grid.pose)

    def remembered_points(self) -> int:
        """How many remembered cell observations the memory holds."""
        return 0 if self._points is None else len(self._points)
