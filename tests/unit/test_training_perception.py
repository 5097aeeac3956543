"""``dgp train perception`` on a tiny data set made with ``dgp collect``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from clients.harness import collect
from clients.harness.dataset import iter_samples, read_manifest
from training import perception as tp


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("percdata")
    rc = collect.main(["--town", "town01", "--episodes", "2", "--max-steps", "60", "--out", str(root)])
    assert rc == 0
    return root


def test_make_batch_builds_the_vae_batch_in_the_vehicle_frame(dataset: Path):
    manifest = read_manifest(dataset)
    cameras = {e["name"]: e["camera"] for e in manifest["episodes"]}
    samples = [s for _, s in zip(range(3), iter_samples(dataset, horizon=1, history=1), strict=False)]
    batch = tp.make_batch(samples, cameras, (36, 64))
    assert batch["image"].shape == (3, 3, 144, 256) and batch["image"].dtype == torch.float32
    assert float(batch["image"].min()) >= 0.0 and float(batch["image"].max()) <= 1.0
    assert batch["next_image"].shape == (3, 3, 36, 64)
    assert len(batch["camera"]) == 3
    s = samples[1]
    x, y, _, yaw = s.ego_state
    d = s.waypoints_xy_m[-1] - np.array([x, y])
    expected = [np.cos(yaw) * d[0] + np.sin(yaw) * d[1], -np.sin(yaw) * d[0] + np.cos(yaw) * d[1]]
    np.testing.assert_allclose(batch["waypoints_vehicle"][1, -1].numpy(), expected, atol=1e-3)
    # the route lies ahead of the vehicle: positive forward coordinate
    assert float(batch["waypoints_vehicle"][:, -1, 0].min()) > 10.0
    assert batch["next_speed_mps"][1] == pytest.approx(s.next_speed_mps)
    assert batch["next_steer"][1] == pytest.approx(float(s.next_expert_control[2]))
    # the command applied at t - 1 (zeros at the first step), as the live observation carries it
    applied = np.load(dataset / "episodes" / f"{s.episode}.npz")["applied_controls"]
    np.testing.assert_allclose(batch["last_control"][1].numpy(), applied[s.t - 1] if s.t else 0.0)
    assert samples[0].t == 0 and not batch["last_control"][0].any()


def test_tiny_run_lowers_the_loss_and_writes_a_loadable_checkpoint(dataset: Path, tmp_path: Path):
    out = tmp_path / "perception.safetensors"
    argv = ["--data", str(dataset), "--out", str(out), "--steps", "4", "--batch-size", "4"]
    argv += ["--lr", "3e-4", "--shuffle-buffer", "16", "--checkpoint-every", "2", "--eval-max-samples", "8"]
    argv += ["--recon-examples", "3", "--quiet"]
    assert tp.main(argv) == 0
    paths = tp.output_paths(out)
    for key in ("checkpoint", "args", "metrics", "recon", "state"):
        assert paths[key].is_file(), key
    metrics = json.loads(paths["metrics"].read_text())
    before, after = metrics["probe_initial"], metrics["probe_final"]
    assert after["loss"] < before["loss"] and after["recon"] < before["recon"], (before, after)
    assert metrics["held_out_samples"] == 8 and len(metrics["held_out_episodes"]) == 1
    for key in ("speed_mae_mps", "speed_mae_repeat_mps", "steer_mae", "steer_mae_repeat", "recon_mse"):
        assert np.isfinite(metrics[key]) and metrics[key] >= 0.0, key
    assert json.loads(paths["args"].read_text())["steps"] == 4

    from PIL import Image

    with Image.open(paths["recon"]) as png:
        assert png.size == (3 * 64 + 2 * 2, 3 * 36 + 2 * 2)

    from services.perception.inference import PerceptionRuntime

    runtime = PerceptionRuntime.from_checkpoint(out, precision="fp32", compile=False)
    assert runtime.model_version == metrics["model_version"]
    sample = next(iter_samples(dataset, horizon=1, history=1))
    cam = read_manifest(dataset)["episodes"][0]["camera"]
    m = runtime.embed_one(sample.image, [cam], np.array([[2.0 * k, 0.0] for k in range(20)]), 5.0, 9.0)
    assert m.shape == (256,) and np.isfinite(m).all()

    # resume: continue from the saved state for two more steps
    assert tp.main([*argv[:5], "6", *argv[6:], "--resume"]) == 0
    assert json.loads(paths["metrics"].read_text())["steps"] == 6
    assert torch.load(paths["state"], weights_only=True)["step"] == 6


def test_rejects_a_missing_data_folder(tmp_path: Path):
    assert tp.main(["--data", str(tmp_path / "nope"), "--out", str(tmp_path / "p.safetensors")]) == 1


def test_training_batches_mix_episodes_and_cover_every_step_once_per_epoch(dataset: Path):
    """Batches must not be single-episode (batch-norm statistics would then be per episode)."""
    manifest = read_manifest(dataset)
    episodes = [e["name"] for e in manifest["episodes"]]
    args = tp.Args(data=str(dataset), stride=1, mix_episodes=2)
    seen = [(s.episode, s.t) for s in tp._mixed_samples(args, episodes, np.random.default_rng(0))]
    expected = [(s.episode, s.t) for s in iter_samples(dataset, episodes, horizon=1, history=1)]
    assert sorted(seen) == sorted(expected)  # one epoch: every step exactly once
    first_half = {ep for ep, _ in seen[: len(seen) // 2]}
    assert first_half == set(episodes)  # interleaved, not one episode after the other
    args = tp.Args(data=str(dataset), stride=1, mix_episodes=2, batch_size=8, shuffle_buffer=16)
    batches = tp._training_batches(args, episodes, np.random.default_rng(1))
    mixed = [len({s.episode for s in next(batches)}) > 1 for _ in range(6)]
    assert sum(mixed) >= 5


def test_stage_two_refits_the_decoder_and_keeps_the_encoder(dataset: Path, tmp_path: Path, capsys):
    from services.perception.model import PerceptionNet
    from training import perception_decoder as td

    init = tmp_path / "stage1.safetensors"
    argv = ["--data", str(dataset), "--out", str(init), "--steps", "2", "--batch-size", "4"]
    assert tp.main([*argv, "--shuffle-buffer", "8", "--eval-max-samples", "4", "--quiet"]) == 0
    out = tmp_path / "stage2.safetensors"
    argv = ["--data", str(dataset), "--init", str(init), "--out", str(out), "--steps", "60"]
    argv += ["--batch-size", "16", "--lr", "3e-3", "--warmup-steps", "5", "--eval-every", "30"]
    argv += ["--eval-max-samples", "12", "--recon-examples", "2", "--quiet"]
    argv += ["--config-json", '{"dynamics_hidden": 64}']
    assert td.main(argv) == 0
    metrics = json.loads(td.output_paths(out)["metrics"].read_text())
    assert metrics["encoder_unchanged"] is True
    assert metrics["train_loss_last"] < metrics["train_loss_first"]
    assert [c["step"] for c in metrics["held_out_curve_cached"]] == [0, 30, 60]
    assert metrics["held_out_samples"] == 12 and np.isfinite(metrics["steer_mae"])
    assert "decoder.dynamics.0.weight" in metrics["init"]["new_decoder"]  # resized: fresh
    assert "decoder.project.0.weight" in metrics["init"]["kept_decoder"]
    a, b = PerceptionNet.load(init), PerceptionNet.load(out)
    assert a.model_version != b.model_version
    sample = next(iter_samples(dataset, horizon=1, history=1))
    image = torch.from_numpy(sample.image).permute(2, 0, 1)[None]
    cam = read_manifest(dataset)["episodes"][0]["camera"]
    wp = torch.tensor([[[2.0 * k, 0.1 * k] for k in range(20)]])
    with torch.inference_mode():
        torch.testing.assert_close(a(image, cam, wp, 4.0, 8.0), b(image, cam, wp, 4.0, 8.0))
    assert bool((b.context_std != 1.0).any())  # standardisation fitted and saved (float32)
    # a second run with the same inputs reads the cache instead of encoding again
    capsys.readouterr()
    assert td.main([*argv[:7], "2", *argv[8:]]) == 0
    assert "using the cache" in capsys.readouterr().err
    # another context layout: the posteriors are reused, only q is recomputed (no images)
    other = [*argv[:7], "2", *argv[8:-1], '{"dynamics_hidden": 64, "context_route_points": 0}']
    assert td.main(other) == 0
    assert "recomputing the contexts" in capsys.readouterr().err
    assert PerceptionNet.load(out).config.context_route_points == 0


def test_stage_two_rejects_encoder_changes(tmp_path: Path):
    from training import perception_decoder as td

    with pytest.raises(ValueError, match="decoder-side"):
        td.load_encoder(tmp_path / "x.safetensors", {"embedding_dim": 128})


def test_probe_steer_runs_on_the_decoder_context(dataset: Path, capsys):
    from training import probe_steer

    assert (
        probe_steer.main(["--data", str(dataset), "--steps", "3", "--stride", "1", "--test-stride", "1"]) == 0
    )
    out = capsys.readouterr().out
    assert "repeat the current value" in out and "full q (+ route vector): steer MAE" in out
