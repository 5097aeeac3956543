"""The ego vehicle: kinematic bicycle about the rear axle behind a *hidden* actuation model.

Agents send normalised commands (throttle in [0, 1], brake in [0, 1], steer in [-1, 1]); the
simulator turns them into physical acceleration and steering angle with the model below.
Agents must not import this module: like CARLA's vehicle physics, they learn the mapping
(the project's actuation map is fitted on demonstrations and its defaults — throttle gain
~3.5 m/s^2, brake ~7.5 m/s^2, max steer ~0.55 rad, steer lag ~0.1 s — are deliberately off).
The expert autopilot is privileged and may use :class:`ActuationParams`.

Hidden model (per step ``dt``, default parameters in brackets):

* Drive: ``a_drive = A_t * throttle^p * max(0, 1 - v / v_top)`` [A_t = 4.2 m/s^2, p = 1.35,
  v_top = 40 m/s].
* Brake: ``a_brake = A_b * max(0, brake - b0) / (1 - b0)`` [A_b = 8.6 m/s^2, dead zone b0 = 0.04].
* Commanded acceleration ``a_cmd = a_drive - a_brake`` reaches the wheels through a
  first-order lag: ``a <- a + (1 - exp(-dt / tau_a)) (a_cmd - a)`` [tau_a = 0.22 s].
* Resistances: ``a_res = c_d v^2 + c_rr + g sin(theta)`` with the road grade angle
  ``theta = atan(dz/ds)`` along the heading [c_d = 3.5e-4 1/m, c_rr = 0.16 m/s^2, g = 9.81].
  Net ``v' = a - a_res``; the speed never goes below zero (a stopped car is held, it never
  rolls backwards).
* Steering: ``delta_cmd = delta_max * steer`` [delta_max = 0.62 rad], then a first-order lag
  ``tau_delta = 0.16 s`` and a rate limit of 1.6 rad/s.
* Kinematics: the project's kinematic bicycle about the rear axle
  (:func:`services.core.bicycle.step_into`, explicit Euler, wheelbase L = 2.7 m) driven by
  ``[a_net, delta]``; the new speed is clipped at zero.

The body is a 4.6 m x 1.9 m x 1.5 m box whose rear overhang is 0.95 m (its centre lies
1.35 m ahead of the rear axle).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from clients.sim.terrain import Terrain
from services.core import bicycle
from services.core.constants import WHEELBASE_M
from services.core.types import EgoState, NormalisedControl

__all__ = ["EGO_HEIGHT_M", "EGO_LENGTH_M", "EGO_WIDTH_M", "ActuationParams", "EgoVehicle", "GRAVITY_MPS2"]

GRAVITY_MPS2 = 9.81
EGO_LENGTH_M = 4.6
EGO_WIDTH_M = 1.9
EGO_HEIGHT_M = 1.5
EGO_REAR_OVERHANG_M = 0.95


@dataclass(frozen=True)
class ActuationParams:
    """Parameters of the hidden actuation model (see the module docstring for the equations)."""

    wheelbase_m: float = WHEELBASE_M
    throttle_accel_mps2: float = 4.2
    throttle_exponent: float = 1.35
    top_speed_mps: float = 40.0
    brake_decel_mps2: float = 8.6
    brake_deadzone: float = 0.04
    accel_tau_s: float = 0.22
    max_steer_rad: float = 0.62
    steer_tau_s: float = 0.16
    steer_rate_rps: float = 1.6
    drag_per_m: float = 3.5e-4
    rolling_mps2: float = 0.16

    def commanded_accel(self, throttle: float, brake: float, speed_mps: float) -> float:
        """``a_cmd = a_drive(throttle, v) - a_brake(brake)`` before the lag [m/s^2]."""
        drive = (
            self.throttle_accel_mps2
            * throttle**self.throttle_exponent
            * max(0.0, 1.0 - speed_mps / self.top_speed_mps)
        )
        b = max(0.0, brake - self.brake_deadzone) / (1.0 - self.brake_deadzone)
        return drive - self.brake_decel_mps2 * b

    def resistance(self, speed_mps: float, grade: float) -> float:
        """``c_d v^2 + c_rr + g sin(atan(grade))`` [m/s^2] (rolling resistance only when moving)."""
        roll = self.rolling_mps2 if speed_mps > 0.05 else 0.0
        return (
            self.drag_per_m * speed_mps * speed_mps
            + roll
            + GRAVITY_MPS2 * grade / math.sqrt(1.0 + grade * grade)
        )

    def inverse(
        self, accel_mps2: float, steer_rad: float, speed_mps: float, grade: float
    ) -> NormalisedControl:
        """Normalised command whose steady state gives wheel acceleration ``accel_mps2 + resistance``
        and steering angle ``steer_rad`` (the exact inverse of the static part of the model)."""
        need = accel_mps2 + self.resistance(max(speed_mps, 0.06), grade)
        throttle = brake = 0.0
        if need >= 0.0:
            gain = self.throttle_accel_mps2 * max(1e-3, 1.0 - speed_mps / self.top_speed_mps)
            throttle = min(1.0, (need / gain) ** (1.0 / self.throttle_exponent))
        else:
            brake = min(
                1.0, self.brake_deadzone + (-need / self.brake_decel_mps2) * (1.0 - self.brake_deadzone)
            )
        steer = max(-1.0, min(1.0, steer_rad / self.max_steer_rad))
        return NormalisedControl(throttle=float(throttle), brake=float(brake), steer=float(steer))


class EgoVehicle:
    """Ego state plus the actuator states (lagged acceleration and steering angle).

    Args:
        x_m, y_m, yaw_rad, speed_mps: initial rear-axle pose and speed.
        params: hidden actuation parameters.
        terrain: road surface (for the grade).
    """

    def __init__(
        self,
        x_m: float,
        y_m: float,
        yaw_rad: float,
        speed_mps: float,
        params: ActuationParams,
        terrain: Terrain,
    ):
        self.params = params
        self.terrain = terrain
        self.x, self.y, self.yaw, self.v = float(x_m), float(y_m), float(yaw_rad), float(speed_mps)
        self.accel = 0.0  # lagged wheel acceleration [m/s^2]
        self.steer = 0.0  # lagged steering angle [rad]
        self.net_accel = 0.0  # last net longitudinal acceleration [m/s^2]
        self._state, self._control, self._next = np.zeros(4), np.zeros(2), np.zeros(4)

    @property
    def length_m(self) -> float:
        return EGO_LENGTH_M

    @property
    def width_m(self) -> float:
        return EGO_WIDTH_M

    def center(self) -> tuple[float, float]:
        """Centre of the body box (1.35 m ahead of the rear axle)."""
        off = EGO_LENGTH_M / 2.0 - EGO_REAR_OVERHANG_M
        return self.x + off * math.cos(self.yaw), self.y + off * math.sin(self.yaw)

    def front_offset_m(self) -> float:
        """Distance from the rear axle to the front bumper [m]."""
        return EGO_LENGTH_M - EGO_REAR_OVERHANG_M

    def grade(self) -> float:
        """Road grade ``dz/ds`` along the heading at the mid-wheelbase point."""
        if self.terrain.flat:
            return 0.0
        h = self.params.wheelbase_m / 2.0
        return self.terrain.grade(self.x + h * math.cos(self.yaw), self.y + h * math.sin(self.yaw), self.yaw)

    def pitch(self) -> float:
        """Body pitch [rad], positive nose *down* (renderer convention): ``-atan((z_front - z_rear) / L)``."""
        if self.terrain.flat:
            return 0.0
        L = self.params.wheelbase_m
        z_r = float(self.terrain.height(self.x, self.y))
        z_f = float(self.terrain.height(self.x + L * math.cos(self.yaw), self.y + L * math.sin(self.yaw)))
        return -math.atan2(z_f - z_r, L)

    def state(self, time_s: float) -> EgoState:
        """The public :class:`EgoState`."""
        return EgoState(self.x, self.y, self.v, math.atan2(math.sin(self.yaw), math.cos(self.yaw)), time_s)

    def step(self, control: NormalisedControl, dt_s: float) -> None:
        """Advance by ``dt_s`` under a normalised command (see the module docstring)."""
        p = self.params
        a_cmd = p.commanded_accel(float(control.throttle), float(control.brake), self.v)
        self.accel += (1.0 - math.exp(-dt_s / p.accel_tau_s)) * (a_cmd - self.accel)
        d_cmd = p.max_steer_rad * float(control.steer)
        dd = (1.0 - math.exp(-dt_s / p.steer_tau_s)) * (d_cmd - self.steer)
        lim = p.steer_rate_rps * dt_s
        self.steer += max(-lim, min(lim, dd))
        a_net = self.accel - p.resistance(self.v, self.grade())
        if self.v <= 0.0 and a_net < 0.0:
            a_net = 0.0
        self._state[:] = (self.x, self.y, self.v, self.yaw)
        self._control[:] = (a_net, self.steer)
        bicycle.step_into(self._state, self._control, p.wheelbase_m, dt_s, self._next)
        v_new = max(0.0, float(self._next[2]))
        self.net_accel = (v_new - self.v) / dt_s
        self.x, self.y, self.v, self.yaw = (
            float(self._next[0]),
            float(self._next[1]),
            v_new,
            float(self._next[3]),
        )
