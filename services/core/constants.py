"""Physical constants shared by the simulator, the planner, the goal flow and the training
scripts: the one home of each, so that no module retypes them.

* :data:`STEP_S`: the simulator's and the control loop's step, 0.05 s (20 Hz). A goal
  ``horizon_steps`` ahead lies ``horizon_steps * STEP_S`` seconds ahead; the planner's bicycle
  integrates with it; recorded episodes store it as ``dt_s``.
* :data:`WHEELBASE_M`: the ego's wheelbase ``L``, 2.7 m, distance between the axles of the
  kinematic bicycle about the rear axle (:mod:`services.core.bicycle`), in the simulator's
  vehicle and in the planner's model of it.
"""

from __future__ import annotations

__all__ = ["STEP_S", "WHEELBASE_M"]

STEP_S = 0.05
"""Simulator and control step [s] (20 Hz)."""
WHEELBASE_M = 2.7
"""Ego wheelbase, rear axle to front axle [m]."""
