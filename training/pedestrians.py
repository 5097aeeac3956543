"""``dgp train pedestrians``: the image pedestrian detector (:class:`~services.perception.pedestrians.PedestrianNet`).

Data: ``dgp collect`` episodes with the ``actors`` array, on flat towns (the labels place each
pedestrian's foot point on the ground plane ``z = 0`` of the vehicle frame, as the detector's
placement does). For a frame ``t`` every pedestrian of ``actors[t]`` whose foot point projects
into the image (:func:`~services.perception.pedestrians.project_ground_points`) at an optical
depth of 1-40 m is a positive: a Gaussian bump on the stride-4 heat map at its cell (sigma
growing with its height in pixels) and its sub-cell offset. A pedestrian whose image box lies
mostly behind a nearer vehicle's (from the vehicles' boxes in ``actors``) is masked out of the
loss instead: the camera cannot see it. Buildings are not checked (no geometry in the data).

Training: CenterNet's penalty-reduced focal loss on the heat map plus an L1 loss on the offsets
at the positives, AdamW with warm-up and cosine decay, on random minibatches of every
``--stride``-th frame of the training episodes (at most ``--max-frames`` in memory, uint8);
a resumable state every ``--checkpoint-every`` steps (``--resume``).

Evaluation on held-out episodes (every ``--eval-stride``-th frame): detections are decoded at
several score thresholds, placed on the ground and matched to the visible pedestrians within
``max(1 m, 10 %`` of the range), giving precision and recall by range (0-10, 10-20, 20-40 m);
the threshold with the best F1 is written into the checkpoint's config (its
``score_threshold``), and the metrics to ``<out stem>.metrics.json``.

Example::

    dgp collect --town town01_busy --episodes 30 --out data/peds
    dgp train pedestrians --data data/peds --out models/pedestrians.safetensors
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from training.artefacts import write_json

__all__ = ["Args", "frame_targets", "evaluate", "main", "train"]

PEDESTRIAN_KIND = 2
VEHICLE_KIND = 1
PED_HEIGHT_M = 1.75
"""Height used for a pedestrian's image box in the labels [m] (the simulator's are 1.6-1.85 m)."""
RANGES_M = ((0.0, 10.0), (10.0, 20.0), (20.0, 40.0))
THRESHOLDS = (0.2, 0.3, 0.4, 0.5, 0.6)
TARGETS = ("pedestrians", "vehicles")
VEHICLE_HEIGHT_M = 1.5
"""Height used for a vehicle's image box in the labels [m]."""


@dataclass
class Args:
    """Arguments of ``dgp train pedestrians`` (saved as ``<out stem>.args.json``; each is a
    ``--flag`` of the same name, ``_`` -> ``-``)."""

    data: str = "data/peds"
    """data set folder written by ``dgp collect`` (episodes with ``actors``, flat towns)"""
    out: str = "models/pedestrians.safetensors"
    """checkpoint to write (float16 safetensors); args and metrics JSON go beside it"""
    steps: int = 2000
    """optimiser steps"""
    batch_size: int = 16
    """frames per minibatch"""
    lr: float = 2e-3
    """peak AdamW learning rate"""
    weight_decay: float = 1e-4
    """AdamW weight decay"""
    warmup_steps: int = 50
    """linear warm-up steps"""
    stride: int = 3
    """use every stride-th frame of the training episodes"""
    max_frames: int = 16000
    """at most this many training frames held in memory"""
    empty_fraction: float = 0.3
    """share of the minibatch drawn from frames without a visible pedestrian"""
    eval_stride: int = 10
    """evaluate every eval-stride-th frame of the held-out episodes"""
    held_out_every: int = 8
    """every held-out-every-th episode (by name) is held out"""
    checkpoint_every: int = 250
    """write a resumable checkpoint every this many steps"""
    threads: int = 1
    """torch threads"""
    seed: int = 0
    """random seed"""
    target: str = "pedestrians"
    """what the detector finds: pedestrians (foot points) or vehicles (nearest footprint points; ``dgp train vehicles``)"""
    resume: bool = False
    """continue from <out stem>.train.pt"""


def parse_args(argv: Sequence[str] | None = None, prog: str = "dgp train pedestrians") -> Args:
    from training.cli import dataclass_parser

    p = dataclass_parser(Args, prog, __doc__.split("\n\n")[0])
    args = Args(**vars(p.parse_args(argv)))
    if args.steps < 1 or args.batch_size < 1 or args.stride < 1 or args.held_out_every < 2:
        p.error("--steps, --batch-size, --stride must be >= 1 and --held-out-every >= 2")
    if args.target not in TARGETS:
        p.error(f"--target must be one of {', '.join(TARGETS)}, got {args.target!r}")
    return args


def _to_vehicle(xy: np.ndarray, ego: np.ndarray) -> np.ndarray:
    """World ``(n, 2)`` -> the vehicle frame of ``ego = [x, y, speed, yaw]``."""
    c, s = math.cos(ego[3]), math.sin(ego[3])
    d = xy - ego[None, :2]
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=-1)


def _vehicle_boxes_px(actors: np.ndarray, ego: np.ndarray, camera: Any) -> list[tuple[float, np.ndarray]]:
    """``(depth_m, [u0, v0, u1, v1])`` image boxes of the vehicles in front of the camera."""
    boxes = [_vehicle_box_px(row, ego, camera) for row in actors[actors[:, 6] == VEHICLE_KIND]]
    return [b for b in boxes if b is not None]


def _vehicle_box_px(row: np.ndarray, ego: np.ndarray, camera: Any) -> tuple[float, np.ndarray] | None:
    """``(depth_m, [u0, v0, u1, v1])`` of one vehicle's image box (None if not all in front of the camera)."""
    from services.perception.pedestrians import project_ground_points

    c, s = math.cos(row[2]), math.sin(row[2])
    hl, hw = row[3] / 2, row[4] / 2
    corners = np.array(
        [[c * a - s * b + row[0], s * a + c * b + row[1]] for a in (-hl, hl) for b in (-hw, hw)]
    )
    local = _to_vehicle(corners, ego)
    pts = np.concatenate([np.c_[local, np.zeros(4)], np.c_[local, np.full(4, VEHICLE_HEIGHT_M)]])
    uv, depth = project_ground_points(pts, camera)
    if (depth <= 0.5).any():
        return None
    return float(depth.min()), np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])


def frame_targets(
    actors: np.ndarray,
    ego: np.ndarray,
    camera: Any,
    out_hw: tuple[int, int],
    stride: int = 4,
    target: str = "pedestrians",
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[tuple[float, float, float]]]:
    """Training targets of one frame (module docstring): heat ``(h, w)`` float32 in [0, 1],
    offsets ``(2, h, w)`` float32 (at the positive cells), loss mask ``(h, w)`` float32, and the
    visible objects as ``(x_m, y_m, range_m)`` in the vehicle frame (for evaluation): the
    pedestrians' foot points, or with ``target="vehicles"`` the vehicles' nearest footprint
    points (:func:`vehicle_targets`)."""
    if target == "vehicles":
        return vehicle_targets(actors, ego, camera, out_hw, stride)
    from services.perception.pedestrians import project_ground_points

    h, w = out_hw
    heat = np.zeros((h, w), np.float32)
    offset = np.zeros((2, h, w), np.float32)
    mask = np.ones((h, w), np.float32)
    visible: list[tuple[float, float, float]] = []
    peds = actors[actors[:, 6] == PEDESTRIAN_KIND]
    if len(peds) == 0:
        return heat, offset, mask, visible
    local = _to_vehicle(peds[:, :2].astype(float), ego)
    foot, depth = project_ground_points(np.c_[local, np.zeros(len(local))], camera)
    head, _ = project_ground_points(np.c_[local, np.full(len(local), PED_HEIGHT_M)], camera)
    width_px, height_px = w * stride, h * stride
    cars = None
    for k in range(len(peds)):
        u, v = foot[k]
        if not (np.isfinite(u) and 1.0 <= depth[k] <= 40.0 and 0 <= u < width_px and 0 <= v < height_px):
            continue
        j, i = int(u // stride), int(v // stride)
        box = np.array([u - 0.2 * (v - head[k, 1]), head[k, 1], u + 0.2 * (v - head[k, 1]), v])
        if cars is None:
            cars = _vehicle_boxes_px(actors, ego, camera)
        if any(d < depth[k] and _covered(box, b) > 0.6 for d, b in cars):
            mask[max(i - 1, 0) : i + 2, max(j - 1, 0) : j + 2] = 0.0
            continue
        heat = _add_positive(
            heat, offset, u, v, stride, float(np.clip((v - head[k, 1]) / (6.0 * stride), 0.7, 2.0))
        )
        visible.append((float(local[k, 0]), float(local[k, 1]), float(np.hypot(*local[k]))))
    return heat, offset, mask, visible


def vehicle_targets(
    actors: np.ndarray, ego: np.ndarray, camera: Any, out_hw: tuple[int, int], stride: int = 4
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[tuple[float, float, float]]]:
    """:func:`frame_targets` for vehicles: the positive of a vehicle is the point of its
    footprint nearest the camera (:func:`services.perception.vehicles.nearest_footprint_points`)
    on the ground, if it projects into the image at 1-40 m of optical depth; one whose image box
    lies mostly (> 60 %) inside a nearer vehicle's is masked out instead."""
    from services.core.camera import mount_pose
    from services.perception.pedestrians import project_ground_points
    from services.perception.vehicles import nearest_footprint_points

    h, w = out_hw
    heat = np.zeros((h, w), np.float32)
    offset = np.zeros((2, h, w), np.float32)
    mask = np.ones((h, w), np.float32)
    visible: list[tuple[float, float, float]] = []
    cars = actors[actors[:, 6] == VEHICLE_KIND]
    if len(cars) == 0:
        return heat, offset, mask, visible
    boxes = np.c_[_to_vehicle(cars[:, :2].astype(float), ego), cars[:, 2] - ego[3], cars[:, 3], cars[:, 4]]
    near = nearest_footprint_points(boxes, mount_pose(camera)[1][:2])
    foot, depth = project_ground_points(np.c_[near, np.zeros(len(near))], camera)
    image_boxes = [_vehicle_box_px(row, ego, camera) for row in cars]
    width_px, height_px = w * stride, h * stride
    for k in range(len(cars)):
        u, v = foot[k]
        if not (np.isfinite(u) and 1.0 <= depth[k] <= 40.0 and 0 <= u < width_px and 0 <= v < height_px):
            continue
        j, i = int(u // stride), int(v // stride)
        own = image_boxes[k]
        if own is None:
            continue
        if any(
            other is not None and n != k and other[0] < own[0] and _covered(own[1], other[1]) > 0.6
            for n, other in enumerate(image_boxes)
        ):
            mask[max(i - 1, 0) : i + 2, max(j - 1, 0) : j + 2] = 0.0
            continue
        box_h = own[1][3] - own[1][1]
        heat = _add_positive(heat, offset, u, v, stride, float(np.clip(box_h / (6.0 * stride), 0.7, 3.0)))
        visible.append((float(near[k, 0]), float(near[k, 1]), float(np.hypot(*near[k]))))
    return heat, offset, mask, visible


def _add_positive(
    heat: np.ndarray, offset: np.ndarray, u: float, v: float, stride: int, sigma: float
) -> np.ndarray:
    """``heat`` with a Gaussian bump (``sigma`` cells) peaking at 1 on the cell of pixel ``(u, v)``;
    that cell's sub-cell offset written into ``offset (2, h, w)`` in place."""
    h, w = heat.shape
    j, i = int(u // stride), int(v // stride)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    heat = np.maximum(heat, np.exp(-((xx - j) ** 2 + (yy - i) ** 2) / (2 * sigma * sigma)))
    heat[i, j] = 1.0
    offset[0, i, j] = u / stride - (j + 0.5)
    offset[1, i, j] = v / stride - (i + 0.5)
    return heat


def _covered(box: np.ndarray, by: np.ndarray) -> float:
    """Share of ``box``'s area ``[u0, v0, u1, v1]`` inside ``by``."""
    iw = max(0.0, min(box[2], by[2]) - max(box[0], by[0]))
    ih = max(0.0, min(box[3], by[3]) - max(box[1], by[1]))
    area = max((box[2] - box[0]) * (box[3] - box[1]), 1e-6)
    return iw * ih / area


def split(root: str, held_out_every: int) -> tuple[list[str], list[str]]:
    """``(training, held-out)`` episode names: every ``held_out_every``-th name (sorted) is held out."""
    from clients.harness.dataset import read_manifest

    names = sorted(e["name"] for e in read_manifest(root)["episodes"])
    held = names[held_out_every - 1 :: held_out_every]
    return [n for n in names if n not in held], held


def build_cache(
    root: str,
    names: list[str],
    stride: int,
    max_frames: int,
    out_hw: tuple[int, int],
    target: str = "pedestrians",
) -> dict:
    """Images ``(N, 3, H, W)`` uint8, heat, offsets, masks and the visible ``target`` objects of
    every ``stride``-th frame of ``names`` (thinned evenly to ``max_frames``)."""
    import torch
    from tqdm import tqdm

    from clients.harness.dataset import load_episode, read_manifest

    manifest = {e["name"]: e for e in read_manifest(root)["episodes"]}
    plan = [(n, t) for n in names for t in range(0, int(manifest[n]["steps"]), stride)]
    if len(plan) > max_frames:
        keep = np.linspace(0, len(plan) - 1, max_frames).round().astype(int)
        plan = [plan[i] for i in keep]
    by_episode: dict[str, list[int]] = {}
    for name, t in plan:
        by_episode.setdefault(name, []).append(t)
    images, heats, offsets, masks, visible = [], [], [], [], []
    for name, ts in tqdm(by_episode.items(), unit="episode", desc="frames", dynamic_ncols=True):
        ep = load_episode(root, name)
        if "actors" not in ep:
            raise ValueError(f"episode {name} has no 'actors' array: recollect it with this `dgp collect`")
        camera = SimpleNamespace(**manifest[name]["camera"])
        images.append(torch.from_numpy(ep["images"][ts]).permute(0, 3, 1, 2).contiguous())
        for t in ts:
            heat, off, mask, vis = frame_targets(
                ep["actors"][t], ep["ego_states"][t], camera, out_hw, target=target
            )
            heats.append(heat)
            offsets.append(off)
            masks.append(mask)
            visible.append(vis)
    return {
        "images": torch.cat(images),
        "heat": torch.from_numpy(np.stack(heats)),
        "offset": torch.from_numpy(np.stack(offsets)),
        "mask": torch.from_numpy(np.stack(masks)),
        "visible": visible,
        "camera": SimpleNamespace(**next(iter(manifest.values()))["camera"]),
    }


def loss_fn(out: Any, heat: Any, offset: Any, mask: Any) -> Any:
    """CenterNet focal loss (alpha 2, beta 4) on the heat logits + L1 offsets at the peaks."""
    import torch
    import torch.nn.functional as F

    logit = out[:, 0]
    p = torch.sigmoid(logit).clamp(1e-4, 1 - 1e-4)
    pos = (heat >= 1.0).float() * mask
    neg = (1.0 - (heat >= 1.0).float()) * mask
    pos_loss = -(F.logsigmoid(logit) * (1 - p) ** 2 * pos).sum()
    neg_loss = -(F.logsigmoid(-logit) * p**2 * (1 - heat) ** 4 * neg).sum()
    n = pos.sum().clamp_min(1.0)
    off = (torch.abs(out[:, 1:] - offset) * pos[:, None]).sum() / n
    return (pos_loss + neg_loss) / n + off


def evaluate(net: Any, cache: dict, thresholds: Sequence[float] = THRESHOLDS) -> dict[str, Any]:
    """Precision / recall (overall and by range) of the placed detections per threshold, and the
    threshold with the best F1 (module docstring)."""
    import torch

    from services.perception.pedestrians import decode_detections, foot_points_to_vehicle

    net.eval()
    camera = cache["camera"]
    stats = {t: {"tp": 0, "fp": 0, "fn": 0, "tp_r": [0] * 3, "n_r": [0] * 3} for t in thresholds}
    with torch.inference_mode():
        for start in range(0, len(cache["images"]), 32):
            out = net(cache["images"][start : start + 32])
            dets_lo = decode_detections(out, min(thresholds))
            for b, dets in enumerate(dets_lo):
                truth = cache["visible"][start + b]
                xy, ok = foot_points_to_vehicle(dets[:, :2], camera)
                for t in thresholds:
                    keep = ok & (dets[:, 2] >= t)
                    _match(stats[t], xy[keep], truth)
    result: dict[str, Any] = {}
    best, best_f1 = thresholds[0], -1.0
    for t, s in stats.items():
        precision = s["tp"] / max(s["tp"] + s["fp"], 1)
        recall = s["tp"] / max(s["tp"] + s["fn"], 1)
        f1 = 2 * precision * recall / max(precision + recall, 1e-9)
        result[f"{t:.2f}"] = {
            "precision": round(precision, 4),
            "recall": round(recall, 4),
            "f1": round(f1, 4),
            "recall_by_range": [round(a / max(n, 1), 4) for a, n in zip(s["tp_r"], s["n_r"], strict=True)],
            "pedestrians_by_range": s["n_r"],
        }
        if f1 > best_f1:
            best, best_f1 = t, f1
    return {"by_threshold": result, "best_threshold": best, "frames": len(cache["images"])}


def _match(s: dict, xy: np.ndarray, truth: list[tuple[float, float, float]]) -> None:
    """Greedy matching of placed detections to visible pedestrians (gate ``max(1, 0.1 range)`` m)."""
    used = np.zeros(len(xy), dtype=bool)
    for x, y, r in sorted(truth, key=lambda v: v[2]):
        band = next((k for k, (lo, hi) in enumerate(RANGES_M) if lo <= r < hi), 2)
        s["n_r"][band] += 1
        if len(xy):
            dist = np.hypot(xy[:, 0] - x, xy[:, 1] - y)
            dist[used] = np.inf
            k = int(np.argmin(dist))
            if dist[k] <= max(1.0, 0.1 * r):
                used[k] = True
                s["tp"] += 1
                s["tp_r"][band] += 1
                continue
        s["fn"] += 1
    s["fp"] += int((~used).sum())


def _save_state(state_path: Path, net: Any, opt: Any, sched: Any, step: int, losses: list[float]) -> None:
    """The resumable state after ``step`` steps (:func:`training.artefacts.save_torch_state`)."""
    from training.artefacts import save_torch_state

    state = {
        "net": net.state_dict(),
        "opt": opt.state_dict(),
        "sched": sched.state_dict(),
        "step": step,
        "losses": losses,
    }
    save_torch_state(state_path, state)


def _resume(state_path: Path, net: Any, opt: Any, sched: Any) -> tuple[int, list[float]]:
    """Load the state written by :func:`_save_state` into ``net``, ``opt`` and ``sched``; returns
    ``(step, losses)``."""
    import torch

    state = torch.load(state_path, weights_only=True)
    net.load_state_dict(state["net"])
    opt.load_state_dict(state["opt"])
    sched.load_state_dict(state["sched"])
    print(f"resumed from {state_path} at step {int(state['step'])}")
    return int(state["step"]), list(state["losses"])


def _finish(
    args: Args, net: Any, eval_cache: dict[str, Any], facts: dict[str, Any], losses: list[float]
) -> dict[str, Any]:
    """Pick the score threshold on the held-out frames, save ``net`` to ``args.out``, score the
    written file, and write ``<stem>.metrics.json`` and ``<stem>.args.json``."""
    out = Path(args.out)
    stem = out.with_suffix("")
    metrics = evaluate(net, eval_cache)
    net.config = dataclasses.replace(net.config, score_threshold=float(metrics["best_threshold"]))
    net._model_version = None
    version = net.save(out)
    loaded = type(net).load(out)
    metrics = evaluate(loaded, eval_cache) | {
        "model_version": version,
        "score_threshold": loaded.config.score_threshold,
        "steps": args.steps,
        **facts,
        "loss_first_50": round(float(np.mean(losses[:50])), 5),
        "loss_last_50": round(float(np.mean(losses[-50:])), 5),
    }
    write_json(Path(f"{stem}.metrics.json"), metrics, sort_keys=False)
    write_json(Path(f"{stem}.args.json"), asdict(args), sort_keys=False)
    return metrics


def train(args: Args) -> dict[str, Any]:
    """Fit the network; write the checkpoint (with the best threshold), args and metrics.

    Each step draws ``batch_size`` frames, ``empty_fraction`` of them without a visible target,
    and minimises :func:`loss_fn`; the state is saved every ``checkpoint_every`` steps and
    ``--resume`` goes on from it."""
    import torch
    from tqdm import tqdm

    from services.perception.pedestrians import PedestrianNet, PedestrianNetConfig
    from services.perception.vehicles import VehicleNet
    from training.schedule import warmup_cosine_lr

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    state_path = Path(f"{out.with_suffix('')}.train.pt")
    net = (VehicleNet if args.target == "vehicles" else PedestrianNet)(PedestrianNetConfig())
    out_hw = (
        net.config.image_height_px // PedestrianNet.stride,
        net.config.image_width_px // PedestrianNet.stride,
    )
    train_names, held_out = split(args.data, args.held_out_every)
    t0 = time.perf_counter()
    cache = build_cache(args.data, train_names, args.stride, args.max_frames, out_hw, args.target)
    eval_cache = build_cache(args.data, held_out, args.eval_stride, 10**9, out_hw, args.target)
    load_s = time.perf_counter() - t0
    with_ped = np.flatnonzero(cache["heat"].flatten(1).max(1).values.numpy() >= 1.0)
    without = np.setdiff1d(np.arange(len(cache["heat"])), with_ped)
    if len(with_ped) == 0:
        raise ValueError(f"no visible {args.target} in the training frames of {args.data}")
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda k: warmup_cosine_lr(1.0, k, args.steps, args.warmup_steps)
    )
    start, losses = 0, []
    if args.resume and state_path.exists():
        start, losses = _resume(state_path, net, opt, sched)
        rng = np.random.default_rng([args.seed, start])
    net.train()
    n_empty = int(round(args.batch_size * args.empty_fraction)) if len(without) else 0
    t1 = time.perf_counter()
    bar = tqdm(range(start, args.steps), initial=start, total=args.steps, unit="step", dynamic_ncols=True)
    for step in bar:
        index = np.concatenate(
            [rng.choice(with_ped, args.batch_size - n_empty), rng.choice(without, n_empty) if n_empty else []]
        ).astype(np.int64)
        idx = torch.from_numpy(index)
        loss = loss_fn(
            net(cache["images"][idx]), cache["heat"][idx], cache["offset"][idx], cache["mask"][idx]
        )
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
        bar.set_postfix(loss=f"{np.mean(losses[-50:]):.4f}")
        if (step + 1) % args.checkpoint_every == 0 or step + 1 == args.steps:
            _save_state(state_path, net, opt, sched, step + 1, losses)
    facts = {
        "train_frames": len(cache["images"]),
        "train_frames_with_pedestrians": len(with_ped),
        "train_episodes": len(train_names),
        "held_out_episodes": held_out,
        "cache_seconds": round(load_s, 1),
        "train_seconds_this_run": round(time.perf_counter() - t1, 1),
    }
    return _finish(args, net, eval_cache, facts, losses)


def main(argv: Sequence[str] | None = None, prog: str = "dgp train pedestrians") -> int:
    args = parse_args(argv, prog)
    try:
        metrics = train(args)
    except (OSError, ValueError) as exc:
        print(f"{prog}: {exc}")
        return 2
    best = metrics["by_threshold"][f"{metrics['best_threshold']:.2f}"]
    print(
        json.dumps(
            {"model_version": metrics["model_version"], "threshold": metrics["best_threshold"], **best},
            indent=1,
        )
    )
    return 0 if math.isfinite(metrics["loss_last_50"]) else 1


if __name__ == "__main__":
    raise SystemExit(main())
