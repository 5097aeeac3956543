r"""Goal hypotheses taken from the route ahead, without perception.

The nominal goal speed moves from the current speed ``v0`` towards the target speed ``v*``
within the acceleration limits, ``v_g = v0 + clip(v* - v0, -b T, a T)``; the nominal arc
length is the distance covered under that linear speed ramp, ``s_g = T (v0 + v_g) / 2``.
Candidates vary the lateral offset ``d`` and scale the speed (``f v_g``, distance scaled
alike); each gets the log-density of an independent Gaussian prior around the nominal goal,
``log N(d; 0, sigma_d^2) + log N(f v_g; v_g, sigma_v^2)``. Goals are aligned with the route
(``dyaw = 0``) and converted to Cartesian with the route's spline.

Used by the classical ``route-mpc`` baseline (all its goals) and by the goal-flow service,
which adds a few of them as *route proposals* beside the flow's samples and scores them with
the flow's own density (so the planner can choose between "go on along the route" and "stop"
even when the flow's samples collapse onto one of them).

>>> import numpy as np
>>> from services.core.types import EgoState, Route
>>> route = Route(np.column_stack([np.arange(0.0, 40.0, 2.0), np.zeros(20)]))
>>> g = route_goals(EgoState(0.0, 0.0, 0.0, 0.0), route, 8.0, 2.0, lateral_offsets_m=(0.0,), speed_factors=(1.0, 0.0))
>>> g.frenet.round(2).tolist()
[[4.0, 0.0, 4.0, 0.0], [0.0, 0.0, 0.0, 0.0]]
"""

from __future__ import annotations

import numpy as np

from services.core.frenet import frenet_to_states
from services.core.spline import CubicSplinePath
from services.core.types import EgoState, GoalSet, Route

__all__ = ["route_goals"]


def route_goals(
    ego: EgoState,
    route: Route,
    target_speed_mps: float,
    horizon_s: float,
    lateral_offsets_m: tuple[float, ...] = (0.0, -0.5, 0.5, -1.0, 1.0),
    speed_factors: tuple[float, ...] = (1.0, 0.75),
    accel_mps2: float = 2.0,
    decel_mps2: float = 3.0,
    lateral_sigma_m: float = 0.5,
    speed_sigma_mps: float = 1.0,
    path: CubicSplinePath | None = None,
) -> GoalSet:
    """``len(speed_factors) * len(lateral_offsets_m)`` goals along the route (module docstring).

    Args:
        ego: the current state (its speed is ``v0``; negative speeds count as 0).
        route: the waypoints the goals follow.
        target_speed_mps: ``v*`` [m/s].
        horizon_s: ``T`` [s], the time to the goals.
        lateral_offsets_m: offsets ``d`` [m] from the route, positive to the left.
        speed_factors: ``f`` in ``[0, 1]``; ``f = 0`` is a stop within the horizon.
        accel_mps2, decel_mps2: ``a``, ``b`` [m/s^2].
        lateral_sigma_m, speed_sigma_mps: widths of the prior.
        path: the route's spline if already built.
    """
    path = path or CubicSplinePath(route.waypoints_xy_m)
    v0 = max(ego.speed_mps, 0.0)
    v_goal = v0 + float(np.clip(target_speed_mps - v0, -decel_mps2 * horizon_s, accel_mps2 * horizon_s))
    v_goal = max(v_goal, 0.0)
    frenet, log_prob = [], []
    for f in speed_factors:
        v = f * v_goal
        s = horizon_s * (v0 + v) / 2.0
        for d in lateral_offsets_m:
            frenet.append((s, d, v, 0.0))
            log_prob.append(
                -0.5 * (d / lateral_sigma_m) ** 2
                - 0.5 * ((v - v_goal) / speed_sigma_mps) ** 2
                - np.log(2 * np.pi * lateral_sigma_m * speed_sigma_mps)
            )
    frenet = np.asarray(frenet, dtype=float).reshape(-1, 4)
    return GoalSet(frenet=frenet, cartesian=frenet_to_states(path, frenet), log_prob=np.asarray(log_prob))
