"""Full-state transforms between the world frame and a route's Frenet frame.

A world state is ``[x_m, y_m, speed_mps, yaw_rad]``; its Frenet form is
``[s_m, d_m, speed_mps, dyaw_rad]`` with respect to a :class:`~services.core.spline.CubicSplinePath`:

    (s, d) = path.to_frenet([x, y])             closest point of the (extended) path, d left of it
    dyaw   = wrap(yaw - heading(s))             yaw relative to the path's heading at s
    [x, y] = path.from_frenet(s, d) = r(s) + d n(s)
    yaw    = wrap(heading(s) + dyaw)

Speed is carried unchanged. Angles are wrapped to ``(-pi, pi]`` (:func:`~services.core.types.wrap_angle`).

Validity domain:

* Cartesian -> Frenet -> Cartesian is exact (to ~1e-9 m, 1e-12 rad) for every finite state: the
  closest point is always stationary, so ``p = r(s) + d n(s)``. The Frenet value is ambiguous only
  where the projection is not unique (beyond the centre of curvature, ``|d| >= 1 / |kappa|``, or
  equidistant from two branches of a hairpin), where one of the closest points is used.
* Frenet -> Cartesian -> Frenet is exact where the projection is unique:
  ``|d| < path.reach_m`` (at most the smallest radius of curvature, and half the gap between
  hairpin branches) and ``s`` on the route or its end rays (within ``max(1 km, 10 L)``).

>>> import numpy as np
>>> from services.core.spline import CubicSplinePath
>>> path = CubicSplinePath([[0.0, 0.0], [10.0, 0.0]])
>>> states_to_frenet(path, np.array([4.0, 1.0, 5.0, 0.5])).round(9).tolist()
[4.0, 1.0, 5.0, 0.5]
"""

from __future__ import annotations

from typing import Any

import numpy as np

from services.core.spline import CubicSplinePath
from services.core.types import GOAL_DIM, STATE_DIM, wrap_angle

__all__ = ["frenet_to_states", "states_to_frenet"]


def states_to_frenet(path: CubicSplinePath, states: Any) -> np.ndarray:
    """World states ``(..., 4)`` ``[x_m, y_m, speed_mps, yaw_rad]`` -> ``[s_m, d_m, speed_mps, dyaw_rad]``.

    ``(s, d) = path.to_frenet([x, y])`` and ``dyaw = wrap(yaw - heading(s))``. Non-finite positions
    give NaN ``s``, ``d`` and ``dyaw``.
    """
    x = _last_axis(states, STATE_DIM, "states")
    s, d = path.to_frenet(x[..., :2])
    with np.errstate(invalid="ignore"):
        heading = path.heading(np.nan_to_num(s))
        dyaw = np.where(np.isfinite(s), wrap_angle(x[..., 3] - heading), np.nan)
    return np.stack([s, d, x[..., 2], dyaw], axis=-1)


def frenet_to_states(path: CubicSplinePath, frenet: Any) -> np.ndarray:
    """Frenet states ``(..., 4)`` ``[s_m, d_m, speed_mps, dyaw_rad]`` -> ``[x_m, y_m, speed_mps, yaw_rad]``.

    ``[x, y] = r(s) + d n(s)`` (straight rays beyond the route ends), ``yaw = wrap(heading(s) + dyaw)``.
    """
    f = _last_axis(frenet, GOAL_DIM, "frenet")
    xy = path.from_frenet(f[..., 0], f[..., 1])
    yaw = wrap_angle(path.heading(f[..., 0]) + f[..., 3])
    return np.concatenate([xy, f[..., 2:3], np.asarray(yaw)[..., None]], axis=-1)


def _last_axis(values: Any, size: int, name: str) -> np.ndarray:
    """``values`` as a float array whose last axis has length ``size``; else ValueError."""
    arr = np.asarray(values, dtype=float)
    if arr.ndim == 0 or arr.shape[-1] != size:
        raise ValueError(f"{name} must have shape (..., {size}), got {arr.shape}")
    return arr
