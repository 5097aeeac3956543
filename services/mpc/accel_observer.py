"""Integral correction of the longitudinal command: what the actuation map does not model.

Why. The actuation map (:mod:`services.core.actuation`) turns a wanted acceleration into a pedal
command for a car on flat ground. On a slope gravity adds ``-g sin(theta)`` (about -1 m/s^2 on a
10 % grade), and the map's fit is never exact. Open loop, a car told to move off at +0.7 m/s^2
on such a slope stands still with its throttle on, for ever: the planner keeps asking, the
pedal never gets enough. A real car's longitudinal controller closes this loop; so does this
observer, from what the agent measures itself (its speed over time), never from the road's
true grade.

Model. Between two plans ``dt`` apart the planner asked for ``a_k`` [m/s^2] (before the
correction). The car's acceleration follows its command with a first-order lag ``tau``
(``lag_s``), so the acceleration one expects is ``e_k = e_{k-1} + (1 - exp(-dt / tau)) (a_{k-1}
- e_{k-1})``; the measured one is ``m_k = (v_k - v_{k-1}) / dt``. The correction integrates the
shortfall,

    o_k = clip(o_{k-1} + gain_per_s * dt * (e_k - m_k), -max_mps2, max_mps2),

and the pedal command is the map's for ``a + o`` (integral action: in steady state the car
accelerates as asked, whatever the grade). A step is not informative, and ``o`` is left as
it is, when the car stood at either end of it (``min(v_{k-1}, v_k) < stopped_speed_mps``) and
was not asked to move (``a_{k-1} <= 0``): a car cannot go slower than standing, so a car held
by its brakes, or one that came to a stop within the step, measures less deceleration than it
was asked for. (Judged by ``a`` alone, not ``a + o``: a correction that had wound down below
the asked acceleration must still learn from a car that was asked to move and did not, or it
would hold the car for ever.) Gaps longer than ``max_gap_s``, or time going backwards, restart
the estimate of ``e`` but keep ``o``; :meth:`reset` (a new episode) clears both.

Known limit: the mpc does not learn which of its controls the car applied. A missed deadline
(the harness brakes instead) reads as a shortfall and raises ``o`` for about a second.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

__all__ = ["AccelObserver"]


@dataclass
class AccelObserver:
    """The integral correction ``o`` [m/s^2] (module docstring), one per vehicle.

    Attributes:
        gain_per_s: integral gain [1/s]; 0 turns the correction off (``offset_mps2`` stays 0).
        max_mps2: bound of ``|o|`` [m/s^2].
        lag_s: the actuator lag ``tau`` the expected acceleration follows [s] (0: none).
        max_gap_s: longest time between two plans that still counts as one step [s].
        stopped_speed_mps: below this speed a car that was not asked to move is held [m/s].
        offset_mps2: the current correction ``o``.
    """

    gain_per_s: float = 0.0
    max_mps2: float = 2.0
    lag_s: float = 0.2
    max_gap_s: float = 0.5
    stopped_speed_mps: float = 0.05
    offset_mps2: float = 0.0
    _last: tuple[float, float, float] | None = field(default=None, repr=False)
    _expected_mps2: float = field(default=0.0, repr=False)

    def __post_init__(self) -> None:
        for name in ("gain_per_s", "max_mps2", "lag_s", "max_gap_s", "stopped_speed_mps"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {value}")

    @property
    def enabled(self) -> bool:
        """Whether the correction is on (``gain_per_s > 0``)."""
        return self.gain_per_s > 0.0

    def update(self, time_s: float | None, speed_mps: float) -> float:
        """Take the speed measured at ``time_s`` [s]; returns the correction ``o`` [m/s^2]."""
        if not self.enabled or time_s is None or self._last is None:
            return self.offset_mps2
        t0, v0, a0 = self._last
        dt = time_s - t0
        if not (0.0 < dt <= self.max_gap_s):
            self._last = None
            return self.offset_mps2
        alpha = 1.0 - math.exp(-dt / self.lag_s) if self.lag_s > 0.0 else 1.0
        self._expected_mps2 += alpha * (a0 - self._expected_mps2)
        held = min(v0, speed_mps) < self.stopped_speed_mps and a0 <= 0.0
        if held:
            self._expected_mps2 = 0.0
            return self.offset_mps2
        measured = (speed_mps - v0) / dt
        o = self.offset_mps2 + self.gain_per_s * dt * (self._expected_mps2 - measured)
        self.offset_mps2 = max(-self.max_mps2, min(self.max_mps2, o))
        return self.offset_mps2

    def record(self, time_s: float | None, speed_mps: float, accel_mps2: float) -> None:
        """The acceleration [m/s^2] the planner asked for (before the correction) at ``time_s``, at
        the speed then; ``time_s = None`` forgets the step (nothing to compare it with)."""
        if not self.enabled:
            return
        self._last = None if time_s is None else (float(time_s), float(speed_mps), float(accel_mps2))

    def reset(self) -> None:
        """Forget everything (a new episode)."""
        self.offset_mps2 = 0.0
        self._expected_mps2 = 0.0
        self._last = None
