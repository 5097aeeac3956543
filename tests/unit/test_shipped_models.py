"""The checkpoints shipped in ``models/`` load with the current code and fit each other.

A format change that leaves a stale file behind, or a goal flow trained on another perception
model than the one shipped, fails here rather than at service start-up."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

MODELS = Path(__file__).resolve().parents[2] / "models"


def test_the_shipped_perception_checkpoint_loads_and_matches_its_metrics_and_card():
    from services.perception.model import PerceptionNet

    net = PerceptionNet.load(MODELS / "perception.safetensors")  # verifies the content hash
    metrics = json.loads((MODELS / "perception.metrics.json").read_text())
    assert net.model_version == metrics["model_version"]
    assert net.model_version in (MODELS / "README.md").read_text()
    # the model card's claim: held-out next speed and steering below the repeat baselines
    assert metrics["speed_mae_mps"] < metrics["speed_mae_repeat_mps"]
    assert metrics["steer_mae"] < metrics["steer_mae_repeat"]
    assert bool((net.context_std != 1.0).any())  # standardisation statistics were fitted


def test_the_shipped_goal_flow_was_trained_on_the_shipped_perception():
    from services.goal_flow.model import GoalFlow, read_checkpoint_info
    from services.perception.model import read_checkpoint_info as perception_info

    path = MODELS / "goal_flow.safetensors"
    flow = GoalFlow.load(path)
    info = read_checkpoint_info(path)
    assert (
        info.get("perception_model_version")
        == perception_info(MODELS / "perception.safetensors")["model_version"]
    )
    assert flow.model_version in (MODELS / "README.md").read_text()


@pytest.mark.parametrize("name", ["actuation.json", "actuation_default.json"])
def test_the_shipped_actuation_maps_load_and_round_trip(name: str):
    from services.core.actuation import ActuationMap

    amap = ActuationMap.from_file(MODELS / name)  # validates every field
    for accel_mps2, steer_rad in ((-2.0, 0.1), (0.5, -0.2), (1.5, 0.0)):
        control = amap.to_normalised(accel_mps2, steer_rad, 5.0)
        assert amap.to_physical(control, 5.0) == pytest.approx((accel_mps2, steer_rad), abs=1e-6)


def test_the_shipped_cil_head_was_trained_on_the_shipped_perception():
    from services.cil.model import CilHead, read_checkpoint_info
    from services.perception.model import read_checkpoint_info as perception_info

    path = MODELS / "cil.safetensors"
    head = CilHead.load(path)  # verifies the content hash
    info = read_checkpoint_info(path)
    metrics = json.loads((MODELS / "cil.metrics.json").read_text())
    perception = perception_info(MODELS / "perception.safetensors")["model_version"]
    assert info["perception_model_version"] == perception == metrics["perception_model_version"]
    assert head.model_version == metrics["model_version"]
    assert head.model_version in (MODELS / "README.md").read_text()
    assert head.config.embedding_dim == 256
    # the model card's claim: held-out steering well below repeating the previous command
    assert metrics["held_out"]["steer_mae"] < metrics["held_out"]["steer_mae_repeat"]
