"""Typed values shared by every stage, in SI units.

Conventions (used everywhere in the project):

* World frame: right-handed, x east, y north, z up, metres. Yaw is measured from +x towards
  +y, in radians, wrapped to (-pi, pi].
* Vehicle reference point: the centre of the rear axle (the kinematic bicycle's origin).
* A *state* array is ``[x_m, y_m, speed_mps, yaw_rad]`` (last axis of length 4).
* A *Frenet goal* array is ``[s_m, d_m, speed_mps, dyaw_rad]``: arc length along the route,
  signed lateral offset (positive to the left of the route), speed, and yaw minus the
  route's heading at ``s``.
* A *control* array is ``[accel_mps2, steer_rad]`` (physical units; the actuation map turns
  it into normalised throttle/brake/steer).

The classes hold numpy arrays; batched values carry the batch in the leading axes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "STATE_DIM",
    "CONTROL_DIM",
    "GOAL_DIM",
    "EgoState",
    "Route",
    "GoalSet",
    "Trajectory",
    "Plan",
    "NormalisedControl",
    "wrap_angle",
]

STATE_DIM = 4
"""Length of a state vector ``[x_m, y_m, speed_mps, yaw_rad]``."""
CONTROL_DIM = 2
"""Length of a physical control vector ``[accel_mps2, steer_rad]``."""
GOAL_DIM = 4
"""Length of a Frenet goal ``[s_m, d_m, speed_mps, dyaw_rad]``."""


def wrap_angle(angle_rad: np.ndarray | float) -> np.ndarray | float:
    """Wrap an angle to ``(-pi, pi]``: ``a - 2 pi * ceil((a - pi) / (2 pi))``.

    >>> float(wrap_angle(3 * np.pi / 2))
    -1.5707963267948966
    """
    a = np.asarray(angle_rad, dtype=float)
    wrapped = a - 2.0 * np.pi * np.ceil((a - np.pi) / (2.0 * np.pi))
    return float(wrapped) if np.ndim(wrapped) == 0 else wrapped


@dataclass(frozen=True)
class EgoState:
    """Pose and speed of the ego vehicle's rear-axle centre at one instant.

    Attributes:
        x_m, y_m: position in the world frame [m].
        speed_mps: longitudinal speed [m/s] (non-negative when driving forwards).
        yaw_rad: heading [rad], from +x towards +y.
        time_s: simulation time of the state [s].
    """

    x_m: float
    y_m: float
    speed_mps: float
    yaw_rad: float
    time_s: float = 0.0

    def as_array(self) -> np.ndarray:
        """The state vector ``[x_m, y_m, speed_mps, yaw_rad]`` as float64, shape ``(4,)``."""
        return np.array([self.x_m, self.y_m, self.speed_mps, self.yaw_rad], dtype=float)

    @classmethod
    def from_array(cls, state: np.ndarray, time_s: float = 0.0) -> EgoState:
        """Build from a state vector ``[x_m, y_m, speed_mps, yaw_rad]``."""
        x, y, v, yaw = (float(c) for c in np.asarray(state, dtype=float).reshape(4))
        return cls(x_m=x, y_m=y, speed_mps=v, yaw_rad=yaw, time_s=time_s)


@dataclass(frozen=True)
class Route:
    """Waypoints of the route ahead of the ego vehicle, in the world frame.

    Attributes:
        waypoints_xy_m: array ``(P, 2)`` of ``[x_m, y_m]``, ordered along the route, P >= 2,
            consecutive points distinct.
        road_half_width_m: half the drivable width around the route centre line [m]; the
            planner treats lateral offsets beyond it as inadmissible.
    """

    waypoints_xy_m: np.ndarray
    road_half_width_m: float = 3.5

    def __post_init__(self) -> None:
        pts = np.asarray(self.waypoints_xy_m, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 2:
            raise ValueError(f"route needs (P>=2, 2) waypoints, got shape {pts.shape}")
        if not np.all(np.isfinite(pts)):
            raise ValueError("route waypoints must be finite")
        object.__setattr__(self, "waypoints_xy_m", pts)


@dataclass(frozen=True)
class GoalSet:
    """K goal hypotheses for the planning horizon's final state.

    Attributes:
        frenet: ``(K, 4)`` goals ``[s_m, d_m, speed_mps, dyaw_rad]`` in the route's Frenet frame.
        cartesian: ``(K, 4)`` the same goals as states ``[x_m, y_m, speed_mps, yaw_rad]``.
        log_prob: ``(K,)`` log-density of each goal under the goal model (natural log; use 0
            when goals do not come from a density).
    """

    frenet: np.ndarray
    cartesian: np.ndarray
    log_prob: np.ndarray

    def __post_init__(self) -> None:
        f = np.asarray(self.frenet, dtype=float).reshape(-1, GOAL_DIM)
        c = np.asarray(self.cartesian, dtype=float).reshape(-1, STATE_DIM)
        lp = np.asarray(self.log_prob, dtype=float).reshape(-1)
        if not (f.shape[0] == c.shape[0] == lp.shape[0]):
            raise ValueError(
                f"goal set sizes disagree: frenet {f.shape[0]}, cartesian {c.shape[0]}, "
                f"log_prob {lp.shape[0]}"
            )
        object.__setattr__(self, "frenet", f)
        object.__setattr__(self, "cartesian", c)
        object.__setattr__(self, "log_prob", lp)

    def __len__(self) -> int:
        return int(self.log_prob.shape[0])


@dataclass(frozen=True)
class Trajectory:
    """One planned trajectory over a horizon of N steps of ``dt_s``.

    Attributes:
        states: ``(N + 1, 4)`` states, ``states[0]`` the initial state.
        controls: ``(N, 2)`` physical controls ``[accel_mps2, steer_rad]``.
        cost: final value of the planner's objective for this trajectory.
        dt_s: step length [s].
    """

    states: np.ndarray
    controls: np.ndarray
    cost: float
    dt_s: float


@dataclass(frozen=True)
class Plan:
    """The planner's output for one goal set.

    Attributes:
        states: ``(K, N + 1, 4)`` candidate state trajectories.
        controls: ``(K, N, 2)`` candidate controls ``[accel_mps2, steer_rad]``.
        costs: ``(K,)`` final objective value of each candidate.
        goal_log_prob: ``(K,)`` log-probability of the goal each candidate aimed at.
        max_route_offset_m: ``(K,)`` largest |lateral offset| from the route along the candidate.
        admissible: ``(K,)`` whether the candidate stays within the road.
        chosen: index of the chosen candidate.
        iterations: iLQR iterations used (the maximum over the batch).
        converged: whether every candidate met the convergence tolerance.
        solve_time_ms: wall time of the batched solve [ms].
        dt_s: step length [s].
        scores: ``(K,)`` the choice rule's score of each candidate.
        clearance_m: ``(K,)`` smallest gap to predicted occupancy along each candidate [m]
            (``inf`` without an occupancy grid or with nothing near).
        fail_safe: no candidate was admissible: the planner answers a controlled stop instead
            of the chosen candidate's first action (``chosen`` is then only the one drawn).
        stop_decel_mps2: deceleration of that stop [m/s^2] (0 when not a fail-safe plan).
        stop_steer_rad: the stop's first steering angle, along the route [rad].
        creeping: chosen by route progress: the ego had been stopped long enough to creep off
            (:mod:`services.mpc.planner`).
        patient: admissible only under the patience rule's higher occupancy threshold: the ego
            had been held by the fail-safe long enough (:mod:`services.mpc.planner`).
    """

    states: np.ndarray
    controls: np.ndarray
    costs: np.ndarray
    goal_log_prob: np.ndarray
    max_route_offset_m: np.ndarray
    admissible: np.ndarray
    chosen: int
    iterations: int
    converged: bool
    solve_time_ms: float
    dt_s: float
    scores: np.ndarray = field(default_factory=lambda: np.zeros(0))
    clearance_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    fail_safe: bool = False
    stop_decel_mps2: float = 0.0
    stop_steer_rad: float = 0.0
    creeping: bool = False
    patient: bool = False

    @property
    def chosen_trajectory(self) -> Trajectory:
        """The chosen candidate as a :class:`Trajectory`."""
        k = self.chosen
        return Trajectory(
            states=self.states[k], controls=self.controls[k], cost=float(self.costs[k]), dt_s=self.dt_s
        )


@dataclass(frozen=True)
class NormalisedControl:
    """Vehicle command in normalised units (what a simulator or CAN bus takes).

    Attributes:
        throttle: in [0, 1].
        brake: in [0, 1].
        steer: in [-1, 1], positive turns left (towards +yaw).
    """

    throttle: float
    brake: float
    steer: float

    def __post_init__(self) -> None:
        for name, value, lo in (
            ("throttle", self.throttle, 0.0),
            ("brake", self.brake, 0.0),
            ("steer", self.steer, -1.0),
        ):
            if not (np.isfinite(value) and lo <= value <= 1.0):
                raise ValueError(f"{name}={value} outside [{lo}, 1]")
