"""``dgp train pedestrians`` end to end on two tiny collected episodes (the vehicle target, which
has boxes in every frame there): the checkpoint, the metrics of the written file, the resumable
state, and a resume that continues it."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from clients.harness import collect
from training import pedestrians as tp


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("peddata")  # route seeds 0 and 1
    assert (
        collect.main(
            ["--episodes", "2", "--max-steps", "80", "--noise-std", "0", "--out", str(root), "--quiet"]
        )
        == 0
    )
    return root


def test_tiny_training_writes_a_loadable_detector_and_resumes(dataset: Path, tmp_path: Path, capsys) -> None:
    from services.perception.vehicles import VehicleNet

    out = tmp_path / "veh.safetensors"
    argv = ["--data", str(dataset), "--out", str(out), "--target", "vehicles", "--held-out-every", "2"]
    argv += ["--batch-size", "4", "--checkpoint-every", "2", "--warmup-steps", "1"]
    metrics = tp.train(tp.parse_args([*argv, "--steps", "4"]))

    loaded = VehicleNet.load(out)
    assert metrics["model_version"] == loaded.model_version
    assert metrics["score_threshold"] == loaded.config.score_threshold
    assert (
        metrics["steps"] == 4
        and metrics["train_episodes"] == 1
        and metrics["held_out_episodes"] == ["town01_00001"]
    )
    assert json.loads((tmp_path / "veh.metrics.json").read_text()) == metrics
    assert json.loads((tmp_path / "veh.args.json").read_text())["target"] == "vehicles"
    state = torch.load(tmp_path / "veh.train.pt", weights_only=True)
    assert state["step"] == 4 and len(state["losses"]) == 4
    assert set(state["net"]) == set(loaded.state_dict())
    assert not list(tmp_path.glob("*.tmp")), "a temporary file was left behind"

    capsys.readouterr()
    resumed = tp.train(tp.parse_args([*argv, "--steps", "6", "--resume"]))
    assert "resumed from" in capsys.readouterr().out
    again = torch.load(tmp_path / "veh.train.pt", weights_only=True)
    assert again["step"] == 6 and again["losses"][:4] == state["losses"] and len(again["losses"]) == 6
    assert resumed["steps"] == 6 and VehicleNet.load(out).model_version == resumed["model_version"]
