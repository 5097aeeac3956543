"""``dgp train cil`` end to end on a tiny data set made with ``dgp collect`` and an untrained tiny
perception checkpoint: the checkpoint loads and serves, the metrics are complete, the embedding
cache is reused and ``--resume`` continues."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from training import cil as tc

TINY_PERCEPTION = dict(
    bev_x_max_m=16.0,
    bev_y_min_m=-8.0,
    bev_y_max_m=8.0,
    bev_resolution_m=1.0,
    voxel_layers=2,
    resnet_channels=16,
    attention_channels=8,
    encoder_channels=(16, 32),
    encoder_hidden=64,
    embedding_dim=32,  # the head's input follows the perception's embedding size
    decoder_height_px=16,
    decoder_width_px=32,
    decoder_channels=16,
)
STEPS = 40


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from clients.harness import collect

    root = tmp_path_factory.mktemp("cil-data") / "town01"
    argv = ["--town", "town01", "--episodes", "2", "--max-steps", "40", "--out", str(root), "--quiet"]
    assert collect.main(argv) == 0
    return root


@pytest.fixture(scope="module")
def perception(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    from services.perception.model import PerceptionConfig, PerceptionNet

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("cil-perception") / "perception.safetensors"
    return path, PerceptionNet(PerceptionConfig(**TINY_PERCEPTION), load_pretrained=False).save(path)


def _argv(data: Path, perception: Path, out: Path, steps: int = STEPS) -> list[str]:
    argv = ["--data", str(data), "--perception", str(perception), "--out", str(out)]
    argv += ["--steps", str(steps), "--batch-size", "16", "--stride", "2", "--eval-stride", "4"]
    return [*argv, "--eval-every", "20", "--checkpoint-every", "20", "--threads", "1", "--quiet"]


@pytest.fixture(scope="module")
def trained(dataset, perception, tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("cil-out") / "cil.safetensors"
    assert tc.main(_argv(dataset, perception[0], out)) == 0
    return out, json.loads(tc.output_paths(out)["metrics"].read_text())


def test_training_writes_a_loadable_checkpoint_and_complete_metrics(trained, perception, dataset):
    from clients.harness.dataset import read_manifest, split_episodes
    from services.cil.model import CilHead, read_checkpoint_info

    out, metrics = trained
    paths = tc.output_paths(out)
    for key in ("checkpoint", "args", "metrics", "state", "cache"):
        assert paths[key].is_file(), key
    head = CilHead.load(out)
    info = read_checkpoint_info(out)
    assert head.model_version == metrics["model_version"] and head.config.embedding_dim == 32
    assert info["perception_model_version"] == perception[1] == metrics["perception_model_version"]
    assert info["weights_dtype"] == "float16" and metrics["steps"] == STEPS
    train_eps, held_eps = split_episodes(read_manifest(dataset))
    assert metrics["train_episodes"] == train_eps and metrics["held_out_episodes"] == held_eps
    assert metrics["train_frames"] == 20  # 40 steps, every 2nd
    held = metrics["held_out"]
    assert held["frames"] == 9  # t = 4, 8, ..., 36
    for key in (
        "steer_mae",
        "longitudinal_mae",
        "throttle_mae",
        "brake_mae",
        "steer_mae_repeat",
        "longitudinal_mae_repeat",
    ):
        assert np.isfinite(held[key]) and 0.0 <= held[key] <= 2.0, key
    assert [h["step"] for h in metrics["history"]] == [20]
    assert metrics["train_loss_last"] < metrics["train_loss_first"]
    assert json.loads(paths["args"].read_text())["stride"] == 2


def test_repeat_baseline_is_the_applied_command_of_the_previous_step(dataset, tmp_path):
    from clients.harness.dataset import load_episode, read_manifest

    manifest = read_manifest(dataset)
    name = manifest["episodes"][0]["name"]
    frames = tc.frame_plan(manifest, [name], 4, start=4)
    assert [t for _, t in frames] == list(range(4, 40, 4))

    cache = tc._EmbeddingCache(tmp_path / "cache.pt", "perception-x")
    cache.rows = {f: np.zeros(3, np.float32) for f in frames}  # every frame cached: no perception needed
    data = tc.load_data(str(dataset), frames, None, cache, progress=False)
    ep = load_episode(dataset, name, images=False)
    t = np.array([t for _, t in frames])
    np.testing.assert_allclose(data.previous_applied, ep["applied_controls"][t - 1])
    expert = ep["expert_controls"][t]
    np.testing.assert_allclose(data.target, np.column_stack([expert[:, 2], expert[:, 0] - expert[:, 1]]))
    np.testing.assert_allclose(data.speed_mps, ep["ego_states"][t, 2], rtol=1e-6)


def test_served_checkpoint_answers_like_the_training_embeddings(trained, perception, dataset):
    """The service path (decode -> act) on a frame embedded like the training frames."""
    from clients.harness.dataset import load_episode, read_manifest
    from services.cil.service import load_policy
    from services.core.types import EgoState, Route
    from services.perception.inference import PerceptionRuntime
    from services.perception.waypoints import waypoints_to_vehicle
    from services.runtime import codec

    out, _ = trained
    runtime = PerceptionRuntime.from_checkpoint(perception[0], compile=False)
    manifest = read_manifest(dataset)
    name = manifest["episodes"][0]["name"]
    ep = load_episode(dataset, name)
    t = 10
    x, y, v, yaw = ep["ego_states"][t]
    wp = waypoints_to_vehicle(ep["waypoints_xy_m"][t].astype(np.float64), np.array([x, y]), yaw)
    cam = manifest["episodes"][0]["camera"]
    m = runtime.embed_one(
        ep["images"][t], [cam], wp.float().numpy(), float(v), float(ep["target_speed_mps"][t])
    )
    header = codec.make_header("ego", episode_id="e", sequence=t)
    msg = codec.encode_embedding(
        header,
        m,
        Route(ep["waypoints_xy_m"][t].astype(np.float64)),
        EgoState(x, y, v, yaw),
        model_version=runtime.model_version,
        target_speed_mps=float(ep["target_speed_mps"][t]),
    )
    policy = load_policy(out)
    control = policy.act(codec.decode_embedding(msg.SerializeToString()))
    with torch.no_grad():
        steer, a = policy.head(torch.from_numpy(m), float(v), float(ep["target_speed_mps"][t]))[0].tolist()
    assert control.steer == pytest.approx(steer) and control.throttle - control.brake == pytest.approx(a)


def test_rerun_reuses_the_cache_and_resume_continues(trained, dataset, perception, monkeypatch):
    import training.goal_flow

    out, _ = trained

    def no_embedding(*args, **kwargs):
        raise AssertionError("the cache holds every frame: nothing should be embedded again")

    monkeypatch.setattr(training.goal_flow, "embed_frames", no_embedding)
    assert tc.main([*_argv(dataset, perception[0], out, steps=STEPS + 10), "--resume"]) == 0
    metrics = json.loads(tc.output_paths(out)["metrics"].read_text())
    assert metrics["steps"] == STEPS + 10
    assert torch.load(tc.output_paths(out)["state"], weights_only=True)["step"] == STEPS + 10


def test_usage_errors(tmp_path, capsys):
    with pytest.raises(SystemExit):
        tc.parse_args(["--stride", "0"])
    assert "--stride" in capsys.readouterr().err
    missing = ["--data", str(tmp_path / "none"), "--out", str(tmp_path / "c.safetensors")]
    assert tc.main(missing) == 2
    assert "not a data set" in capsys.readouterr().err
