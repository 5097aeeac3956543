"""The mpc service's compute path with occupancy (no bus): settings -> planner config, a goal
set whose occupancy blocks every candidate -> a fail-safe Control, one that blocks nothing ->
the plan's own first action."""

from __future__ import annotations

import numpy as np
import pytest

from services.core.actuation import ActuationMap, ActuationParams
from services.core.occupancy import DEFAULT_SPEC, OccupancyGrid, rasterize_boxes
from services.core.types import EgoState, GoalSet, Route
from services.mpc.service import MpcSettings, VehiclePlanners, build_spec
from services.runtime import codec
from services.runtime.settings import load_settings
from services.runtime.topics import CONTROL, PLAN

ROUTE = Route(np.column_stack([np.arange(0.0, 60.0, 2.0), np.zeros(30)]), road_half_width_m=3.5)
EGO = EgoState(0.0, 0.0, 6.0, 0.0)


def _goals() -> GoalSet:
    d = np.array([-1.0, 0.0, 1.0])
    frenet = np.column_stack([np.full(3, 13.0), d, np.full(3, 6.5), np.zeros(3)])
    return GoalSet(frenet=frenet, cartesian=frenet.copy(), log_prob=np.array([0.0, 1.0, 0.0]))


def _payload(occupancy: OccupancyGrid | None, sequence: int = 1) -> bytes:
    header = codec.make_header("veh-1", episode_id="ep-1", sequence=sequence)
    msg = codec.encode_goal_set(header, _goals(), ROUTE, EGO, horizon_s=2.0, occupancy=occupancy)
    return msg.SerializeToString()


def _spec(settings: MpcSettings | None = None):
    settings = settings or MpcSettings()
    return build_spec(VehiclePlanners(settings.planner_config(), actuation=ActuationMap(ActuationParams())))


def test_settings_select_the_planner_config(monkeypatch) -> None:
    cfg = MpcSettings().planner_config()
    assert cfg.min_clearance_m == 0.3 and cfg.w_progress == 0.1
    monkeypatch.setenv("DGP_MPC_MIN_CLEARANCE_M", "1.5")
    monkeypatch.setenv("DGP_MPC_W_PROGRESS", "0.0")
    cfg = load_settings("mpc", MpcSettings).planner_config()
    assert cfg.min_clearance_m == 1.5 and cfg.w_progress == 0.0
    with pytest.raises(ValueError):
        MpcSettings(min_clearance_m=-1.0)
    with pytest.raises(ValueError):
        MpcSettings(w_progress=11.0)


def test_an_occupancy_that_blocks_every_candidate_gives_a_fail_safe_control() -> None:
    spec = _spec()
    blocked = OccupancyGrid(spec=DEFAULT_SPEC, probs=np.ones(DEFAULT_SPEC.shape), pose=(0.0, 0.0, 0.0))
    msg = spec.decode(_payload(blocked))
    assert msg.occupancy is not None
    result = spec.compute(msg)
    assert result.plan.fail_safe and not result.plan.admissible.any()
    out = {**spec.encode(msg, result), **spec.encode_late(msg, result)}
    control = codec.decode_control(out[CONTROL].SerializeToString())
    assert control.fail_safe
    assert control.accel_mps2 < 0.0 and control.steer_rad == 0.0
    assert control.control.brake > 0.0 and control.control.throttle == 0.0 and control.control.steer == 0.0
    plan = codec.decode_plan(out[PLAN].SerializeToString()).plan
    assert not plan.admissible.any()
    # the RPC reply carries the same flag
    reply_control, _ = codec.decode_planner_output(spec.reply(out).SerializeToString())
    assert reply_control.fail_safe


def test_an_occupancy_that_blocks_nothing_keeps_the_plan(monkeypatch) -> None:
    spec = _spec()
    # a car in the next lane but one: no candidate comes near it
    box = np.array([[14.0, 8.0, 0.0, 4.5, 2.0, 0.0, 1.0]])
    aside = rasterize_boxes(DEFAULT_SPEC, (0.0, 0.0, 0.0), [box] * 5)
    for occupancy, sequence in ((None, 1), (aside, 2)):
        msg = spec.decode(_payload(occupancy, sequence))
        result = spec.compute(msg)
        out = {**spec.encode(msg, result), **spec.encode_late(msg, result)}
        control = codec.decode_control(out[CONTROL].SerializeToString())
        assert not control.fail_safe and not result.plan.fail_safe
        assert result.plan.chosen == 1 and result.plan.admissible.all()
        assert control.accel_mps2 == pytest.approx(float(result.plan.controls[1, 0, 0]), abs=1e-6)


def test_build_spec_uses_the_planners_it_is_given() -> None:
    """An empty VehiclePlanners is falsy (``__len__`` 0): it must not be swapped for a default one,
    which would drop the settings' planner config and the actuation map."""
    planners = VehiclePlanners(
        MpcSettings(w_progress=2.0).planner_config(), actuation=ActuationMap(ActuationParams())
    )
    spec = build_spec(planners)
    spec.compute(spec.decode(_payload(None)))
    assert len(planners) == 1 and planners.get("veh-1", "ep-1").config.w_progress == 2.0


def test_the_clearance_setting_reaches_the_planner() -> None:
    # a car ahead whose gap to the straight candidates is a few metres: admissible with the
    # default 0.3 m, a fail-safe when the service asks for more than that gap
    box = np.array([[24.0, 0.0, 0.0, 4.5, 2.0, 0.0, 1.0]])
    ahead = rasterize_boxes(DEFAULT_SPEC, (0.0, 0.0, 0.0), [box] * 5)
    spec = _spec()
    result = spec.compute(spec.decode(_payload(ahead)))
    assert not result.plan.fail_safe
    gap = float(result.plan.clearance_m.max())
    assert 0.3 < gap < 9.0
    strict = _spec(MpcSettings(min_clearance_m=min(gap + 0.5, 10.0)))
    msg = strict.decode(_payload(ahead))
    result = strict.compute(msg)
    assert result.plan.fail_safe
    assert codec.decode_control(strict.encode(msg, result)[CONTROL].SerializeToString()).fail_safe
