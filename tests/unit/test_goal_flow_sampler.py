"""The goal-flow service's sampler: perception-version check (no bus)."""

from __future__ import annotations

import dataclasses
import logging

import torch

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
