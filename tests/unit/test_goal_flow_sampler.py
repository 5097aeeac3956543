"""The goal-flow service's sampler: perception-version check, route proposals, occupancy (no bus)."""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import pytest
import torch

from services.core.occupancy import DEFAULT_SPEC, OccupancyGrid
from services.core.route_goals import route_goals
from services.goal_flow.model import GoalFlow, GoalFlowConfig
from services.goal_flow.service import GoalSampler, warmup_embedding
from services.runtime import codec


def test_a_foreign_perception_version_is_answered_with_one_warning(caplog) -> None:
    flow = GoalFlow(GoalFlowConfig()).eval()
    sampler = GoalSampler(
        flow,
        "goal-flow-test",
        num_goals=4,
        generator=torch.Generator().manual_seed(0),
        perception_model_version="perception-aaaaaaaaaaaa",
        route_speed_factors=(),
    )
    msg = codec.decode_embedding(warmup_embedding(sampler.context_dim))
    matching = dataclasses.replace(msg, model_version="perception-aaaaaaaaaaaa")
    foreign = dataclasses.replace(msg, model_version="perception-bbbbbbbbbbbb")
    with caplog.at_level(logging.WARNING, logger="dgp.goal_flow"):
        assert sampler.sample_goals(matching).frenet.shape == (4, 4)
        assert not caplog.records
        for _ in range(3):
            assert sampler.sample_goals(foreign).frenet.shape == (4, 4)
    warnings = [r for r in caplog.records if "perception-bbbbbbbbbbbb" in r.getMessage()]
    assert len(warnings) == 1 and "perception-aaaaaaaaaaaa" in warnings[0].getMessage()


def _sampler(factors: tuple[float, ...] = (1.0, 0.5, 0.0)) -> GoalSampler:
    torch.manual_seed(0)
    flow = GoalFlow(GoalFlowConfig()).eval()
    return GoalSampler(
        flow,
        "goal-flow-test",
        num_goals=5,
        generator=torch.Generator().manual_seed(0),
        route_speed_factors=factors,
    )


def test_route_proposals_follow_the_samples_with_the_flows_own_density() -> None:
    sampler = _sampler()
    msg = codec.decode_embedding(warmup_embedding(sampler.context_dim))
    assert msg.target_speed_mps == pytest.approx(8.0)
    goals = sampler.sample_goals(msg)
    assert goals.frenet.shape == (5 + 3, 4)
    expected = route_goals(
        msg.ego,
        msg.route,
        msg.target_speed_mps,
        sampler.horizon_s,
        lateral_offsets_m=(0.0,),
        speed_factors=(1.0, 0.5, 0.0),
    )
    np.testing.assert_allclose(goals.frenet[5:], expected.frenet, atol=1e-9)
    context = torch.as_tensor(msg.values).reshape(1, -1).expand(3, -1)
    with torch.no_grad():
        lp = sampler.flow.log_prob(torch.as_tensor(expected.frenet, dtype=torch.float32), context)
    np.testing.assert_allclose(goals.log_prob[5:], lp.double().numpy(), rtol=1e-5, atol=1e-5)
    # the last proposal stops within the horizon
    assert goals.frenet[-1, 2] == 0.0


def test_no_route_proposals_without_a_target_speed_or_when_disabled() -> None:
    sampler = _sampler()
    msg = codec.decode_embedding(warmup_embedding(sampler.context_dim))
    assert sampler.sample_goals(dataclasses.replace(msg, target_speed_mps=0.0)).frenet.shape == (5, 4)
    assert _sampler(()).sample_goals(msg).frenet.shape == (5, 4)


def test_the_occupancy_grid_is_forwarded_in_the_goal_set() -> None:
    sampler = _sampler()
    probs = np.zeros(DEFAULT_SPEC.shape, np.float32)
    probs[0, 30:34, 38:42] = 1.0
    grid = OccupancyGrid(DEFAULT_SPEC, probs, (1.0, 2.0, 0.3))
    raw = codec.decode_embedding(warmup_embedding(sampler.context_dim))
    emb = codec.encode_embedding(
        raw.header,
        raw.values,
        raw.route,
        raw.ego,
        occupancy=grid,
        occupancy_version="occ-x",
        target_speed_mps=8.0,
    )
    msg = codec.decode_embedding(emb.SerializeToString())
    out = sampler.encode(msg, sampler.sample_goals(msg))
    goals = codec.decode_goal_set(next(iter(out.values())).SerializeToString())
    assert goals.occupancy is not None
    np.testing.assert_array_equal(goals.occupancy.probs, probs)
    assert goals.occupancy.pose == (1.0, 2.0, 0.3)


def test_a_batch_of_vehicles_gets_the_goal_sets_of_one_after_another() -> None:
    """sample_goals_batch on three embeddings (other routes, speeds and values) equals three
    sample_goals calls in turn on an equally seeded generator; a bad one raises."""

    def sampler() -> GoalSampler:
        torch.manual_seed(0)
        flow = GoalFlow(GoalFlowConfig()).eval()
        return GoalSampler(flow, "goal-flow-test", num_goals=16, generator=torch.Generator().manual_seed(3))

    base = codec.decode_embedding(warmup_embedding(256))
    rng = np.random.default_rng(1)
    msgs = []
    for b in range(3):
        yaw = 0.4 * b
        pts = np.column_stack([np.arange(20) * 2.0, 0.02 * np.arange(20) ** 2 * (b - 1)])
        rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
        route = dataclasses.replace(base.route, waypoints_xy_m=pts @ rot.T + [10.0 * b, -3.0])
        ego = dataclasses.replace(base.ego, x_m=10.0 * b, y_m=-3.0, yaw_rad=yaw, speed_mps=2.0 + b)
        values = rng.normal(size=256).astype(np.float32)
        msgs.append(dataclasses.replace(base, values=values, route=route, ego=ego, target_speed_mps=6.0 + b))
    batched = sampler().sample_goals_batch(msgs)
    one_by_one = sampler()
    for msg, got in zip(msgs, batched, strict=True):
        want = one_by_one.sample_goals(msg)
        np.testing.assert_allclose(got.frenet, want.frenet, atol=1e-5)
        np.testing.assert_allclose(got.cartesian, want.cartesian, atol=1e-4)
        np.testing.assert_allclose(got.log_prob, want.log_prob, atol=1e-4)
        assert len(got.frenet) == 16 + 3  # the samples and this vehicle's route proposals
    assert not np.allclose(batched[0].cartesian[:, :2], batched[1].cartesian[:, :2], atol=0.5)
    bad = dataclasses.replace(msgs[1], values=np.zeros(10, np.float32))
    with pytest.raises(codec.DecodeError, match="dim 10"):
        sampler().sample_goals_batch([msgs[0], bad])
