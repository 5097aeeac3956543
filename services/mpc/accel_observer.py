"""Integral correction of the longitudinal command: what the actuation map does not model.

Why. The actuation map (:mod:`services.core.actuation`) turns a wanted acceleration into a pedal
command for a car on flat ground. On a slope gravity adds ``-g sin(theta)`` (about -1 m/s^2 on a
10 % grade), and the map's fit is never exact. Open loop, a car told to move off at +0.7 m/s^2
on such a slope stands still with its throttle on, for ever: the planner keeps asking, the
pedal never gets enough. A real car's longitudinal controller closes this loop; so does this
observer, from what the agent measures itself (its speed over time), never from the road's
true grade.

Model. Between two plans ``dt`` apart the planner asked for ``a_k`` [m/s^2] and the pedal got
the map's command for ``a_k + p_k``, ``p_k`` the correction applied then (below). The car's
acceleration follows its command with a first-order lag ``tau`` (``lag_s``), so the acceleration
one expects is ``e_k = e_{k-1} + (1 - exp(-dt / tau)) (a_{k-1} + p_{k-1} - e_{k-1})``; the measured
one is ``m_k = (v_k - v_{k-1}) / dt``, and ``delta_k = e_k - m_k`` is what the map missed (about
``g sin(theta)`` on a grade ``theta``). A first-order observer follows it, and the correction is
its estimate less a dead band ``b`` (``deadband_mps2``):

    h_k = clip(h_{k-1} + gain_per_s * dt * (delta_k - h_{k-1}), -max_mps2, max_mps2),
    o_k = shrink(h_k, b) = sign(h_k) max(|h_k| - b, 0).

For ``b = 0`` and ``p = o`` this is integral action (``h_k - h_{k-1} = gain dt (a - m)``: in steady
state the car accelerates as asked, whatever the grade). The dead band leaves the map's small
errors on flat ground alone (+0.1 m/s^2 asked gives +0.05, +0.7 gives +0.57 to +0.68, and the
estimate ``h`` stays within about 0.2 m/s^2 there, lag transients included): the sluggishness
they cause kept the car slower than its plans, a margin that measured worth keeping
(models/README.md, sixth round), while a grade's shortfall (0.9 m/s^2 at 9 %) is far outside it.
Applied after the observer's low-pass, the band gives exactly ``o = 0`` while ``|h| <= b``.

When it learns. Only from steps on which the planner asked to drive (``a_{k-1} >= 0``): braking
is not what the correction is for, and on flat ground the map brakes harder than asked (-3
asked gives -3.7), which would teach it to drive more slowly afterwards. A car held by its
brakes, or one that stood at either end of a step (``min(v_{k-1}, v_k) < stopped_speed_mps``)
without being asked to move, measures nothing useful either. (Judged by ``a`` alone, not
``a + o``: a correction that had wound down below the asked acceleration must still learn from
a car that was asked to move and did not, or it would hold the car for ever.) Gaps longer than
``max_gap_s``, or time going backwards, restart the estimate of ``e`` but keep ``o``;
:meth:`reset` (a new episode) clears both.

What it applies. :meth:`applied_mps2`: ``p = o`` for a drive (``a >= 0``); for a brake a positive
correction fades out linearly, to nothing at ``a <= -brake_fade_mps2``, so it never weakens a
real brake (a negative one, learnt downhill, still strengthens it).

Known limit: the mpc does not learn which of its controls the car applied. A missed deadline
(the harness brakes instead) reads as a shortfall and raises ``o`` for about a second.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from services.core.checks import require_non_negative

__all__ = ["AccelObserver"]


@dataclass
class AccelObserver:
    """The correction ``o`` [m/s^2] and its estimate ``h`` (module docstring), one per vehicle.

    Attributes:
        gain_per_s: observer gain [1/s]; 0 turns the correction off (``offset_mps2`` stays 0).
        max_mps2: bound of ``|h|`` [m/s^2].
        lag_s: the actuator lag ``tau`` the expected acceleration follows [s] (0: none).
        deadband_mps2: the map's errors up to this size are left alone [m/s^2] (``b``).
        brake_fade_mps2: a positive correction fades out over asked accelerations from 0 down to
            ``-brake_fade_mps2`` [m/s^2] (0: none at all on a brake).
        max_gap_s: longest time between two plans that still counts as one step [s].
        stopped_speed_mps: below this speed a car that was not asked to move is held [m/s].
        estimate_mps2: the observer's estimate ``h`` of what the map misses [m/s^2].
    """

    gain_per_s: float = 0.0
    max_mps2: float = 2.0
    lag_s: float = 0.2
    deadband_mps2: float = 0.0
    brake_fade_mps2: float = 1.0
    max_gap_s: float = 0.5
    stopped_speed_mps: float = 0.05
    estimate_mps2: float = 0.0
    _last: tuple[float, float, float, float] | None = field(default=None, repr=False)
    _expected_mps2: float = field(default=0.0, repr=False)

    def __post_init__(self) -> None:
        require_non_negative(
            self,
            (
                "gain_per_s",
                "max_mps2",
                "lag_s",
                "deadband_mps2",
                "brake_fade_mps2",
                "max_gap_s",
                "stopped_speed_mps",
            ),
        )

    @property
    def enabled(self) -> bool:
        """Whether the correction is on (``gain_per_s > 0``)."""
        return self.gain_per_s > 0.0

    @property
    def offset_mps2(self) -> float:
        """The correction ``o = shrink(h, deadband_mps2)`` [m/s^2]."""
        h = self.estimate_mps2
        return math.copysign(max(abs(h) - self.deadband_mps2, 0.0), h)

    def applied_mps2(self, accel_mps2: float) -> float:
        """The correction ``p`` [m/s^2] to add to an asked acceleration ``accel_mps2``: ``o`` for a
        drive; for a brake a positive ``o`` fades out linearly to 0 at ``-brake_fade_mps2``."""
        o = self.offset_mps2
        if accel_mps2 >= 0.0 or o <= 0.0:
            return o
        if self.brake_fade_mps2 <= 0.0:
            return 0.0
        return o * max(0.0, 1.0 + accel_mps2 / self.brake_fade_mps2)

    def update(self, time_s: float | None, speed_mps: float) -> float:
        """Take the speed measured at ``time_s`` [s]; returns the correction ``o`` [m/s^2]."""
        if not self.enabled or time_s is None or self._last is None:
            return self.offset_mps2
        t0, v0, a0, p0 = self._last
        dt = time_s - t0
        if not (0.0 < dt <= self.max_gap_s):
            self._last = None
            return self.offset_mps2
        alpha = 1.0 - math.exp(-dt / self.lag_s) if self.lag_s > 0.0 else 1.0
        self._expected_mps2 += alpha * (a0 + p0 - self._expected_mps2)
        held = min(v0, speed_mps) < self.stopped_speed_mps and a0 <= 0.0
        if held:
            self._expected_mps2 = 0.0
            return self.offset_mps2
        if a0 < 0.0:  # a brake: not what the correction is for
            return self.offset_mps2
        missed = self._expected_mps2 - (speed_mps - v0) / dt
        h = self.estimate_mps2 + self.gain_per_s * dt * (missed - self.estimate_mps2)
        self.estimate_mps2 = max(-self.max_mps2, min(self.max_mps2, h))
        return self.offset_mps2

    def record(
        self,
        time_s: float | None,
        speed_mps: float,
        accel_mps2: float,
        applied_mps2: float | None = None,
    ) -> None:
        """The acceleration [m/s^2] the planner asked for (before the correction) at ``time_s``, at
        the speed then, and the correction applied with it (default :meth:`applied_mps2`);
        ``time_s = None`` forgets the step (nothing to compare it with)."""
        if not self.enabled:
            return
        if time_s is None:
            self._last = None
            return
        p = self.applied_mps2(accel_mps2) if applied_mps2 is None else applied_mps2
        self._last = (float(time_s), float(speed_mps), float(accel_mps2), float(p))

    def reset(self) -> None:
        """Forget everything (a new episode)."""
        self.estimate_mps2 = 0.0
        self._expected_mps2 = 0.0
        self._last = None
