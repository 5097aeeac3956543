"""The ego's hidden actuation model and kinematics."""

from __future__ import annotations

import math

import pytest

from clients.sim.terrain import Terrain
from clients.sim.vehicle import GRAVITY_MPS2, ActuationParams, EgoVehicle
from services.core.types import NormalisedControl

DT = 0.05
P = ActuationParams()


def drive(ego: EgoVehicle, control: NormalisedControl, seconds: float) -> EgoVehicle:
    for _ in range(round(seconds / DT)):
        ego.step(control, DT)
    return ego


def flat_ego(v: float = 0.0) -> EgoVehicle:
    return EgoVehicle(0.0, 0.0, 0.0, v, P, Terrain())


def test_hidden_model_differs_from_the_default_actuation_map():
    assert P.throttle_accel_mps2 != pytest.approx(3.5, abs=0.3)
    assert P.brake_decel_mps2 != pytest.approx(7.5, abs=0.5)
    assert P.max_steer_rad != pytest.approx(0.55, abs=0.03)
    assert P.steer_tau_s != pytest.approx(0.1, abs=0.03)


def test_throttle_accelerates_with_lag_and_brake_stops_without_reversing():
    ego = flat_ego()
    ego.step(NormalisedControl(1.0, 0.0, 0.0), DT)
    first = ego.accel
    assert 0.0 < first < 0.5 * P.throttle_accel_mps2  # first-order lag
    drive(ego, NormalisedControl(1.0, 0.0, 0.0), 3.0)
    assert 8.0 < ego.v < 3.0 * P.throttle_accel_mps2
    drive(ego, NormalisedControl(0.0, 1.0, 0.0), 3.0)
    assert ego.v == 0.0
    x = ego.x
    drive(ego, NormalisedControl(0.0, 1.0, 0.0), 1.0)
    assert ego.x == x and ego.v == 0.0


def test_steering_is_limited_lagged_and_rate_limited():
    ego = flat_ego(5.0)
    ego.step(NormalisedControl(0.3, 0.0, 1.0), DT)
    assert ego.steer <= P.steer_rate_rps * DT + 1e-12
    drive(ego, NormalisedControl(0.3, 0.0, 1.0), 2.0)
    assert ego.steer == pytest.approx(P.max_steer_rad, rel=1e-3)
    # Kinematic bicycle: yaw rate v tan(delta) / L.
    yaw0, v = ego.yaw, ego.v
    ego.step(NormalisedControl(0.3, 0.0, 1.0), DT)
    assert (ego.yaw - yaw0) / DT == pytest.approx(v * math.tan(P.max_steer_rad) / P.wheelbase_m, rel=0.05)


def test_inverse_gives_the_requested_steady_acceleration():
    for v, a, grade in ((5.0, 1.0, 0.0), (8.0, -3.0, 0.05), (3.0, 0.5, -0.08), (10.0, 0.0, 0.0)):
        c = P.inverse(a, 0.2, v, grade)
        got = P.commanded_accel(c.throttle, c.brake, v) - P.resistance(v, grade)
        assert got == pytest.approx(a, abs=1e-6)
        assert c.steer == pytest.approx(0.2 / P.max_steer_rad)


def test_grade_slows_the_car_uphill_and_speeds_it_downhill():
    # A long ridge along x: z = 40 exp(-(x - 300)^2 / (2 150^2)), climbing for x < 300.
    hill = Terrain(bumps=((300.0, 0.0, 40.0, 150.0, 1e6),))
    up = EgoVehicle(0.0, 0.0, 0.0, 8.0, P, hill)
    flat = flat_ego(8.0)
    down = EgoVehicle(600.0, 0.0, 0.0, 8.0, P, hill)
    assert up.grade() > 0.05 and down.grade() < -0.05
    c = NormalisedControl(0.35, 0.0, 0.0)
    for ego in (up, flat, down):
        drive(ego, c, 5.0)
    assert up.v < flat.v - 1.0
    assert down.v > flat.v + 1.0
    # The deceleration difference is g sin(theta).
    assert up.pitch() < 0.0  # nose up is negative pitch (renderer convention)
    theta = math.atan(up.grade())
    a_up = P.commanded_accel(0.35, 0.0, up.v) - P.resistance(up.v, up.grade())
    a_flat = P.commanded_accel(0.35, 0.0, up.v) - P.resistance(up.v, 0.0)
    assert a_flat - a_up == pytest.approx(GRAVITY_MPS2 * math.sin(theta), rel=1e-6)


def test_car_never_rolls_back_on_a_hill():
    hill = Terrain(bumps=((300.0, 0.0, 40.0, 150.0, 1e6),))
    ego = EgoVehicle(100.0, 0.0, 0.0, 0.0, P, hill)
    drive(ego, NormalisedControl(0.0, 0.0, 0.0), 2.0)
    assert ego.v == 0.0 and ego.x == 100.0
