"""The still scene: a slow ego stops believing the predicted motion of a scene that does not move.

The occupancy network's future channels predict where the cars in view will be in 0.5-2 s,
learnt from demonstrations in which cars mostly drive on. A car that stands yielding to the ego
at a junction is predicted to move off into the ego's path, every frame, for as long as it
stands; the ego's candidates through that predicted path are inadmissible, the ego waits for the
car, the car waits for the ego, and both wait until the step limit (the courtesy deadlock of
models/README.md, nineteenth round). What the ego can see is that nothing near it has moved
for seconds.

Rule (:meth:`StillScene.update`, once per plan of one vehicle). While the ego is slower than
``slow_speed_mps`` (standing, or crawling up to a junction), the present channel's occupied cells
(``p_0 >= threshold``) within ``radius_m`` of the rear axle and from ``near_blind_m`` ahead are
kept, in world coordinates (the ego's odometry), once every ``sample_s``, for the last
``still_s``. When they span ``still_s`` and every one of those sets, drawn into the current
grid, differs from the current one in at most ``max_changed_cells`` cells (cells of either with
no cell of the other in their 8-neighbourhood; old cells the ego has since driven out of the
compared part of the view are not counted), the scene is *still*: every
future channel is replaced by the present one within ``radius_m``, ``p_tau = p_0`` there (what
stands is predicted to go on standing; beyond ``radius_m`` the network's future channels are
kept, so a car coming from far away still counts where it is predicted to be). The present
channel is never changed, so what stands is as inadmissible to drive into as ever; only its
predicted motion is dropped.

The scene is judged again at every plan: once something near the ego moves, the network's
future channels count again. When the ego speeds up past ``slow_speed_mps`` from a still scene,
the rule holds for ``release_s`` while it is slower than ``release_speed_mps``: without the
release the first metres of the move would bring back the predicted motion that held it.
It ends at ``release_speed_mps``, after ``release_s``, or at a new episode (:meth:`reset`).

``still_s = 0`` turns it off. It uses only the agent's own grids, speed and odometry.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from services.core.checks import require_non_negative
from services.core.occupancy import OccupancyGrid

__all__ = ["StillScene"]


@dataclass
class StillScene:
    """Per-vehicle still-scene detector and future-channel override (module docstring).

    Attributes:
        still_s: how long the local present channel must stay unchanged [s]; 0 turns it off.
        radius_m: the local region around the rear axle [m].
        threshold: probability from which a present-channel cell counts as occupied.
        max_changed_cells: largest symmetric difference [cells] that still counts as unchanged.
        slow_speed_mps: the scene is watched while the ego is slower than this [m/s].
        near_blind_m: cells closer than this ahead are not compared once out of view [m] (the
            camera sees no ground closer than ~4 m, so what the ego drives up to leaves the view).
        release_s: how long the rule holds once the ego moves off [s] ...
        release_speed_mps: ... below this speed [m/s].
        sample_s: the present channel is stored once per this interval [s] (the comparison is
            against every stored set, so this bounds its cost).
    """

    still_s: float = 0.0
    radius_m: float = 15.0
    threshold: float = 0.6
    max_changed_cells: int = 4
    slow_speed_mps: float = 1.0
    near_blind_m: float = 4.0
    release_s: float = 3.0
    release_speed_mps: float = 2.0
    sample_s: float = 0.5
    _masks: deque = field(default_factory=deque, init=False, repr=False)
    _release_until_s: float | None = field(default=None, init=False, repr=False)
    _last_time_s: float | None = field(default=None, init=False, repr=False)
    _still: bool = field(default=False, init=False, repr=False)
    _active: bool = field(default=False, init=False, repr=False)

    def __post_init__(self) -> None:
        require_non_negative(
            self,
            (
                "still_s",
                "radius_m",
                "slow_speed_mps",
                "near_blind_m",
                "release_s",
                "release_speed_mps",
                "sample_s",
            ),
        )
        if not (0.0 < self.threshold <= 1.0):
            raise ValueError(f"threshold must be in (0, 1], got {self.threshold}")
        if self.max_changed_cells < 0:
            raise ValueError(f"max_changed_cells must be >= 0, got {self.max_changed_cells}")

    @property
    def enabled(self) -> bool:
        return self.still_s > 0.0

    @property
    def active(self) -> bool:
        """Whether the last :meth:`update` replaced the future channels."""
        return self._active

    def reset(self) -> None:
        """Forget the stored masks and any release (a new episode)."""
        self._masks.clear()
        self._release_until_s = None
        self._last_time_s = None
        self._still = False
        self._active = False

    def update(self, grid: OccupancyGrid, speed_mps: float, time_s: float | None) -> OccupancyGrid:
        """``grid``, or, while the scene is still or the ego moves off from a still scene (module
        docstring), ``grid`` with its future channels replaced by the present one within
        ``radius_m``. ``time_s``: the grid's time [s]; ``None`` or a step back in time resets.

        Cost: one mask, its dilation and at most ``still_s / sample_s + 1`` projected masks per
        call (well under a millisecond on a 80 x 80 grid)."""
        self._active = False
        if not self.enabled or len(grid.spec.times_s) < 2:
            return grid
        if time_s is None or (self._last_time_s is not None and time_s <= self._last_time_s):
            self.reset()
            return grid
        self._last_time_s = float(time_s)
        region = self._region(grid)
        if speed_mps >= self.slow_speed_mps:  # moving (off)
            if self._still:
                self._release_until_s = float(time_s) + self.release_s
            self._still = False
            self._masks.clear()
        else:
            now = (grid.probs[0] >= self.threshold) & self._seen(grid, region)
            if not self._masks or time_s - self._masks[-1][0] >= self.sample_s - 1e-9:
                self._masks.append((float(time_s), grid.cell_world_xy(*np.nonzero(now))))
            while len(self._masks) > 1 and time_s - self._masks[1][0] >= self.still_s - 1e-9:
                self._masks.popleft()  # the oldest kept set is the newest one at least still_s old
            spans = time_s - self._masks[0][0] >= self.still_s - 1e-9
            self._still = spans and self._unchanged(now, grid, region)
        releasing = (
            self._release_until_s is not None
            and time_s <= self._release_until_s
            and speed_mps < self.release_speed_mps
        )
        if not releasing:
            self._release_until_s = None
        if not (self._still or releasing):
            return grid
        self._active = True
        return self._override(grid, region)

    def _seen(self, grid: OccupancyGrid, region: np.ndarray) -> np.ndarray:
        """``region`` from ``near_blind_m`` ahead on: the cells compared."""
        xc, _ = grid.spec.cell_centres()
        return region & (xc >= self.near_blind_m)[:, None]

    def _unchanged(self, now: np.ndarray, grid: OccupancyGrid, region: np.ndarray) -> bool:
        """Whether every stored set, drawn into the current grid, differs from ``now`` in at most
        ``max_changed_cells`` cells: cells of either with no cell of the other in their
        8-neighbourhood, counting only the old cells still in the compared part of the view."""
        seen = self._seen(grid, region)
        now_near = _dilate(now)
        for _, points in self._masks:
            old = np.zeros(now.shape, dtype=bool)
            if len(points):
                i, j, inside = grid.cell_index(points)
                old[i[inside], j[inside]] = True
                old &= seen
            changed = np.count_nonzero(now & ~_dilate(old)) + np.count_nonzero(old & ~now_near)
            if changed > self.max_changed_cells:
                return False
        return True

    def _region(self, grid: OccupancyGrid) -> np.ndarray:
        xc, yc = grid.spec.cell_centres()
        return (xc[:, None] ** 2 + yc[None, :] ** 2) <= self.radius_m**2

    @staticmethod
    def _override(grid: OccupancyGrid, region: np.ndarray) -> OccupancyGrid:
        probs = grid.probs.copy()
        probs[1:, region] = probs[0, region]
        return OccupancyGrid(spec=grid.spec, probs=probs, pose=grid.pose)


def _dilate(mask: np.ndarray) -> np.ndarray:
    """``mask`` grown by one cell in its 8-neighbourhood (nothing beyond the grid's edges): the
    same as ``scipy.ndimage.binary_dilation`` with a 3 x 3 structure, by array shifts, which on
    this hot path (up to 8 masks per plan) takes a third of its time."""
    out = mask.copy()
    out[1:, :] |= mask[:-1, :]
    out[:-1, :] |= mask[1:, :]
    grown = out.copy()
    grown[:, 1:] |= out[:, :-1]
    grown[:, :-1] |= out[:, 1:]
    return grown
