"""``dgp train perception-int8`` on a tiny collected data set: calibration frames come from the
training split only, the written file reads back, and the int8 model it yields is measured
against fp32 on the held-out episode."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from clients.harness import collect
from clients.harness.dataset import (
    read_manifest,
    split_episodes,
)
from services.perception.int8 import Calibration
from services.perception.model import PerceptionConfig, PerceptionNet
from training import perception_int8 as pi

TINY = PerceptionConfig(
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
    precision="fp32",
)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("int8data")
    argv = ["--episodes", "3", "--max-steps", "20", "--noise-std", "0", "--out", str(root), "--quiet"]
    assert collect.main(argv) == 0
    return root


def test_calibration_frames_come_evenly_from_the_named_episodes(dataset: Path) -> None:
    train, _ = split_episodes(read_manifest(dataset), 0.2, 0)
    cal = pi.calibration_frames(str(dataset), train, 7)
    assert len(cal.images) == 7 and cal.images.dtype == np.uint8
    assert cal.waypoints_vehicle.shape[1:] == (20, 2)
    # vehicle frame: the route starts near the car and leads ahead of it
    assert np.all(np.abs(cal.waypoints_vehicle[:, 0]).max(axis=-1) < 5.0)
    assert str(len(train)) in cal.source


@pytest.mark.slow
def test_the_script_writes_frames_and_metrics_of_a_faithful_int8_model(dataset: Path, tmp_path: Path) -> None:
    import torch

    torch.manual_seed(0)
    ckpt = tmp_path / "p.safetensors"
    PerceptionNet(TINY).save(ckpt)
    out = tmp_path / "cal.npz"
    assert (
        pi.main(
            [
                "--data",
                str(dataset),
                "--checkpoint",
                str(ckpt),
                "--out",
                str(out),
                "--frames",
                "12",
                "--eval-frames",
                "10",
            ]
        )
        == 0
    )
    assert len(Calibration.load(out).images) == 12
    metrics = json.loads((tmp_path / "cal.int8.metrics.json").read_text())
    _, held_out = split_episodes(read_manifest(dataset), 0.2, 0)
    assert metrics["eval_episodes"] == held_out and metrics["frames"] == 10
    assert metrics["embedding_cosine_mean"] > 0.98  # an untrained tiny model, yet close to fp32
