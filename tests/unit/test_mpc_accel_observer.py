"""The longitudinal integral correction (``services.mpc.accel_observer``), closed around the
simulator's own vehicle model on a slope: with it the car moves off uphill and holds the
asked acceleration; without it the same command leaves the car standing."""

from __future__ import annotations

import math

import numpy as np
import pytest

from clients.sim.vehicle import ActuationParams as SimParams
from services.core.actuation import ActuationMap, ActuationParams
from services.core.types import EgoState, Route
from services.mpc.accel_observer import AccelObserver
from services.mpc.planner import Planner, PlannerConfig, goal_set_from_frenet

DT_S = 0.05


class SlopeCar:
    """Speed of a car on a constant grade under normalised commands: the simulator's
    pedal model, actuator lag and resistances (``clients.sim.vehicle``), without steering."""

    def __init__(self, grade: float) -> None:
        self.params = SimParams()
        self.grade = grade
        self.v = 0.0
        self.accel = 0.0

    def step(self, throttle: float, brake: float) -> None:
        p = self.params
        a_cmd = p.commanded_accel(throttle, brake, self.v)
        self.accel += (1.0 - math.exp(-DT_S / p.accel_tau_s)) * (a_cmd - self.accel)
        a_net = self.accel - p.resistance(self.v, self.grade)
        if self.v <= 0.0 and a_net < 0.0:
            a_net = 0.0
        self.v = max(0.0, self.v + a_net * DT_S)


def _drive(observer: AccelObserver, grade: float, wanted_mps2: float, seconds: float) -> SlopeCar:
    amap = ActuationMap(ActuationParams())
    car = SlopeCar(grade)
    for k in range(int(round(seconds / DT_S))):
        t = k * DT_S
        offset = observer.update(t, car.v)
        cmd = amap.to_normalised(wanted_mps2 + offset, 0.0, car.v)
        observer.record(t, car.v, wanted_mps2)
        car.step(cmd.throttle, cmd.brake)
    return car


def test_without_the_correction_a_car_asked_to_move_off_uphill_stands_still() -> None:
    car = _drive(AccelObserver(gain_per_s=0.0), grade=0.10, wanted_mps2=0.6, seconds=5.0)
    assert car.v == 0.0


def test_with_the_correction_it_moves_off_and_reaches_the_asked_acceleration() -> None:
    observer = AccelObserver(gain_per_s=1.0)
    car = _drive(observer, grade=0.10, wanted_mps2=0.6, seconds=6.0)
    assert car.v > 1.0
    # the correction has learnt roughly the grade's g sin(theta) (~0.98 m/s^2)
    assert 0.6 < observer.offset_mps2 < 1.6
    # and the car then accelerates at about the asked rate
    v0 = car.v
    for k in range(20):
        t = 6.0 + k * DT_S
        offset = observer.update(t, car.v)
        cmd = ActuationMap(ActuationParams()).to_normalised(0.6 + offset, 0.0, car.v)
        observer.record(t, car.v, 0.6)
        car.step(cmd.throttle, cmd.brake)
    assert (car.v - v0) / 1.0 == pytest.approx(0.6, abs=0.25)


def test_a_car_held_by_its_brakes_learns_nothing_and_reset_forgets() -> None:
    observer = AccelObserver(gain_per_s=1.0)
    for k in range(100):  # standing, asked to brake
        observer.update(k * DT_S, 0.0)
        observer.record(k * DT_S, 0.0, -1.0)
    assert observer.offset_mps2 == 0.0
    observer.estimate_mps2 = 0.5
    observer.reset()
    assert observer.offset_mps2 == 0.0 and observer._last is None


def test_the_correction_is_bounded_and_a_gap_restarts_the_step() -> None:
    observer = AccelObserver(gain_per_s=5.0, max_mps2=0.8)
    car = _drive(observer, grade=0.30, wanted_mps2=0.5, seconds=5.0)  # a 30 % wall
    assert observer.offset_mps2 == pytest.approx(0.8) and car.v == 0.0
    before = observer.offset_mps2
    observer.record(10.0, 0.0, 0.5)
    assert observer.update(12.0, 0.0) == before and observer._last is None  # 2 s gap: not a step
    with pytest.raises(ValueError, match="gain_per_s"):
        AccelObserver(gain_per_s=-1.0)


def test_the_planner_applies_the_correction_to_the_pedal_but_reports_the_planned_accel() -> None:
    route = Route(np.column_stack([np.arange(0.0, 60.0, 2.0), np.zeros(30)]), road_half_width_m=1.75)
    goals = goal_set_from_frenet(route, np.array([[8.0, 0.0, 3.0, 0.0]]))
    amap = ActuationMap(ActuationParams())
    on = Planner(PlannerConfig(accel_gain_per_s=1.0, creep_after_s=0.0), actuation=amap)
    off = Planner(PlannerConfig(creep_after_s=0.0), actuation=amap)
    standing = EgoState(0.0, 0.0, 0.0, 0.0)
    for k in range(40):  # asked to move off, the car never moves (a slope it cannot climb)
        for planner in (on, off):
            plan = planner.plan(standing, route, goals, time_s=k * DT_S)
            planner.act(plan, 0.0)
    assert on._accel.offset_mps2 > 0.5 and off._accel.offset_mps2 == 0.0
    plan_on = on.plan(standing, route, goals, time_s=2.0)
    plan_off = off.plan(standing, route, goals, time_s=2.0)
    c_on, a_on, _ = on.act(plan_on, 0.0)
    c_off, a_off, _ = off.act(plan_off, 0.0)
    assert a_on == pytest.approx(a_off, abs=1e-6)  # the plan is the same
    assert c_on.throttle > c_off.throttle  # the pedal is not
    on.reset()
    assert on._accel.offset_mps2 == 0.0


def test_stopping_does_not_wind_the_correction_down_and_a_wound_down_one_still_moves_off() -> None:
    observer = AccelObserver(gain_per_s=1.0)
    car = SlopeCar(grade=0.0)
    car.v = 2.0
    amap = ActuationMap(ActuationParams())
    t = 0.0
    for _ in range(200):  # brake at -3 m/s^2 to a stop and keep asking for it
        offset = observer.update(t, car.v)
        cmd = amap.to_normalised(-3.0 + offset, 0.0, car.v)
        observer.record(t, car.v, -3.0)
        car.step(cmd.throttle, cmd.brake)
        t += DT_S
    assert car.v == 0.0 and observer.offset_mps2 > -0.5  # the stop taught it almost nothing
    observer.estimate_mps2 = -1.5  # wound down however it happened
    for _ in range(200):  # asked to move off: it must learn to
        offset = observer.update(t, car.v)
        cmd = amap.to_normalised(0.5 + offset, 0.0, car.v)
        observer.record(t, car.v, 0.5)
        car.step(cmd.throttle, cmd.brake)
        t += DT_S
    assert car.v > 1.0


def _drive_profile(observer: AccelObserver, grade: float, profile: list[float]) -> tuple[float, float]:
    """Drive the shipped map through ``profile`` (asked accelerations, one per step) on a grade;
    returns the largest ``|h|`` and ``|o|`` seen."""
    amap = ActuationMap.shipped()
    car = SlopeCar(grade)
    largest_h = largest_o = 0.0
    for k, wanted in enumerate(profile):
        t = k * DT_S
        observer.update(t, car.v)
        applied = observer.applied_mps2(wanted)
        cmd = amap.to_normalised(wanted + applied, 0.0, car.v)
        observer.record(t, car.v, wanted, applied)
        car.step(cmd.throttle, cmd.brake)
        largest_h = max(largest_h, abs(observer.estimate_mps2))
        largest_o = max(largest_o, abs(observer.offset_mps2))
    return largest_h, largest_o


# move off, crawl, accelerate hard, coast, brake hard to a stop, move off, brake, then jitter
_PROFILE = [0.7] * 60 + [0.1] * 40 + [1.5] * 30 + [0.0] * 40 + [-3.0] * 60 + [0.5] * 60 + [-1.0] * 40
_PROFILE += list(np.random.default_rng(0).uniform(-2.0, 2.0, 400))


def test_the_dead_band_leaves_flat_ground_exactly_alone_but_not_a_grade() -> None:
    h_flat, o_flat = _drive_profile(AccelObserver(gain_per_s=1.0, deadband_mps2=0.3), 0.0, _PROFILE)
    assert 0.0 < h_flat < 0.3 and o_flat == 0.0  # it measures the map's small errors, applies none
    _, o_no_band = _drive_profile(AccelObserver(gain_per_s=1.0), 0.0, _PROFILE)
    assert o_no_band > 0.1  # without the band the same drive is corrected
    _, o_hill = _drive_profile(AccelObserver(gain_per_s=1.0, deadband_mps2=0.3), 0.09, _PROFILE)
    assert o_hill > 0.4


def test_with_the_dead_band_a_car_still_moves_off_a_nine_percent_grade() -> None:
    stuck = _drive(AccelObserver(gain_per_s=0.0), grade=0.09, wanted_mps2=0.7, seconds=6.0)
    assert stuck.v == 0.0
    observer = AccelObserver(gain_per_s=1.0, deadband_mps2=0.3)
    car = _drive(observer, grade=0.09, wanted_mps2=0.7, seconds=6.0)
    assert car.v > 0.5 and observer.offset_mps2 > 0.3


def test_a_positive_correction_never_weakens_a_brake_and_a_negative_one_strengthens_it() -> None:
    observer = AccelObserver(gain_per_s=1.0, brake_fade_mps2=1.0)
    observer.estimate_mps2 = 0.8
    assert observer.applied_mps2(0.5) == 0.8 and observer.applied_mps2(0.0) == 0.8
    assert observer.applied_mps2(-0.5) == pytest.approx(0.4)
    assert observer.applied_mps2(-1.0) == 0.0 and observer.applied_mps2(-4.0) == 0.0
    observer.estimate_mps2 = -0.6
    assert observer.applied_mps2(-4.0) == -0.6 and observer.applied_mps2(1.0) == -0.6
    hard = AccelObserver(gain_per_s=1.0, brake_fade_mps2=0.0)
    hard.estimate_mps2 = 0.8
    assert hard.applied_mps2(-0.01) == 0.0


def test_braking_teaches_it_nothing() -> None:
    observer = AccelObserver(gain_per_s=1.0)
    car = SlopeCar(grade=0.0)
    car.v = 8.0
    amap = ActuationMap.shipped()
    for k in range(40):  # the shipped map brakes harder than asked on flat ground
        t = k * DT_S
        observer.update(t, car.v)
        cmd = amap.to_normalised(-3.0 + observer.applied_mps2(-3.0), 0.0, car.v)
        observer.record(t, car.v, -3.0)
        car.step(cmd.throttle, cmd.brake)
    assert car.v < 8.0 - 3.0 and observer.estimate_mps2 == 0.0
