"""Episode events: collisions, lane invasions, route completion, distance.

* Collision: the ego's oriented box overlaps an NPC vehicle's or a pedestrian's box
  (separating-axis test, :func:`~clients.sim.geometry.boxes_overlap`), after a cheap
  bounding-circle prefilter.
* Lane invasion: the ego is *invading* in a step when (a) a body corner is off the asphalt
  (leaving the road / mounting a kerb), or (b) its centre lies on a lane whose direction is
  opposite to the ego's heading (driving on the wrong side), or (c) a corner lies on an
  opposing lane separated by a *solid* centre marking. Each maximal run of invading steps is
  one invasion; a new one is only counted after :data:`CLEAR_STEPS` clean steps.
* Success: the ego's rear axle within 7.5 m of the destination (and the route progress at
  least 30 m short of the end, so a route passing near its destination early does not count).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from clients.sim.geometry import boxes_overlap
from clients.sim.network import RoadNetwork
from clients.sim.raster import EventRasters

__all__ = ["CLEAR_STEPS", "SUCCESS_RADIUS_M", "CollisionHit", "LaneInvasionDetector", "find_collisions"]

CLEAR_STEPS = 10
"""Clean steps (0.5 s at 20 Hz) needed before a new lane invasion can be counted."""
SUCCESS_RADIUS_M = 7.5
"""Route completion radius [m]."""
_CORNER_INSET_M = 0.1


@dataclass(frozen=True)
class CollisionHit:
    """One overlapping actor: ``kind`` ``"vehicle"`` or ``"pedestrian"`` and its index."""

    kind: str
    index: int


def find_collisions(
    ego_xy: np.ndarray,
    ego_yaw: float,
    ego_len: float,
    ego_wid: float,
    xy: np.ndarray,
    yaw: np.ndarray,
    length: np.ndarray,
    width: np.ndarray,
) -> np.ndarray:
    """Indices of the boxes ``(xy, yaw, length, width)`` that overlap the ego box."""
    if len(xy) == 0:
        return np.zeros(0, dtype=np.int64)
    reach = 0.5 * (math.hypot(ego_len, ego_wid) + np.hypot(length, width))
    near = np.flatnonzero(np.hypot(xy[:, 0] - ego_xy[0], xy[:, 1] - ego_xy[1]) <= reach)
    if len(near) == 0:
        return near
    hit = boxes_overlap(ego_xy, ego_yaw, ego_len, ego_wid, xy[near], yaw[near], length[near], width[near])
    return near[hit]


class LaneInvasionDetector:
    """Counts distinct lane invasions of the ego (see the module docstring for the rule)."""

    def __init__(self, network: RoadNetwork, rasters: EventRasters):
        self.net = network
        self.rasters = rasters
        self.seg_heading = np.arctan2(network.seg_u[:, 1], network.seg_u[:, 0])
        self.solid_left = np.array([ln.left_marking == "solid" for ln in network.lanes])
        self.count = 0
        self.active = False
        self.clean = CLEAR_STEPS
        self.last_kind = ""

    def check(self, cx: float, cy: float, yaw: float, length: float, width: float) -> str:
        """Why the ego box is invading now (``"off_road"``, ``"wrong_side"``, ``"solid_line"``) or ``""``."""
        ras = self.rasters
        x0, y0 = ras.origin_xy_m
        res = ras.resolution_m
        rows, cols = ras.drivable.shape
        c, s = math.cos(yaw), math.sin(yaw)
        hl, hw = length / 2.0 - _CORNER_INSET_M, width / 2.0 - _CORNER_INSET_M
        cells = []
        for a, b in ((hl, hw), (hl, -hw), (-hl, -hw), (-hl, hw), (0.0, 0.0)):  # corners, then the centre
            i = int((cy + a * s + b * c - y0) // res)
            j = int((cx + a * c - b * s - x0) // res)
            if not (0 <= i < rows and 0 <= j < cols):
                return "off_road"
            cells.append((i, j))
        if not all(ras.drivable[i, j] for i, j in cells[:4]):
            return "off_road"
        segs = [int(ras.segment[i, j]) for i, j in cells]
        opposing = [k >= 0 and math.cos(yaw - self.seg_heading[k]) < -0.2 for k in segs]
        if opposing[4]:
            return "wrong_side"
        if any(
            opp and self.solid_left[self.net.seg_lane[k]]
            for opp, k in zip(opposing[:4], segs[:4], strict=True)
        ):
            return "solid_line"
        return ""

    def update(self, cx: float, cy: float, yaw: float, length: float, width: float) -> str:
        """Check one step; returns the invasion kind when a *new* invasion starts, else ``""``."""
        kind = self.check(cx, cy, yaw, length, width)
        if kind:
            self.clean = 0
            if not self.active:
                self.active = True
                self.count += 1
                self.last_kind = kind
                return kind
            return ""
        self.clean += 1
        if self.clean >= CLEAR_STEPS:
            self.active = False
        return ""
