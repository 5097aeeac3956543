"""``dgp train perception-int8``: calibration frames for perception's int8 path, and its accuracy.

Picks ``--frames`` frames evenly over the **training** episodes of the data set (the same
episode split as ``dgp train perception``: ``--holdout-fraction``, ``--seed``) and writes them
to ``--out`` (``models/perception.calibration.npz``). From these frames and the checkpoint the
perception service builds its statically quantised ONNX Runtime models at start-up
(:mod:`services.perception.int8`). Then it builds them here (in a temporary cache) and measures
them against the float32 model on ``--eval-frames`` frames of the held-out episodes (or the
episodes named by ``--eval-episodes``):

* the cosine similarity of the int8 embedding to the fp32 one (mean, min, 5th percentile);
* the relative L2 error of the embedding, and of the front end's features.

The figures go to ``<out stem>.int8.metrics.json`` beside the frames. Example::

    dgp train perception-int8 --data data/town01 --checkpoint models/perception.safetensors
"""

from __future__ import annotations

import json
import tempfile
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from training.artefacts import write_json

__all__ = ["Args", "calibration_frames", "main", "measure"]


@dataclass
class Args:
    """Arguments of ``dgp train perception-int8`` (each a ``--flag``, ``_`` -> ``-``)."""

    data: str = "data/town01"
    """data set folder written by ``dgp collect``"""
    checkpoint: str = "models/perception.safetensors"
    """the perception checkpoint to quantise"""
    out: str = "models/perception.calibration.npz"
    """calibration frames to write; the metrics go to <stem>.int8.metrics.json beside it"""
    frames: int = 64
    """calibration frames, spread evenly over the training episodes"""
    eval_frames: int = 300
    """held-out frames the accuracy is measured on, spread evenly"""
    eval_episodes: str = ""
    """comma-separated episode names to measure on (default: the split's held-out episodes)"""
    holdout_fraction: float = 0.2
    """fraction of episodes held out (as in `dgp train perception`)"""
    seed: int = 0
    """seed of the episode split (as in `dgp train perception`)"""
    threads: int = 1
    """threads of torch and ONNX Runtime"""


def parse_args(argv: Sequence[str] | None = None) -> Args:
    """:class:`Args` from the command line."""
    from training.cli import dataclass_parser

    p = dataclass_parser(Args, "dgp train perception-int8", __doc__.split("\n\n")[0])
    args = Args(**vars(p.parse_args(argv)))
    if args.frames < 1 or args.eval_frames < 1:
        p.error("--frames and --eval-frames must be >= 1")
    return args


def _even(plan: list[tuple[str, int]], count: int) -> list[tuple[str, int]]:
    if len(plan) <= count:
        return plan
    keep = np.linspace(0, len(plan) - 1, count).round().astype(int)
    return [plan[i] for i in keep]


def calibration_frames(root: str, names: list[str], count: int) -> Any:
    """A :class:`~services.perception.int8.Calibration` of ``count`` frames spread evenly over
    the episodes ``names`` of the data set ``root`` (vehicle-frame waypoints, the episode's camera)."""
    from clients.harness.dataset import load_episode, read_manifest
    from services.perception.int8 import Calibration
    from services.perception.waypoints import waypoints_to_vehicle

    manifest = read_manifest(root)
    steps = {e["name"]: int(e["steps"]) for e in manifest["episodes"]}
    cameras = {e["name"]: e["camera"] for e in manifest["episodes"]}
    plan = _even([(n, t) for n in names for t in range(steps[n])], count)
    images, wps, speeds, targets = [], [], [], []
    camera = cameras[plan[0][0]]
    for name in sorted({n for n, _ in plan}):
        if cameras[name] != camera:
            raise ValueError(
                f"episode {name} has another camera than {plan[0][0]}: one camera per calibration"
            )
        ep = load_episode(root, name)
        ts = [t for n, t in plan if n == name]
        ego = ep["ego_states"][ts].astype(np.float64)
        images.append(ep["images"][ts])
        wps.append(
            waypoints_to_vehicle(ep["waypoints_xy_m"][ts].astype(np.float64), ego[:, :2], ego[:, 3])
            .float()
            .numpy()
        )
        speeds.append(ego[:, 2].astype(np.float32))
        targets.append(ep["target_speed_mps"][ts].astype(np.float32))
    return Calibration(
        images=np.concatenate(images),
        waypoints_vehicle=np.concatenate(wps).astype(np.float32),
        speed_mps=np.concatenate(speeds),
        target_speed_mps=np.concatenate(targets),
        camera={k: float(v) for k, v in camera.items()},
        source=f"{root}: {len(plan)} frames of {len(names)} training episodes",
    )


def measure(model: Any, stages: Any, frames: Any) -> dict[str, float]:
    """int8 ``stages`` against the float32 ``model`` on ``frames`` (a Calibration-like set)."""
    import torch

    from services.perception.oft import CameraBatch

    cos, rel, front_rel = [], [], []
    with torch.inference_mode():
        for sl in frames.batches(16):
            image = torch.from_numpy(frames.images[sl]).permute(0, 3, 1, 2).contiguous()
            n = image.shape[0]
            cams = CameraBatch.from_infos([frames.camera] * n)
            wp = torch.from_numpy(frames.waypoints_vehicle[sl]).float()
            speed = torch.from_numpy(frames.speed_mps[sl]).float()
            target = torch.from_numpy(frames.target_speed_mps[sl]).float()
            route = model.route_grid(wp)
            state = model.state_vector(wp, model.ego_vector(speed, target, n))
            f32 = model.front(image)
            f8 = stages.front(image)
            front_rel.extend(((f8 - f32).flatten(1).norm(dim=1) / f32.flatten(1).norm(dim=1)).tolist())
            m32 = model.head_mean(model.bev_features(f32, cams), route, state)
            m8 = stages.head(model.bev_features(f8, cams), route, state)
            cos.extend(torch.nn.functional.cosine_similarity(m8, m32, dim=1).tolist())
            rel.extend(((m8 - m32).norm(dim=1) / m32.norm(dim=1)).tolist())
    c = np.asarray(cos)
    return {
        "frames": len(c),
        "embedding_cosine_mean": float(c.mean()),
        "embedding_cosine_min": float(c.min()),
        "embedding_cosine_p05": float(np.percentile(c, 5)),
        "embedding_relative_l2_mean": float(np.mean(rel)),
        "front_relative_l2_mean": float(np.mean(front_rel)),
    }


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``dgp train perception-int8``."""
    args = parse_args(argv)
    import torch

    from clients.harness.dataset import read_manifest, split_episodes
    from services.perception.int8 import load_int8
    from services.perception.model import PerceptionNet

    torch.set_num_threads(args.threads)
    manifest = read_manifest(args.data)
    train_names, held_out = split_episodes(manifest, args.holdout_fraction, args.seed)
    eval_names = [n for n in args.eval_episodes.split(",") if n] or held_out
    overlap = set(eval_names) & set(train_names)
    if args.eval_episodes and overlap:
        train_names = [n for n in train_names if n not in overlap]  # never calibrate on what is measured
    t0 = time.perf_counter()
    calibration = calibration_frames(args.data, train_names, args.frames)
    digest = calibration.save(args.out)
    print(
        f"wrote {args.out} ({len(calibration.images)} frames of {len(train_names)} training episodes, {digest})"
    )
    model = PerceptionNet.load(args.checkpoint).eval()
    with tempfile.TemporaryDirectory() as cache:
        t1 = time.perf_counter()
        stages, _ = load_int8(model, model.model_version, args.out, cache_dir=cache, threads=args.threads)
        build_s = time.perf_counter() - t1
        evaluation = calibration_frames(args.data, eval_names, args.eval_frames)
        metrics = measure(model, stages, evaluation)
    report = {
        "checkpoint": args.checkpoint,
        "model_version": model.model_version,
        "calibration": args.out,
        "calibration_sha256_12": digest,
        "calibration_episodes": len(train_names),
        "eval_episodes": eval_names,
        "build_s": round(build_s, 1),
        "wall_s": round(time.perf_counter() - t0, 1),
        "args": asdict(args),
        **metrics,
    }
    path = Path(args.out).with_name(Path(args.out).name.split(".")[0] + ".int8.metrics.json")
    write_json(path, report, sort_keys=False)
    print(json.dumps(metrics, indent=2))
    print(f"wrote {path}")
    return 0
