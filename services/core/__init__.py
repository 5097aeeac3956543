"""Pure maths shared by every stage: typed values, route spline and Frenet transforms, actuation map.

Importing this package is cheap: numpy only (scipy and numba load on first use). The kinematic
bicycle lives in :mod:`services.core.bicycle` and is imported from there.
"""

from services.core.actuation import DEFAULT_ACTUATION_PATH, ActuationMap, ActuationParams
from services.core.frenet import frenet_to_states, states_to_frenet
from services.core.spline import CubicSplinePath
from services.core.types import (
    CONTROL_DIM,
    GOAL_DIM,
    STATE_DIM,
    EgoState,
    GoalSet,
    NormalisedControl,
    Plan,
    Route,
    Trajectory,
    wrap_angle,
)

__all__ = [
    "CONTROL_DIM",
    "DEFAULT_ACTUATION_PATH",
    "GOAL_DIM",
    "STATE_DIM",
    "ActuationMap",
    "ActuationParams",
    "CubicSplinePath",
    "EgoState",
    "GoalSet",
    "NormalisedControl",
    "Plan",
    "Route",
    "Trajectory",
    "frenet_to_states",
    "states_to_frenet",
    "wrap_angle",
]
