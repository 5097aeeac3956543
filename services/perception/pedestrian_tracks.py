r"""Pedestrian tracks: a pedestrian the detector stops seeing is not gone.

Why. The image detector (:mod:`services.perception.pedestrians`) finds a pedestrian crossing
from the left well at 8-40 m, but closer in front of the car it can lose it: in a trace of
busy_town r09 (seeds 124 and 125) a pedestrian walking across the ego's lane at 1.0 m/s was
detected at p 0.6-0.9 in every frame from 12 m down to 8.0 m ahead, then not at all from 7.8 m
on (its foot point still well inside the image); the occupancy network gave it p < 0.3 there,
the planner saw a free road, accelerated, and hit it 1.3 s later at 4.1 m/s. Below about 4 m
ahead of the rear axle the camera cannot see the ground at all. A tracker keeps what was seen.

Rule (one :meth:`PedestrianTracks.update` per observation of one vehicle, detections placed on
the ground in the vehicle frame):

1. The detections go to the world frame with the ego pose ``(x, y, yaw)``:
   ``p_w = (x, y) + R(yaw) p_v``.
2. *Association*: each track's position predicted to now, ``p + v (t - t_seen)``, is matched to
   the nearest detection within the gate ``max(gate_m, gate_range_fraction * range)`` (greedy,
   nearest pairs first; the gate of the evaluation's matching). A matched track takes the
   detection's position; an unmatched detection starts a new track.
3. *Velocity*: the least-squares slope of the track's world positions over its last
   ``velocity_window_s`` (``v = sum (t_i - t̄)(p_i - p̄) / sum (t_i - t̄)^2``), zero with fewer
   than ``min_hits`` positions or while they span less than ``min_velocity_span_s``, its norm
   clipped to ``max_speed_mps`` (a pedestrian's).
4. *Coasting*: a track seen in at least ``min_hits`` observations (a confirmed one; a single
   false detection never coasts), last seen within ``coast_range_m`` of the ego (the loss that
   matters: close in front; far out there is time to see it again), that has no detection now
   is reported at its predicted position for up to ``coast_s`` after it was last seen, then
   dropped; an unconfirmed one is dropped once unmatched for more than ``unconfirmed_drop_s``.
   A coasted position within ``duplicate_m`` of a detection of this observation is not reported
   and its track dropped: the detector sees a pedestrian there (its placement jumped past the gate
   and a new track took it; on sloping roads the flat-ground placement jitters, and without
   this one pedestrian left a trail of coasted copies).

:meth:`update` returns the coasted tracks' positions in the vehicle frame and how long each has
been coasted; the perception service paints them like detections, with a disc that grows by
``growth_mps`` per second coasted (the velocity's error). The detections themselves are painted
as before: only what the detector has just lost is added.

State is per vehicle (:class:`VehicleTracks` keeps at most ``max_vehicles``, the least recently
updated dropped first) and restarts when the episode id changes, time goes backwards or more
than ``max_gap_s`` passes between observations. A vehicle that moves to another perception
replica starts afresh there (its tracks are lost for at most ``coast_s``; docs/architecture.md).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from services.core.checks import require_non_negative

__all__ = ["CoastedPedestrians", "PedestrianTracks", "TrackSettings", "VehicleTracks"]


@dataclass(frozen=True)
class TrackSettings:
    """The tracker's constants (module docstring).

    Attributes:
        coast_s: how long a confirmed track is reported after its last detection [s] (0: off).
        coast_range_m: only a track last seen within this range of the ego coasts [m].
        duplicate_m: a coasted position this close to a detection is a copy, dropped [m].
        min_hits: detections that confirm a track (and the fewest for a velocity).
        gate_m, gate_range_fraction: association gate ``max(gate_m, fraction * range)`` [m].
        velocity_window_s: positions of the last this many seconds give the velocity [s].
        min_velocity_span_s: the velocity stays zero until those positions span this long [s]
            (a slope over a few frames of placement noise is no speed).
        max_speed_mps: the velocity's norm is clipped to this [m/s].
        unconfirmed_drop_s: an unconfirmed track is dropped when unseen this long [s].
        growth_mps: the painted disc grows by this per second coasted [m/s].
        max_tracks: most tracks per vehicle (the oldest-seen dropped first).
        max_gap_s: a longer gap between observations restarts the tracks [s].
    """

    coast_s: float = 2.0
    coast_range_m: float = 12.0
    duplicate_m: float = 2.0
    min_hits: int = 4
    gate_m: float = 1.0
    gate_range_fraction: float = 0.1
    velocity_window_s: float = 0.8
    min_velocity_span_s: float = 0.4
    max_speed_mps: float = 3.0
    unconfirmed_drop_s: float = 0.3
    growth_mps: float = 0.3
    max_tracks: int = 64
    max_gap_s: float = 1.0

    def __post_init__(self) -> None:
        require_non_negative(
            self,
            (
                "coast_s",
                "coast_range_m",
                "duplicate_m",
                "gate_m",
                "gate_range_fraction",
                "velocity_window_s",
                "min_velocity_span_s",
                "max_speed_mps",
                "unconfirmed_drop_s",
                "growth_mps",
                "max_gap_s",
            ),
        )
        if self.min_hits < 2 or self.max_tracks < 1:
            raise ValueError(
                f"TrackSettings: min_hits must be >= 2 and max_tracks >= 1, got {self.min_hits}, {self.max_tracks}"
            )


@dataclass(frozen=True)
class CoastedPedestrians:
    """What :meth:`PedestrianTracks.update` adds to the detections: ``xy_m (n, 2)`` in the vehicle
    frame and ``coasted_s (n,)``, the time since each was last detected [s]."""

    xy_m: np.ndarray
    coasted_s: np.ndarray

    def __len__(self) -> int:
        return len(self.xy_m)


@dataclass
class _Track:
    times_s: list[float]
    xy_m: list[np.ndarray]  # world positions, one per detection
    range_m: float  # from the ego at the last detection
    hits: int = 1

    @property
    def last_time_s(self) -> float:
        return self.times_s[-1]

    def velocity(self, cfg: TrackSettings) -> np.ndarray:
        t = np.asarray(self.times_s)
        keep = t >= t[-1] - cfg.velocity_window_s
        if keep.sum() < cfg.min_hits or t[-1] - t[keep][0] < cfg.min_velocity_span_s - 1e-9:
            return np.zeros(2)
        t, p = t[keep], np.asarray(self.xy_m)[keep]
        dt = t - t.mean()
        denom = float((dt**2).sum())
        if denom <= 1e-12:
            return np.zeros(2)
        v = (dt[:, None] * (p - p.mean(axis=0))).sum(axis=0) / denom
        speed = float(np.hypot(*v))
        return v * (cfg.max_speed_mps / speed) if speed > cfg.max_speed_mps else v

    def predict(self, time_s: float, cfg: TrackSettings) -> np.ndarray:
        return self.xy_m[-1] + self.velocity(cfg) * (time_s - self.last_time_s)

    def add(self, time_s: float, xy_m: np.ndarray, range_m: float, cfg: TrackSettings) -> None:
        self.times_s.append(time_s)
        self.xy_m.append(xy_m)
        self.range_m = range_m
        self.hits += 1
        cut = next((i for i, t in enumerate(self.times_s) if t >= time_s - cfg.velocity_window_s - 1e-9), 0)
        del self.times_s[:cut], self.xy_m[:cut]


@dataclass
class PedestrianTracks:
    """The pedestrian tracks of one vehicle (module docstring)."""

    settings: TrackSettings = field(default_factory=TrackSettings)
    _tracks: list[_Track] = field(default_factory=list, repr=False)
    _time_s: float | None = field(default=None, repr=False)
    coasting: int = 0
    """How many tracks the last :meth:`update` coasted."""

    def reset(self) -> None:
        """Forget every track (a new episode)."""
        self._tracks, self._time_s, self.coasting = [], None, 0

    def __len__(self) -> int:
        return len(self._tracks)

    def update(
        self, time_s: float, ego_pose: tuple[float, float, float], detections_xy_m: np.ndarray
    ) -> CoastedPedestrians:
        """Take this observation's detections ``(n, 2)`` (vehicle frame [m]) at ``time_s`` [s] with
        the ego pose ``(x_m, y_m, yaw_rad)`` (world); return the coasted tracks (module docstring)."""
        cfg = self.settings
        if not math.isfinite(time_s) or not all(math.isfinite(v) for v in ego_pose):
            raise ValueError(f"pedestrian tracks: time {time_s} and pose {ego_pose} must be finite")
        if self._time_s is not None and not (0.0 <= time_s - self._time_s <= cfg.max_gap_s):
            self.reset()
        self._time_s = time_s
        x0, y0, yaw = ego_pose
        c, s = math.cos(yaw), math.sin(yaw)
        det_v = np.asarray(detections_xy_m, dtype=float).reshape(-1, 2)
        det_v = det_v[np.isfinite(det_v).all(axis=1)]
        det_w = np.column_stack(
            [x0 + c * det_v[:, 0] - s * det_v[:, 1], y0 + s * det_v[:, 0] + c * det_v[:, 1]]
        )
        det_range = np.hypot(det_v[:, 0], det_v[:, 1])
        gate = np.maximum(cfg.gate_m, cfg.gate_range_fraction * det_range)
        matched = self._associate(time_s, det_w, det_range, gate)
        for k in sorted(set(range(len(det_w))) - set(matched.values())):
            self._tracks.append(_Track(times_s=[time_s], xy_m=[det_w[k]], range_m=float(det_range[k])))
        coasted_w, ages = [], []
        kept: list[_Track] = []
        for i, track in enumerate(self._tracks):
            age = time_s - track.last_time_s
            if i in matched or age <= 1e-9:
                kept.append(track)
            elif track.hits >= cfg.min_hits and age <= cfg.coast_s and track.range_m <= cfg.coast_range_m:
                where = track.predict(time_s, cfg)
                if len(det_w) and (np.linalg.norm(det_w - where, axis=1) <= cfg.duplicate_m).any():
                    continue  # a detection is there now: a duplicate of the track that took it
                kept.append(track)
                coasted_w.append(where)
                ages.append(age)
            elif track.hits < cfg.min_hits and age <= cfg.unconfirmed_drop_s:
                kept.append(track)
        kept.sort(key=lambda tr: tr.last_time_s, reverse=True)
        self._tracks = kept[: cfg.max_tracks]
        self.coasting = len(coasted_w)
        if not coasted_w:
            return CoastedPedestrians(np.zeros((0, 2)), np.zeros(0))
        rel = np.asarray(coasted_w) - np.array([x0, y0])
        xy_v = np.column_stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]])
        return CoastedPedestrians(xy_v, np.asarray(ages))

    def _associate(
        self, time_s: float, det_w: np.ndarray, det_range: np.ndarray, gate: np.ndarray
    ) -> dict[int, int]:
        """``{track index: detection index}``: greedy nearest pairs within each detection's
        ``gate`` [m]; the matched tracks take their detection (world ``det_w``, range from the
        ego ``det_range``)."""
        cfg = self.settings
        if not self._tracks or len(det_w) == 0:
            return {}
        pred = np.array([track.predict(time_s, cfg) for track in self._tracks])
        dist = np.linalg.norm(pred[:, None, :] - det_w[None], axis=-1)
        dist[dist > gate[None]] = np.inf
        matched: dict[int, int] = {}
        for flat in np.argsort(dist, axis=None):
            i, k = divmod(int(flat), len(det_w))
            if not np.isfinite(dist[i, k]):
                break
            if i in matched or k in matched.values():
                continue
            matched[i] = k
            if self._tracks[i].last_time_s < time_s:
                self._tracks[i].add(time_s, det_w[k], float(det_range[k]), cfg)
        return matched


@dataclass
class VehicleTracks:
    """:class:`PedestrianTracks` per vehicle, restarted with a new episode id; at most
    ``max_vehicles`` vehicles (the least recently updated forgotten first)."""

    settings: TrackSettings = field(default_factory=TrackSettings)
    max_vehicles: int = 256
    _by_vehicle: OrderedDict[str, tuple[str, PedestrianTracks]] = field(
        default_factory=OrderedDict, repr=False
    )

    def __len__(self) -> int:
        return len(self._by_vehicle)

    def update(
        self,
        vehicle_id: str,
        episode_id: str,
        time_s: float,
        ego_pose: tuple[float, float, float],
        detections_xy_m: np.ndarray,
    ) -> CoastedPedestrians:
        """:meth:`PedestrianTracks.update` of ``vehicle_id``'s tracks (fresh ones for a new
        ``episode_id``)."""
        entry = self._by_vehicle.pop(vehicle_id, None)
        if entry is None or entry[0] != episode_id:
            entry = (episode_id, PedestrianTracks(self.settings))
        self._by_vehicle[vehicle_id] = entry
        while len(self._by_vehicle) > self.max_vehicles:
            self._by_vehicle.popitem(last=False)
        return entry[1].update(time_s, ego_pose, detections_xy_m)

    def coasting(self, vehicle_id: str) -> int:
        """How many of ``vehicle_id``'s tracks its last update coasted (0 for an unknown vehicle)."""
        entry = self._by_vehicle.get(vehicle_id)
        return 0 if entry is None else entry[1].coasting
