"""``dgp train occupancy``: labels of a frame from the actors of later steps in the frame's
vehicle frame, and a tiny end-to-end run (collected episodes with images, an untrained tiny
perception checkpoint) that writes a loadable head and its metrics, then resumes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from clients.harness.collect import collect_episode
from clients.harness.dataset import (
    FORMAT_VERSION,
    load_episode,
    read_manifest,
    split_episodes,
    write_episode,
    write_manifest,
)
from services.core.occupancy import OccupancySpec, rasterize_boxes
from training import occupancy as to

SPEC = OccupancySpec(
    x_min_m=0.0, x_max_m=16.0, y_min_m=-8.0, y_max_m=8.0, resolution_m=0.5, times_s=(0.0, 0.1, 0.25)
)
DT = 0.05


def _synthetic(T: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """An ego driving north-east from (100, 50) and actors ahead of it moving and turning."""
    k = np.arange(T)
    yaw = 0.6 + 0.02 * k
    ego = np.column_stack([100.0 + 0.3 * k * np.cos(0.6), 50.0 + 0.3 * k * np.sin(0.6), np.full(T, 6.0), yaw])
    actors = np.zeros((T, 4, 7), dtype=np.float32)
    for t in range(T):
        base = ego[0, :2] + 9.0 * np.array([np.cos(0.6), np.sin(0.6)])
        bx, by = base
        actors[t, 0] = [bx + 0.4 * t, by + 0.1 * t, 0.6 + 0.05 * t, 4.5, 1.9, 8.0, 1]  # a car
        actors[t, 1] = [bx - 2.0 + 0.05 * t, by + 3.0, -1.0, 0.5, 0.6, 1.2, 2]  # a pedestrian
        actors[t, 2] = [bx + 1.0, by - 2.0, 0.0, 4.0, 2.0, 0.0, 0]  # kind 0: not an actor
        # row 3: zero padding
    return actors, ego


def test_frame_labels_rasterise_later_steps_in_the_frame_of_t() -> None:
    actors, ego = _synthetic()
    offsets = [0, 2, 5]  # round(times_s / dt)
    for t in (0, 3, 6):
        labels, valid = to.frame_labels(actors, ego, t, SPEC, DT)
        assert labels.shape == SPEC.shape and valid.tolist() == [True, True, True]
        pose = (ego[t, 0], ego[t, 1], ego[t, 3])
        for c, off in enumerate(offsets):
            real = actors[t + off, :2]  # the car and the pedestrian; not the kind-0 row, not padding
            expected = rasterize_boxes(SPEC, pose, [real] * 3).probs[0]
            np.testing.assert_array_equal(labels[c], expected, err_msg=f"t={t} c={c}")
            assert expected.sum() > 10  # both are in the grid
            with_kind0 = rasterize_boxes(SPEC, pose, [actors[t + off]] * 3).probs[0]
            assert not np.array_equal(with_kind0, expected)  # the kind-0 row would have shown
        # the actors move: the channels differ
        assert not np.array_equal(labels[0], labels[2])


def test_frame_labels_past_the_end_are_invalid_and_empty() -> None:
    actors, ego = _synthetic(12)
    labels, valid = to.frame_labels(actors, ego, 9, SPEC, DT)  # steps 9, 11, 14
    assert valid.tolist() == [True, True, False]
    assert labels[0].any() and labels[1].any() and not labels[2].any()
    labels, valid = to.frame_labels(actors, ego, 11, SPEC, DT)  # steps 11, 13, 16
    assert valid.tolist() == [True, False, False] and not labels[1:].any()
    # another step length: 0.25 s is 10 steps of 0.025 s
    labels, valid = to.frame_labels(actors, ego, 0, SPEC, 0.025)
    pose = (ego[0, 0], ego[0, 1], ego[0, 3])
    real = actors[10][actors[10][:, 6] > 0]
    np.testing.assert_array_equal(labels[2], rasterize_boxes(SPEC, pose, [real] * 3).probs[0])
    assert valid.all()


# ----------------------------------------------------------------------------- end to end

STEPS_PER_EPISODE = 30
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
    embedding_dim=32,
    decoder_height_px=16,
    decoder_width_px=32,
    decoder_channels=16,
)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("occdata")
    manifest = {"format_version": FORMAT_VERSION, "town": "town01", "episodes": []}
    for seed in (0, 1):
        name = f"town01_{seed:05d}"
        arrays, meta = collect_episode("town01", seed, images=True, max_steps=STEPS_PER_EPISODE)
        write_episode(root / "episodes" / f"{name}.npz", arrays)
        manifest["episodes"].append(
            {"name": name, "route_seed": seed, "noise_std": 0.0, "images": True, **meta}
        )
    write_manifest(root, manifest)
    return root


@pytest.fixture(scope="module")
def perception_ckpt(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    from services.perception.model import PerceptionConfig, PerceptionNet

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("occ-perception") / "perception.safetensors"
    version = PerceptionNet(PerceptionConfig(**TINY_PERCEPTION), load_pretrained=False).save(path)
    return path, version


@pytest.fixture
def _restore_threads():
    previous = torch.get_num_threads()
    yield
    torch.set_num_threads(previous)


@pytest.mark.usefixtures("_restore_threads")
def test_tiny_training_writes_a_loadable_head_and_metrics_and_resumes(
    dataset: Path, perception_ckpt: tuple[Path, str], tmp_path: Path, monkeypatch, capsys
) -> None:
    from services.perception.inference import PerceptionRuntime
    from services.perception.occupancy import OccupancyHead

    ckpt, perception_version = perception_ckpt
    out = tmp_path / "occ.safetensors"
    argv = ["--data", str(dataset), "--perception", str(ckpt), "--out", str(out), "--steps", "4"]
    argv += ["--batch-size", "4", "--stride", "3", "--max-frames", "6", "--eval-stride", "10"]
    argv += ["--checkpoint-every", "2", "--threads", "1", "--hidden", "8", "--warmup-steps", "1"]
    assert to.main(argv) == 0

    head = OccupancyHead.load(out)
    assert head.perception_model_version == perception_version
    assert head.config.in_channels == 24 and head.config.spec.shape == (5, 16, 16)
    runtime = PerceptionRuntime.from_checkpoint(ckpt, precision="fp32", compile=False)
    runtime.attach_occupancy(head)  # keyed to this very perception model

    metrics = json.loads((tmp_path / "occ.metrics.json").read_text())
    assert metrics["model_version"] == head.model_version
    assert metrics["perception_model_version"] == perception_version
    assert metrics["steps"] == 4 and metrics["train_frames"] == 6
    assert metrics["train_episodes"] == 1 and metrics["held_out_episodes"] == 1
    assert metrics["frames"] == 3  # held-out frames 0, 10, 20 of a 30-step episode
    for key in ("iou", "recall", "precision"):
        assert len(metrics[key]) == 5 and all(0.0 <= v <= 1.0 for v in metrics[key]), key
    assert set(metrics["recall_by_range_t0"]) == {"0-10 m", "10-20 m", "20-40 m"}
    assert all(0.0 <= v <= 1.0 for v in metrics["recall_by_range_t0"].values())
    assert np.isfinite(metrics["loss_first_50"]) and np.isfinite(metrics["loss_last_50"])
    assert json.loads((tmp_path / "occ.args.json").read_text())["steps"] == 4

    # the cached labels are frame_labels of the planned frames; the 1.5 s and 2 s channels of a
    # 1.5 s episode lie past its end for every frame
    cache = torch.load(tmp_path / "occ.occupancy-cache.pt", weights_only=True)
    assert cache["features"].shape == (6, 24, 8, 8) and cache["features"].dtype == torch.float16
    assert cache["labels"].shape == (6, 5, 16, 16) and cache["labels"].dtype == torch.uint8
    assert not cache["valid"][:, 3:].any() and cache["valid"][:, 0].all()
    train_names, _ = split_episodes(read_manifest(dataset))
    plan = to._frame_plan(str(dataset), train_names, 3, 6)
    assert len(plan) == 6
    for i, (name, t) in enumerate(plan):
        ep = load_episode(dataset, name, images=False)
        labels, valid = to.frame_labels(ep["actors"], ep["ego_states"], t, head.config.spec, 0.05)
        np.testing.assert_array_equal(cache["labels"][i].numpy(), labels.astype(np.uint8))
        np.testing.assert_array_equal(cache["valid"][i].numpy(), valid)

    state = torch.load(tmp_path / "occ.train.pt", weights_only=True)
    assert state["step"] == 4 and len(state["losses"]) == 4
    first_losses = list(state["losses"])

    # resume to 6 steps: two more optimiser steps from the saved state, the cached features reused
    calls = []
    original = to._loss

    def counting(*args, **kwargs):
        calls.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(to, "_loss", counting)
    capsys.readouterr()
    resume_argv = [*argv, "--resume"]
    resume_argv[resume_argv.index("--steps") + 1] = "6"
    assert to.main(resume_argv) == 0
    printed = capsys.readouterr().out
    assert "resumed from" in printed and "at step 4" in printed and "using cached features" in printed
    assert len(calls) == 2
    state = torch.load(tmp_path / "occ.train.pt", weights_only=True)
    assert state["step"] == 6 and len(state["losses"]) == 6 and state["losses"][:4] == first_losses
    metrics = json.loads((tmp_path / "occ.metrics.json").read_text())
    assert metrics["steps"] == 6 and OccupancyHead.load(out).model_version == metrics["model_version"]
    assert metrics["model_version"] != head.model_version


def test_rejects_a_data_set_without_actors(tmp_path: Path, perception_ckpt: tuple[Path, str], capsys) -> None:
    root = tmp_path / "old"
    arrays, meta = collect_episode("town01", 0, images=True, max_steps=6)
    del arrays["actors"]
    for name in ("town01_00000", "town01_00001"):
        write_episode(root / "episodes" / f"{name}.npz", arrays)
    write_manifest(
        root,
        {
            "format_version": FORMAT_VERSION,
            "town": "town01",
            "episodes": [
                {"name": n, "route_seed": 0, "images": True, **meta} for n in ("town01_00000", "town01_00001")
            ],
        },
    )
    previous = torch.get_num_threads()
    try:
        rc = to.main(
            [
                "--data",
                str(root),
                "--perception",
                str(perception_ckpt[0]),
                "--out",
                str(tmp_path / "o.safetensors"),
                "--steps",
                "1",
                "--threads",
                "1",
            ]
        )
    finally:
        torch.set_num_threads(previous)
    assert rc == 2 and "no 'actors' array" in capsys.readouterr().out
