"""The patience rule (``PlannerConfig.patience_after_s``): a car held by the fail-safe for long
enough re-judges its candidates against the confident cells only (``patience_threshold``), so
that the soft edge of a blob (a car waiting for the ego) stops blocking it; what is confidently
occupied still holds it."""

from __future__ import annotations

import numpy as np
import pytest

from services.core.actuation import ActuationMap, ActuationParams
from services.core.occupancy import DEFAULT_SPEC, OccupancyGrid, rasterize_boxes
from services.core.types import EgoState, Route
from services.mpc.planner import Planner, PlannerConfig, goal_set_from_frenet

AMAP = ActuationMap(ActuationParams())
LANE = Route(np.column_stack([np.arange(0.0, 80.0, 2.0), np.zeros(40)]), road_half_width_m=1.75)
STOPPED = EgoState(0.0, 0.0, 0.0, 0.0)
GOALS = goal_set_from_frenet(LANE, np.array([[10.0, 0.0, 4.0, 0.0], [14.0, 0.0, 5.0, 0.0]]))
DT_S = 0.05

# a car waiting at the left, its body 2.2 m from the ego's axis (1.25 m from its side) ...
WAITING_CAR = np.array([[6.0, 3.15, 0.0, 4.5, 1.9, 0.0, 1.0]])
# ... and the network's blurred edge of it, 1 m closer, just above the 0.5 threshold
SOFT_EDGE = np.array([[6.0, 1.95, 0.0, 4.5, 0.5, 0.0, 1.0]])
# a car standing in the lane ahead, 1 m from the front bumper
AHEAD = np.array([[3.55 + 1.0 + 2.25, 0.0, 0.0, 4.5, 1.9, 0.0, 1.0]])


def _grid(core: np.ndarray, edge: np.ndarray | None = None) -> OccupancyGrid:
    """``core`` boxes at p = 0.95 and ``edge`` boxes at p = 0.6, in every time channel."""
    times = len(DEFAULT_SPEC.times_s)
    probs = 0.95 * rasterize_boxes(DEFAULT_SPEC, (0.0, 0.0, 0.0), [core] * times).probs
    if edge is not None:
        soft = 0.6 * rasterize_boxes(DEFAULT_SPEC, (0.0, 0.0, 0.0), [edge] * times).probs
        probs = np.maximum(probs, soft)
    return OccupancyGrid(spec=DEFAULT_SPEC, probs=probs, pose=(0.0, 0.0, 0.0))


def _hold(planner: Planner, grid: OccupancyGrid, seconds: float) -> list:
    """Plan while standing for ``seconds`` of observation time; the plans."""
    steps = int(round(seconds / DT_S))
    return [planner.plan(STOPPED, LANE, GOALS, occupancy=grid, time_s=i * DT_S) for i in range(steps + 1)]


def test_the_soft_edge_holds_the_car_until_patience_runs_out_then_it_moves_off() -> None:
    planner = Planner(PlannerConfig(patience_after_s=3.0), actuation=AMAP)
    grid = _grid(WAITING_CAR, SOFT_EDGE)
    plans = _hold(planner, grid, 4.0)
    held = [p.fail_safe for p in plans]
    first_patient = next(i for i, p in enumerate(plans) if p.patient)
    assert all(held[:first_patient]) and first_patient * DT_S == pytest.approx(3.0, abs=1e-9)
    patient = plans[first_patient]
    assert not patient.fail_safe and patient.admissible.any()
    accel = planner.act(patient, 0.0)[1]
    assert accel > 0.0
    # the candidates are admissible only because the edge no longer counts
    assert np.all(patient.clearance_m[patient.admissible] < planner.config.min_clearance_m)


def test_without_patience_the_hold_never_ends() -> None:
    planner = Planner(PlannerConfig(patience_after_s=0.0), actuation=AMAP)
    plans = _hold(planner, _grid(WAITING_CAR, SOFT_EDGE), 6.0)
    assert all(p.fail_safe and not p.patient for p in plans)


def test_patience_never_drives_into_what_is_confidently_there() -> None:
    planner = Planner(PlannerConfig(patience_after_s=1.0), actuation=AMAP)
    plans = _hold(planner, _grid(AHEAD), 3.0)
    assert all(p.fail_safe and not p.patient for p in plans)


def test_patience_counts_only_time_held_by_the_fail_safe_and_resets_when_driving_on() -> None:
    planner = Planner(PlannerConfig(patience_after_s=1.0), actuation=AMAP)
    free = _grid(np.zeros((0, 7)))
    # standing on a free road is not a hold
    for i in range(40):
        assert not planner.plan(STOPPED, LANE, GOALS, occupancy=free, time_s=i * DT_S).fail_safe
    assert planner._held_s == 0.0
    grid = _grid(WAITING_CAR, SOFT_EDGE)
    plans = [planner.plan(STOPPED, LANE, GOALS, occupancy=grid, time_s=2.0 + i * DT_S) for i in range(30)]
    assert any(p.patient for p in plans)
    # driving on faster than creep_release_speed_mps forgets the hold
    fast = EgoState(0.0, 0.0, 3.0, 0.0)
    planner.plan(fast, LANE, GOALS, occupancy=grid, time_s=4.0)
    assert planner._held_s == 0.0
    planner.reset()
    assert planner._held_s == 0.0 and not planner._last_fail_safe


def test_patience_threshold_must_not_be_below_the_occupancy_threshold() -> None:
    with pytest.raises(ValueError, match="patience_threshold"):
        PlannerConfig(patience_threshold=0.4)
    with pytest.raises(ValueError, match="patience_after_s"):
        PlannerConfig(patience_after_s=-1.0)


def test_a_hold_that_flickers_still_adds_up() -> None:
    planner = Planner(PlannerConfig(patience_after_s=1.0), actuation=AMAP)
    held = _grid(WAITING_CAR, SOFT_EDGE)
    free = _grid(np.zeros((0, 7)))
    t = 0.0
    for _ in range(4):  # 0.6 s held, one free plan, 0.6 s held, ...
        for _ in range(12):
            planner.plan(STOPPED, LANE, GOALS, occupancy=held, time_s=t)
            t += DT_S
        assert not planner.plan(STOPPED, LANE, GOALS, occupancy=free, time_s=t).fail_safe
        t += DT_S
    assert planner._held_s >= 1.0
    assert planner.plan(STOPPED, LANE, GOALS, occupancy=held, time_s=t).patient


def test_warmup_keeps_every_timer_and_the_longitudinal_correction() -> None:
    planner = Planner(PlannerConfig(patience_after_s=1.0, accel_gain_per_s=1.0), actuation=AMAP)
    _hold(planner, _grid(WAITING_CAR, SOFT_EDGE), 0.5)
    planner._accel.estimate_mps2 = 0.7
    before = {name: getattr(planner, name) for name in Planner._RUN_STATE}
    planner.warmup()
    after = {name: getattr(planner, name) for name in Planner._RUN_STATE}
    assert after == before and before["_held_s"] > 0.0 and before["_last_fail_safe"]
    assert planner._accel.estimate_mps2 == 0.7
