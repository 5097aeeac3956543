"""Constant-velocity extrapolation of the occupancy network's present channel (a blob tracker).

The occupancy network's future channels are weak (held-out recall at p >= 0.5: 0.45 at +0.5 s,
0.33 at +1 s, 0.14 at +2 s, against 0.53 at +0 s; models/README.md): a car crossing from the
side is seen where it is, but not where it will be when the ego gets there. This module tracks
what the present channel sees and adds each moving blob's constant-velocity future to the
future channels. It uses only what the agent has: the grids of successive observations and
their poses (the ego's own odometry); no ground truth.

Per update (:meth:`OccupancyMotion.update`, once per observation of one vehicle):

1. *Blobs*: the 8-connected components of ``p_0 >= threshold`` (the present channel) with at
   least ``min_cells`` cells; each blob's centroid ``c`` in the world frame (the grid's pose).
   Blobs that touch the grid's near edge rows closer than ``near_blind_m`` ahead, or its side
   or far edges, are tracked but never extrapolated: a blob the view cuts grows or shrinks as
   the ego moves, so its centroid moves without the object moving.
2. *Association*: each track (its last centroid ``c_j`` at ``t_j`` and velocity ``v_j``)
   predicts ``c_j + v_j (t - t_j)``; pairs (track, blob) closer than ``gate_m`` are matched
   greedily by distance; unmatched blobs start tracks; tracks unseen for longer than
   ``max_gap_s`` end.
3. *Velocity*: the least-squares slope of the track's centroids over the last ``window_s``,
   ``v = sum (t_i - t_bar)(c_i - c_bar) / sum (t_i - t_bar)^2``, once they span at least
   ``min_span_s``.
4. *Extrapolation*: a blob whose track moves at ``min_speed_mps <= |v| <= max_speed_mps`` is
   copied, cell by cell with its probabilities, into every future channel ``tau > 0`` shifted by
   ``v * tau`` (rotated into the vehicle frame, rounded to cells): ``p_tau' = max(p_tau, shifted
   p_0)``. The network's own future channels are kept; the tracker only adds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from services.core.checks import require_non_negative
from services.core.occupancy import OccupancyGrid

__all__ = ["OccupancyMotion"]


@dataclass
class _Track:
    times_s: list[float]
    centroids_xy_m: list[tuple[float, float]]
    velocity_xy_mps: tuple[float, float] = (0.0, 0.0)

    @property
    def last_time_s(self) -> float:
        return self.times_s[-1]

    def predict(self, time_s: float) -> np.ndarray:
        dt = time_s - self.last_time_s
        return np.asarray(self.centroids_xy_m[-1]) + dt * np.asarray(self.velocity_xy_mps)


@dataclass
class OccupancyMotion:
    """Blob tracker over successive occupancy grids of one vehicle (module docstring).

    Attributes:
        threshold: probability from which a present-channel cell is part of a blob.
        min_speed_mps: blobs slower than this are not extrapolated [m/s]; 0 turns the tracker off.
        max_speed_mps: nor faster than this (an association error) [m/s].
        min_cells: smallest blob [cells].
        gate_m: largest distance between a track's predicted and a blob's centroid to match [m].
        window_s: the velocity is fitted over this much of the track's history [s].
        min_span_s: no velocity before the history spans this long [s].
        max_gap_s: a track unseen for longer ends [s].
        near_blind_m: blobs with a cell closer than this ahead are not extrapolated [m] (the
            camera sees no ground closer than ~4 m, so such blobs are cut by the view).
    """

    threshold: float = 0.5
    min_speed_mps: float = 0.0
    max_speed_mps: float = 20.0
    min_cells: int = 3
    gate_m: float = 2.0
    window_s: float = 0.6
    min_span_s: float = 0.3
    max_gap_s: float = 0.3
    near_blind_m: float = 4.0
    _tracks: list[_Track] = field(default_factory=list, repr=False)
    _time_s: float | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if not (0.0 < self.threshold <= 1.0):
            raise ValueError(f"threshold must be in (0, 1], got {self.threshold}")
        require_non_negative(
            self, ("min_speed_mps", "max_speed_mps", "gate_m", "window_s", "min_span_s", "max_gap_s")
        )
        if self.min_cells < 1:
            raise ValueError(f"min_cells must be >= 1, got {self.min_cells}")

    @property
    def enabled(self) -> bool:
        return self.min_speed_mps > 0.0

    def reset(self) -> None:
        """Forget every track (a new episode)."""
        self._tracks, self._time_s = [], None

    def velocities(self) -> list[tuple[float, float]]:
        """The current tracks' world-frame velocities [m/s] (for tests and traces)."""
        return [t.velocity_xy_mps for t in self._tracks]

    def update(self, grid: OccupancyGrid, time_s: float | None) -> OccupancyGrid:
        """Track the grid's present-channel blobs and return the grid with the moving ones
        extrapolated into its future channels (module docstring). ``time_s``: the grid's time
        [s]; ``None`` (no clock) or a step back in time resets the tracks and returns ``grid``."""
        if not self.enabled or time_s is None or (self._time_s is not None and time_s <= self._time_s):
            self.reset()
            return grid
        self._time_s = float(time_s)
        matched = self._associate(self._blobs(grid), float(time_s))
        spec = grid.spec
        taus = np.asarray(spec.times_s, dtype=float)
        if len(taus) < 2 or not matched:
            return grid
        probs = None
        yaw = grid.pose[2]
        c, s = math.cos(yaw), math.sin(yaw)
        for blob, track in matched:
            if track is None or not blob["extrapolate"]:
                continue
            vx, vy = track.velocity_xy_mps
            speed = math.hypot(vx, vy)
            if not (self.min_speed_mps <= speed <= self.max_speed_mps):
                continue
            lvx, lvy = c * vx + s * vy, -s * vx + c * vy  # into the vehicle frame
            ii, jj = blob["cells"]
            values = grid.probs[0][ii, jj]
            if probs is None:
                probs = grid.probs.copy()
            for ch in range(1, len(taus)):
                di = int(round(lvx * taus[ch] / spec.resolution_m))
                dj = int(round(lvy * taus[ch] / spec.resolution_m))
                ni, nj = ii + di, jj + dj
                inside = (ni >= 0) & (ni < spec.nx) & (nj >= 0) & (nj < spec.ny)
                np.maximum.at(probs[ch], (ni[inside], nj[inside]), values[inside])
        if probs is None:
            return grid
        return OccupancyGrid(spec=spec, probs=probs, pose=grid.pose)

    def _blobs(self, grid: OccupancyGrid) -> list[dict]:
        from scipy.ndimage import label

        spec = grid.spec
        mask = grid.probs[0] >= self.threshold
        if not mask.any():
            return []
        labels, count = label(mask, structure=np.ones((3, 3), dtype=bool))
        xc, yc = spec.cell_centres()
        x0, y0, yaw = grid.pose
        c, s = math.cos(yaw), math.sin(yaw)
        near_rows = int(np.searchsorted(xc, self.near_blind_m))
        out = []
        for k in range(1, count + 1):
            ii, jj = np.nonzero(labels == k)
            if len(ii) < self.min_cells:
                continue
            lx, ly = float(xc[ii].mean()), float(yc[jj].mean())
            cut = (
                ii.min() < max(near_rows, 1)
                or ii.max() >= spec.nx - 1
                or jj.min() == 0
                or jj.max() >= spec.ny - 1
            )
            out.append(
                {
                    "cells": (ii, jj),
                    "xy": np.array([x0 + c * lx - s * ly, y0 + s * lx + c * ly]),
                    "extrapolate": not cut,
                }
            )
        return out

    def _associate(self, blobs: list[dict], time_s: float) -> list[tuple[dict, _Track | None]]:
        """Match ``blobs`` to the tracks (module docstring, steps 2-3); each blob with its track
        once that has a velocity (its history spans ``min_span_s``), else None."""
        tracks = [t for t in self._tracks if time_s - t.last_time_s <= self.max_gap_s]
        pairs = []
        for ti, track in enumerate(tracks):
            predicted = track.predict(time_s)
            for bi, blob in enumerate(blobs):
                d = float(np.hypot(*(blob["xy"] - predicted)))
                if d <= self.gate_m:
                    pairs.append((d, ti, bi))
        used_t: set[int] = set()
        matched: dict[int, _Track] = {}
        for _, ti, bi in sorted(pairs):
            if ti in used_t or bi in matched:
                continue
            used_t.add(ti)
            matched[bi] = tracks[ti]
        new_tracks = [t for i, t in enumerate(tracks) if i in used_t]
        result: list[tuple[dict, _Track | None]] = []
        for bi, blob in enumerate(blobs):
            track = matched.get(bi)
            xy = (float(blob["xy"][0]), float(blob["xy"][1]))
            if track is None:
                new_tracks.append(_Track(times_s=[time_s], centroids_xy_m=[xy]))
                result.append((blob, None))
                continue
            track.times_s.append(time_s)
            track.centroids_xy_m.append(xy)
            keep = [i for i, t in enumerate(track.times_s) if time_s - t <= self.window_s + 1e-9]
            track.times_s = [track.times_s[i] for i in keep]
            track.centroids_xy_m = [track.centroids_xy_m[i] for i in keep]
            track.velocity_xy_mps = self._fit(track)
            result.append((blob, track if track.times_s[-1] - track.times_s[0] >= self.min_span_s else None))
        self._tracks = new_tracks
        return result

    @staticmethod
    def _fit(track: _Track) -> tuple[float, float]:
        t = np.asarray(track.times_s)
        xy = np.asarray(track.centroids_xy_m)
        if len(t) < 2:
            return (0.0, 0.0)
        tc = t - t.mean()
        denom = float((tc * tc).sum())
        if denom <= 0.0:
            return (0.0, 0.0)
        v = (tc[:, None] * (xy - xy.mean(axis=0))).sum(axis=0) / denom
        return (float(v[0]), float(v[1]))
