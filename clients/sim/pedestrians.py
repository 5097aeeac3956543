"""Pedestrians: walking along sidewalks and crossing at crosswalks.

Each pedestrian walks along a sidewalk at its own speed (1.0-1.5 m/s). At a sidewalk end that
has a crosswalk it crosses with probability 1/2 (otherwise it turns back); it *waits* at the
kerb until the crossing is safe — no vehicle (NPC or ego) over the crosswalk or due to reach
it within 4 s (plus 6 m) — then walks across and continues on the opposite sidewalk, away from
the junction. While a crosswalk is occupied, vehicles treat it as a stop point.

State is vectorised: per pedestrian a mode (walk / wait / cross), the path it is on (a
sidewalk, or crosswalk ``c`` as path ``n_sidewalks + c``), arc length ``s`` along it,
direction ``+-1`` and speed. Only the few
pedestrians that reach a path end in a step are handled one by one.
"""

from __future__ import annotations

import numpy as np

from clients.sim.builder import CROSSWALK_WIDTH_M, Town
from clients.sim.geometry import PolylineSet

__all__ = ["CROSS", "WAIT", "WALK", "Pedestrians"]

WALK, WAIT, CROSS = 0, 1, 2
PED_LENGTH_M = 0.5
PED_WIDTH_M = 0.6
MAX_WAIT_S = 30.0
CHECK_EVERY = 4
"""Waiting pedestrians look for a safe gap every this many steps (5 Hz at 20 Hz)."""


class Pedestrians:
    """Vectorised pedestrians of one episode.

    Args:
        town: sidewalks and crosswalks.
        n: number of pedestrians.
        rng: the episode's generator.
    """

    def __init__(self, town: Town, n: int, rng: np.random.Generator):
        self.town = town
        self.rng = rng
        # One packed set: sidewalks first, then crosswalks (crosswalk c is path n_sidewalks + c).
        self.n_sidewalks = len(town.sidewalks)
        self.paths = PolylineSet([sw.points for sw in town.sidewalks] + [cw.points for cw in town.crosswalks])
        walk_len = self.paths.length[: self.n_sidewalks]
        self.n = n
        self.path = rng.choice(self.n_sidewalks, size=n, p=walk_len / walk_len.sum()).astype(np.int64)
        self.s = rng.uniform(0.0, 1.0, n) * self.paths.length[self.path]
        self.dir = rng.choice([-1.0, 1.0], size=n)
        self.speed = rng.uniform(1.0, 1.5, n)
        self.height = rng.uniform(1.6, 1.85, n)
        palette = np.array(
            [[180, 40, 40], [40, 80, 170], [60, 60, 60], [200, 200, 190], [40, 130, 70], [230, 160, 40]]
        )
        self.color = palette[rng.integers(0, len(palette), n)].astype(np.uint8)
        self.mode = np.full(n, WALK, dtype=np.int64)
        self.wait_s = np.zeros(n)
        self.target = np.zeros(n, dtype=np.int64)  # sidewalk to join after crossing
        self.target_end = np.zeros(n, dtype=np.int64)  # its end (0: s = 0, 1: s = L)
        self.occupancy = np.zeros(len(town.crosswalks), dtype=np.int64)
        self.sidewalk_cw = np.array([sw.crosswalk_at for sw in town.sidewalks], dtype=np.int64).reshape(-1, 2)
        cw = town.crosswalks
        self.cw_centre = np.array([c.points.mean(axis=0) for c in cw]).reshape(-1, 2)
        self.cw_lanes = [np.array([ln for ln, _ in c.lanes]) for c in cw]
        self.cw_s = [np.array([s for _, s in c.lanes]) for c in cw]
        self.xy = np.zeros((n, 2))
        self.yaw = np.zeros(n)
        self.step_count = 0
        self._update_pose(np.ones(n, dtype=bool))

    def _update_pose(self, changed: np.ndarray) -> None:
        """Positions and headings of the pedestrians flagged in ``changed``."""
        if changed.any():
            xy, h = self.paths.sample(self.path[changed], self.s[changed])
            self.xy[changed] = xy
            self.yaw[changed] = np.where(self.dir[changed] > 0, h, h + np.pi)

    def stop_points(self) -> tuple[np.ndarray, np.ndarray]:
        """``(lanes, s)`` where vehicles must stop (front bumper) for occupied crosswalks."""
        occ = np.flatnonzero(self.occupancy > 0)
        if len(occ) == 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0)
        lanes = np.concatenate([self.cw_lanes[c] for c in occ])
        s = np.concatenate([self.cw_s[c] for c in occ]) - CROSSWALK_WIDTH_M / 2.0 - 1.0
        return lanes, s

    def step(self, dt_s: float, is_safe) -> None:
        """Advance by ``dt_s``. ``is_safe(crosswalk_ids) -> bool array`` tells where crossing may start."""
        if self.n == 0:
            return
        moving = self.mode != WAIT
        changed = moving.copy()
        self.s = np.where(moving, self.s + self.dir * self.speed * dt_s, self.s)
        length = self.paths.length[self.path]
        done = moving & ((self.s <= 0.0) | (self.s >= length))
        for i in np.flatnonzero(done):
            self.s[i] = min(max(self.s[i], 0.0), length[i])
            if self.mode[i] == CROSS:
                self._finish_crossing(i)
            else:
                self._at_sidewalk_end(i)
        self.step_count += 1
        waiting = np.flatnonzero(self.mode == WAIT)
        self.wait_s[waiting] += dt_s
        if len(waiting) and self.step_count % CHECK_EVERY == 0:
            ends = (self.s[waiting] > 0.0).astype(np.int64)
            cws = self.sidewalk_cw[self.path[waiting], ends]
            uniq, inv = np.unique(cws, return_inverse=True)
            safe = is_safe(uniq)[inv]
            for m, i in enumerate(waiting):
                if safe[m]:
                    self._start_crossing(i, int(cws[m]), int(ends[m]))
                elif self.wait_s[i] > MAX_WAIT_S:
                    self.mode[i] = WALK
                    self.dir[i] = -self.dir[i]
        self._update_pose(changed | (self.mode != WAIT))

    def _at_sidewalk_end(self, i: int) -> None:
        end = 0 if self.s[i] <= 0.0 else 1
        cw = self.town.sidewalks[self.path[i]].crosswalk_at[end]
        if cw >= 0 and self.rng.random() < 0.5:
            self.mode[i] = WAIT
            self.wait_s[i] = 0.0
        else:
            self.dir[i] = -self.dir[i]

    def _start_crossing(self, i: int, cw: int, end: int) -> None:
        sw = self.town.sidewalks[self.path[i]]
        self.target[i] = sw.opposite
        self.target_end[i] = end
        self.mode[i] = CROSS
        self.path[i] = self.n_sidewalks + cw
        L = self.paths.length[self.path[i]]
        self.s[i], self.dir[i] = (0.0, 1.0) if sw.side == 0 else (L, -1.0)
        self.occupancy[cw] += 1

    def _finish_crossing(self, i: int) -> None:
        self.occupancy[self.path[i] - self.n_sidewalks] -= 1
        self.mode[i] = WALK
        self.path[i] = self.target[i]
        if self.target_end[i] == 0:
            self.s[i], self.dir[i] = 0.0, 1.0
        else:
            self.s[i], self.dir[i] = self.paths.length[self.path[i]], -1.0
