"""``dgp train occupancy``: labels of a frame from the actors of later steps in the frame's
vehicle frame, the in-memory frame cache, that the :class:`OccupancyNet` learns on a few
rendered frames, and a tiny end-to-end run (collected episodes with images) that writes a
loadable network and its metrics, then resumes."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from clients.harness import collect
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


def test_pedestrian_cells_weigh_more_in_the_loss() -> None:
    class Constant(torch.nn.Module):
        def forward(self, images, cameras):
            return torch.zeros(len(images), 1, 2, 2)

    cache = {
        "images": torch.zeros(1, 3, 4, 4),
        "cameras": [{}],
        "labels": torch.tensor([[[[0, 1], [2, 0]]]], dtype=torch.uint8),
        "valid": torch.ones(1, 1, dtype=torch.bool),
    }
    index = torch.tensor([0])
    import math
    import unittest.mock

    with unittest.mock.patch.object(to, "_camera_batch", lambda c, i: None):
        plain = float(to._loss(Constant(), cache, index, pos_weight=1.0))
        weighted = float(to._loss(Constant(), cache, index, pos_weight=1.0, ped_weight=5.0))
    # logits 0: every cell costs log 2; the pedestrian's cell counts 5 times
    assert plain == pytest.approx(math.log(2.0))
    assert weighted == pytest.approx(math.log(2.0) * (3 + 5) / 4)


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
    precision="fp32",
)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("occdata")  # route seeds 0 and 1
    argv = [
        "--episodes",
        "2",
        "--max-steps",
        str(STEPS_PER_EPISODE),
        "--noise-std",
        "0",
        "--out",
        str(root),
        "--quiet",
    ]
    assert collect.main(argv) == 0
    return root


@pytest.fixture
def _one_thread():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def _all_frames(root: Path, stride: int) -> list[tuple[str, int]]:
    names = [e["name"] for e in read_manifest(root)["episodes"]]
    return to._frame_plan(str(root), names, stride, 10**9)


@pytest.mark.usefixtures("_one_thread")
def test_build_cache_holds_the_planned_frames_cameras_and_labels(dataset: Path) -> None:
    from services.perception.occupancy import OccupancyNetConfig

    spec = OccupancyNetConfig().spec
    plan = _all_frames(dataset, 7)  # frames 0, 7, 14, 21, 28 of both episodes
    assert len(plan) == 10
    cache = to.build_cache(str(dataset), plan, spec)
    assert cache["images"].shape == (10, 3, 144, 256) and cache["images"].dtype == torch.uint8
    assert cache["labels"].shape == (10, *spec.shape) and cache["labels"].dtype == torch.uint8
    assert cache["valid"].shape == (10, 5) and cache["valid"].dtype == torch.bool
    cameras = {e["name"]: e["camera"] for e in read_manifest(dataset)["episodes"]}
    for i, (name, t) in enumerate(plan):
        ep = load_episode(dataset, name)
        np.testing.assert_array_equal(cache["images"][i].permute(1, 2, 0).numpy(), ep["images"][t])
        assert cache["cameras"][i] == cameras[name]
        labels, valid = to.frame_labels(ep["actors"], ep["ego_states"], t, spec, 0.05)
        peds, _ = to.frame_labels(ep["actors"], ep["ego_states"], t, spec, 0.05, kind=to.PEDESTRIAN_KIND)
        # 0 free, 1 a vehicle's cell, 2 a pedestrian's
        np.testing.assert_array_equal(cache["labels"][i].numpy(), (labels + peds).astype(np.uint8))
        assert np.all(peds <= labels)
        np.testing.assert_array_equal(cache["valid"][i].numpy(), valid)
    assert cache["labels"][:, 0].sum() > 0  # there is something to learn


@pytest.mark.usefixtures("_one_thread")
def test_the_network_learns_occupancy_on_a_few_rendered_frames(dataset: Path) -> None:
    """30 AdamW steps on 30 frames of two short episodes: the training loss falls and occupied
    cells of the present score above free ones (about 10 s on one core)."""
    from services.perception.occupancy import OccupancyNet, OccupancyNetConfig

    torch.manual_seed(0)
    net = OccupancyNet(OccupancyNetConfig())
    spec = net.config.spec
    plan = _all_frames(dataset, 2)
    cache = to.build_cache(str(dataset), plan, spec)
    every = torch.arange(len(plan))
    occupied = cache["labels"][:, 0].bool()
    assert len(plan) == 30 and occupied.any()

    def measure() -> tuple[float, float]:
        """(masked loss over every frame, mean logit on occupied minus free cells at t = 0)."""
        net.eval()
        with torch.no_grad():
            loss = to._loss(net, cache, every, 4.0).item()
            logits = net(cache["images"], to._camera_batch(cache, every))[:, 0]
        net.train()
        return loss, (logits[occupied].mean() - logits[~occupied].mean()).item()

    loss_before, gap_before = measure()
    opt = torch.optim.AdamW(net.parameters(), lr=3e-3, weight_decay=1e-4)
    rng = np.random.default_rng(0)
    losses = []
    net.train()
    for _ in range(30):
        loss = to._loss(net, cache, torch.from_numpy(rng.integers(0, len(plan), 6)), 4.0)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert np.isfinite(losses).all()
    assert np.mean(losses[-5:]) < 0.5 * np.mean(losses[:5]), losses
    loss_after, gap_after = measure()
    assert loss_after < 0.5 * loss_before, (loss_before, loss_after)
    assert gap_after > gap_before + 0.5 and gap_after > 0.5, (gap_before, gap_after)


@pytest.mark.usefixtures("_one_thread")
def test_tiny_training_writes_a_loadable_network_and_metrics_and_resumes(
    dataset: Path, tmp_path: Path, monkeypatch, capsys
) -> None:
    from services.perception.occupancy import OccupancyNet, OccupancyNetConfig

    out = tmp_path / "occ.safetensors"
    argv = ["--data", str(dataset), "--out", str(out), "--steps", "4"]
    argv += ["--batch-size", "4", "--stride", "3", "--max-frames", "6", "--eval-stride", "10"]
    argv += ["--checkpoint-every", "2", "--threads", "1", "--warmup-steps", "1"]
    assert to.main(argv) == 0

    net = OccupancyNet.load(out)
    assert net.config == OccupancyNetConfig() and net.config.spec.shape == (5, 80, 80)
    _assert_serves_beside_a_perception_model(net, dataset)
    metrics = _assert_tiny_metrics_and_args(tmp_path, net)
    _assert_training_frames_and_held_out_metrics(net, dataset, metrics)
    _assert_resumes_for_two_more_steps(argv, out, net, monkeypatch, capsys)


def _assert_serves_beside_a_perception_model(net: Any, dataset: Path) -> None:
    """The network serves beside a perception model of the data set's image size, on its frames and camera."""
    from services.perception.inference import PerceptionRuntime
    from services.perception.model import PerceptionConfig, PerceptionNet

    torch.manual_seed(0)
    runtime = PerceptionRuntime(
        PerceptionNet(PerceptionConfig(**TINY_PERCEPTION), load_pretrained=False),
        precision="fp32",
        compile=False,
    )
    runtime.attach_occupancy(net)
    entry = read_manifest(dataset)["episodes"][0]
    frame = load_episode(dataset, entry["name"])["images"][5]
    waypoints = np.column_stack([np.arange(20) * 2.0, np.zeros(20)])
    _, probs = runtime.embed_one_with_occupancy(frame, entry["camera"], waypoints, 5.0, 8.0)
    assert probs.shape == (5, 80, 80) and np.isfinite(probs).all()


def _assert_tiny_metrics_and_args(tmp_path: Path, net: Any) -> dict[str, Any]:
    """The metrics and args JSON of the 4-step run beside ``occ.safetensors``; returns the metrics."""
    metrics = json.loads((tmp_path / "occ.metrics.json").read_text())
    assert metrics["model_version"] == net.model_version and "perception_model_version" not in metrics
    assert metrics["steps"] == 4 and metrics["train_frames"] == 6
    assert metrics["train_episodes"] == 1 and metrics["held_out_episodes"] == 1
    assert metrics["frames"] == 3  # held-out frames 0, 10, 20 of a 30-step episode
    assert metrics["train_metrics"]["frames"] == 6
    for key in ("iou", "recall", "precision"):
        assert len(metrics[key]) == 5 and all(0.0 <= v <= 1.0 for v in metrics[key]), key
    assert set(metrics["recall_by_range_t0"]) == {"0-10 m", "10-20 m", "20-40 m"}
    assert all(0.0 <= v <= 1.0 for v in metrics["recall_by_range_t0"].values())
    assert np.isfinite(metrics["loss_first_50"]) and np.isfinite(metrics["loss_last_50"])
    args = json.loads((tmp_path / "occ.args.json").read_text())
    assert args["steps"] == 4 and "perception" not in args
    return metrics


def _assert_training_frames_and_held_out_metrics(net: Any, dataset: Path, metrics: dict[str, Any]) -> None:
    """The training frames are the planned ones, with frame_labels; the written metrics are those of
    :func:`to.evaluate` on the held-out frames."""
    # the 1.5 s and 2 s channels of a 1.5 s episode lie past its end for every frame
    train_names, held_out = split_episodes(read_manifest(dataset))
    plan = to._frame_plan(str(dataset), train_names, 3, 6)
    assert len(plan) == 6
    cache = to.build_cache(str(dataset), plan, net.config.spec)
    assert not cache["valid"][:, 3:].any() and cache["valid"][:, 0].all()
    # evaluate: the held-out metrics are those of the written file; ``limit`` takes the first frames;
    # the network's mode is kept
    eval_cache = to.build_cache(
        str(dataset), to._frame_plan(str(dataset), held_out, 10, 10**9), net.config.spec
    )
    again = to.evaluate(net, eval_cache, net.config.spec)
    for key in ("frames", "iou", "recall", "precision", "recall_by_range_t0"):
        assert again[key] == metrics[key], key
    net.train()
    assert to.evaluate(net, cache, net.config.spec, limit=2)["frames"] == 2 and net.training


def _assert_resumes_for_two_more_steps(argv: list[str], out: Path, net: Any, monkeypatch, capsys) -> None:
    """The 4-step training state resumes to 6 steps: two more optimiser steps from the saved state."""
    from services.perception.occupancy import OccupancyNet

    state = torch.load(out.parent / "occ.train.pt", weights_only=True)
    assert state["step"] == 4 and len(state["losses"]) == 4 and set(state["net"]) == set(net.state_dict())
    first_losses = list(state["losses"])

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
    assert "resumed from" in printed and "at step 4" in printed
    assert len(calls) == 2
    state = torch.load(out.parent / "occ.train.pt", weights_only=True)
    assert state["step"] == 6 and len(state["losses"]) == 6 and state["losses"][:4] == first_losses
    metrics = json.loads((out.parent / "occ.metrics.json").read_text())
    assert metrics["steps"] == 6 and OccupancyNet.load(out).model_version == metrics["model_version"]
    assert metrics["model_version"] != net.model_version


def test_rejects_a_data_set_without_actors(tmp_path: Path, capsys) -> None:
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
            ["--data", str(root), "--out", str(tmp_path / "o.safetensors"), "--steps", "1", "--threads", "1"]
        )
    finally:
        torch.set_num_threads(previous)
    assert rc == 2 and "no 'actors' array" in capsys.readouterr().out


def test_the_perception_argument_is_gone() -> None:
    with pytest.raises(SystemExit):
        to.parse_args(["--perception", "models/perception.safetensors"])


def test_network_options_make_the_config_and_bad_ones_are_refused(capsys) -> None:
    from services.perception.occupancy import OccupancyNetConfig

    args = to.parse_args(["--input-pool", "1", "--conv-channels", "8,8,16,16", "--head-hidden", "8"])
    cfg = to.net_config(args)
    assert cfg.input_pool == 1 and cfg.channels == (8, 8, 16, 16) and cfg.head.hidden == 8
    assert to.net_config(to.parse_args([])) == OccupancyNetConfig()  # the defaults: the first network's
    for bad in (["--conv-strides", "2,2,x,1"], ["--conv-strides", "2,2,1"], ["--input-pool", "0"]):
        with pytest.raises(SystemExit):
            to.parse_args(bad)
        assert "network options" in capsys.readouterr().err


def test_evaluate_only_scores_a_checkpoint_on_the_held_out_split(
    dataset: Path, tmp_path: Path, capsys
) -> None:
    out = tmp_path / "occ.safetensors"
    argv = ["--data", str(dataset), "--out", str(out), "--steps", "2", "--batch-size", "2"]
    argv += [
        "--stride",
        "5",
        "--max-frames",
        "4",
        "--eval-stride",
        "10",
        "--threads",
        "1",
        "--warmup-steps",
        "1",
    ]
    assert to.main(argv) == 0
    trained = json.loads((tmp_path / "occ.metrics.json").read_text())
    capsys.readouterr()
    other = tmp_path / "eval" / "scored.safetensors"
    assert (
        to.main(["--data", str(dataset), "--eval-stride", "10", "--evaluate", str(out), "--out", str(other)])
        == 0
    )
    scored = json.loads((tmp_path / "eval" / "scored.metrics.json").read_text())
    assert json.loads(capsys.readouterr().out) == scored
    assert scored["model_version"] == trained["model_version"] and scored["checkpoint"] == str(out)
    for key in ("frames", "iou", "recall", "precision", "pedestrian_recall_by_range_t0"):
        assert scored[key] == trained[key], key
    assert to.main(["--data", str(dataset), "--evaluate", str(tmp_path / "missing.safetensors")]) == 2
