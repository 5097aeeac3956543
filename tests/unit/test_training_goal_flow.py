"""`dgp train goal-flow` on a tiny state-only data set: it learns, writes its outputs, resumes."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from training import goal_flow as tgf

HORIZON = 20


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from clients.harness import collect

    out = tmp_path_factory.mktemp("gf-data") / "town01"
    argv = ["--town", "town01", "--episodes", "2", "--max-steps", "80", "--out", str(out), "--no-images"]
    assert collect.main(argv) == 0
    return out


def _argv(data: Path, out: Path, *extra: str) -> list[str]:
    return [
        "--data",
        str(data),
        "--context",
        "state",
        "--out",
        str(out),
        "--horizon",
        str(HORIZON),
        "--steps",
        "150",
        "--batch-size",
        "64",
        "--num-goals",
        "16",
        "--eval-every",
        "50",
        "--checkpoint-every",
        "100",
        "--hidden",
        "64,64",
        "--context-encoder",
        "64",
        "--threads",
        "1",
        "--quiet",
        *extra,
    ]


@pytest.fixture(scope="module")
def trained(data_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("gf-out") / "goal_flow.safetensors"
    assert tgf.main(_argv(data_dir, out)) == 0
    metrics = json.loads(tgf.output_paths(out)["metrics"].read_text())
    return out, metrics


def test_training_lowers_the_nll_and_writes_checkpoint_metrics_args_and_figure(trained):
    from services.goal_flow.model import GoalFlow, read_checkpoint_info

    out, metrics = trained
    paths = tgf.output_paths(out)
    assert metrics["steps"] == 150 and metrics["context"] == "state" and metrics["context_is_stand_in"]
    assert metrics["train_nll_final"] < metrics["train_nll_initial"] - 1.0
    assert len(metrics["train_episodes"]) == 1 and len(metrics["held_out_episodes"]) == 1
    assert set(metrics["train_episodes"]).isdisjoint(metrics["held_out_episodes"])  # split by episode
    assert [h["step"] for h in metrics["history"]] == [50, 100]

    flow = GoalFlow.load(out)
    assert flow.model_version == metrics["model_version"]
    info = read_checkpoint_info(out)
    assert info["horizon_steps"] == str(HORIZON) and info["context"] == "state"

    held = metrics["held_out"]
    assert held["frames"] == 80 - HORIZON and held["k"] == 16
    assert math.isfinite(held["nll"])
    # the best of K samples includes the first one, so it can never be worse
    assert held["min_fde_at_k"] <= held["fde_at_1"]
    assert held["min_ade_at_k"] == held["min_fde_at_k"]  # one goal state: ADE = FDE by definition
    assert 0.0 <= held["coverage"] <= 1.0 and held["baseline_fde"] > 0.0

    args = tgf.Args(**json.loads(paths["args"].read_text()))
    assert args.horizon == HORIZON and args.context == "state"
    assert paths["figure"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert paths["state"].exists()


def test_the_service_reads_the_trained_checkpoint_and_its_horizon(trained):
    from services.goal_flow.service import load_sampler

    out, metrics = trained
    sampler = load_sampler(out, num_goals=5, seed=1)
    assert sampler.model_version == metrics["model_version"]
    assert sampler.horizon_steps == HORIZON and sampler.horizon_s == pytest.approx(1.0)


def test_resume_continues_from_the_saved_step(trained, data_dir, tmp_path):
    import shutil

    src = tgf.output_paths(trained[0])
    out = tmp_path / "goal_flow.safetensors"
    shutil.copy(src["state"], tgf.output_paths(out)["state"])
    argv = _argv(data_dir, out, "--resume")
    argv[argv.index("--steps") + 1] = "170"
    assert tgf.main(argv) == 0
    metrics = json.loads(tgf.output_paths(out)["metrics"].read_text())
    assert metrics["steps"] == 170
    assert metrics["train_nll_initial"] is None  # not re-measured: training did not start afresh
    assert [h["step"] for h in metrics["history"]] == [50, 100]


def test_state_context_is_256_d_and_zero_padded(data_dir):
    from clients.harness.dataset import iter_samples
    from services.core.frenet import states_to_frenet
    from services.core.spline import CubicSplinePath

    sample = next(iter(iter_samples(data_dir, horizon=HORIZON, images=False)))
    path = CubicSplinePath(sample.waypoints_xy_m)
    ego_f = states_to_frenet(path, sample.ego_state)
    vec = tgf.state_context(sample.ego_state, sample.waypoints_xy_m, sample.target_speed_mps, path, ego_f)
    p = sample.waypoints_xy_m.shape[0]
    used = 2 + 2 * p + p + 20 + 2
    assert vec.shape == (256,) and vec.dtype == np.float32
    assert np.all(vec[used:] == 0.0) and np.any(vec[:used] != 0.0)
    assert vec[0] == pytest.approx(sample.ego_state[2] / 10.0)


def test_unsupported_options_fail_clearly(data_dir, tmp_path, capsys):
    out = tmp_path / "g.safetensors"
    assert tgf.main(_argv(data_dir, out, "--finetune-perception")) == 2
    assert "not implemented" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        tgf.parse_args(["--data", str(data_dir)])  # perception context without a checkpoint
    assert "--context state" in capsys.readouterr().err


def test_perception_context_uses_the_frozen_encoder_and_records_its_version(tmp_path):
    from clients.harness import collect
    from services.goal_flow.model import read_checkpoint_info
    from services.perception.model import PerceptionConfig, PerceptionNet

    data = tmp_path / "img"
    assert collect.main(["--town", "town01", "--episodes", "2", "--max-steps", "24", "--out", str(data)]) == 0
    perception = tmp_path / "perception.safetensors"
    version = PerceptionNet(PerceptionConfig(), load_pretrained=False).save(
        perception
    )  # untrained: plumbing only
    out = tmp_path / "goal_flow.safetensors"
    argv = _argv(data, out, "--context", "perception", "--perception", str(perception), "--horizon", "8")
    argv[argv.index("--steps") + 1] = "10"
    assert tgf.main(argv) == 0
    metrics = json.loads(tgf.output_paths(out)["metrics"].read_text())
    assert metrics["context"] == "perception" and not metrics["context_is_stand_in"]
    assert metrics["perception_model_version"] == version
    assert read_checkpoint_info(out)["perception_model_version"] == version
    assert metrics["held_out"]["frames"] == 24 - 8
