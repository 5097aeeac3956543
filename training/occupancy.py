"""``dgp train occupancy``: the camera occupancy network (:class:`~services.perception.occupancy.OccupancyNet`).

Data: ``dgp collect`` episodes with the ``actors`` array (ground-truth boxes of the vehicles
and pedestrians near the ego, :meth:`clients.sim.env.SimEnv.actor_boxes`). For a frame ``t`` the
label of channel ``c`` rasterises the boxes of step ``t + times_s[c] / dt`` in the vehicle frame
of ``t`` (:func:`services.core.occupancy.rasterize_boxes`); channels past the episode's end are
masked out. The same episode split as perception (``split_episodes``, seed 0).

Training: every ``--stride``-th frame of the training episodes (at most ``--max-frames``, drawn
evenly over the episodes) is loaded once with its camera and labels into memory (uint8), then
the network is fitted on random minibatches by binary cross-entropy with ``pos_weight``
(occupied cells are a few percent of the grid; a pedestrian's cells count ``--ped-weight``
times more, since they are about 4 % of the occupied cells and the planner needs them most),
AdamW with warm-up and cosine decay
(:mod:`training.schedule`). Checkpoints every ``--checkpoint-every`` steps; ``--resume``
continues from ``<out stem>.train.pt``; ``--init`` starts from the weights of another network
(fine-tuning).

Evaluation on held-out episodes (every ``--eval-stride``-th frame): per channel IoU, precision and
recall of the cells at ``p >= 0.5``, and the recall by forward range (0-10, 10-20, 20-40 m), for
all cells and for the pedestrians' alone, written
to ``<out stem>.metrics.json`` (the written float16 file is what is evaluated).

Example::

    dgp train occupancy --data data/town01 --out models/occupancy.safetensors
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from services.core.constants import STEP_S
from training.artefacts import write_json

__all__ = ["Args", "build_cache", "evaluate", "frame_labels", "main", "train"]

RANGES_M = ((0.0, 10.0), (10.0, 20.0), (20.0, 40.0))
"""Forward ranges of the recall-by-range metric [m]."""


@dataclass
class Args:
    """Arguments of ``dgp train occupancy`` (saved as ``<out stem>.args.json``; each is a
    ``--flag`` of the same name, ``_`` -> ``-``)."""

    data: str = "data/town01"
    """data set folder written by ``dgp collect`` (episodes with ``actors``)"""
    out: str = "models/occupancy.safetensors"
    """checkpoint to write (float16 safetensors); args and metrics JSON go beside it"""
    steps: int = 3000
    """optimiser steps"""
    batch_size: int = 24
    """frames per minibatch"""
    lr: float = 3e-3
    """peak AdamW learning rate (after warm-up, cosine decay to 0)"""
    weight_decay: float = 1e-4
    """AdamW weight decay"""
    warmup_steps: int = 50
    """linear warm-up steps"""
    pos_weight: float = 4.0
    """BCE weight of occupied cells (they are a few percent of the grid)"""
    stride: int = 8
    """use every stride-th frame of the training episodes"""
    max_frames: int = 8000
    """at most this many training frames held in memory (uint8)"""
    eval_stride: int = 20
    """evaluate every eval-stride-th frame of the held-out episodes"""
    eval_episodes: int = 24
    """held-out episodes evaluated"""
    checkpoint_every: int = 250
    """write a resumable checkpoint every this many steps"""
    threads: int = 1
    """torch threads (1 is fastest when anything else runs on a 2-core machine)"""
    seed: int = 0
    """random seed of the minibatch draw and the initialisation"""
    resume: bool = False
    """continue from <out stem>.train.pt"""
    ped_weight: float = 1.0
    """extra BCE weight of the cells a pedestrian covers (on top of pos-weight)"""
    init: str = ""
    """start from the weights of this occupancy checkpoint (fine-tuning); empty: random"""
    held_out: str = ""
    """comma-separated held-out episodes, overriding the split (e.g. those a checkpoint being
    fine-tuned was not trained on); the other episodes train"""
    input_pool: int = 2
    """network: mean pooling of the image before the convolutions (1: full resolution)"""
    conv_channels: str = "16,32,48,48"
    """network: output channels of the four image convolutions"""
    conv_strides: str = "2,2,1,1"
    """network: strides of the four image convolutions"""
    head_hidden: int = 16
    """network: channels of the BEV head's blocks"""
    evaluate: str = ""
    """only evaluate this occupancy checkpoint on the held-out episodes (no training; the metrics
    JSON goes to stdout and to <out stem>.metrics.json)"""


def parse_args(argv: Sequence[str] | None = None) -> Args:
    """:class:`Args` from the command line (one flag per field, help from the field docs)."""
    from training.cli import dataclass_parser

    p = dataclass_parser(Args, "dgp train occupancy", __doc__.split("\n\n")[0])
    args = Args(**vars(p.parse_args(argv)))
    if args.steps < 1 or args.batch_size < 1:
        p.error("--steps and --batch-size must be >= 1")
    try:
        net_config(args)
    except ValueError as exc:
        p.error(f"network options: {exc}")
    return args


def _ints(text: str, name: str) -> tuple[int, ...]:
    try:
        return tuple(int(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"--{name} {text!r} is not a comma-separated list of integers") from None


def net_config(args: Args) -> Any:
    """The :class:`~services.perception.occupancy.OccupancyNetConfig` the network options ask for
    (``ValueError`` if they do not make one)."""
    from dataclasses import replace

    from services.perception.occupancy import OccupancyNetConfig

    base = OccupancyNetConfig()
    return OccupancyNetConfig(
        channels=_ints(args.conv_channels, "conv-channels"),
        strides=_ints(args.conv_strides, "conv-strides"),
        input_pool=args.input_pool,
        head=replace(base.head, hidden=args.head_hidden),
    )


PEDESTRIAN_KIND = 2
"""``kind`` of a pedestrian in the ``actors`` array (:meth:`clients.sim.env.SimEnv.actor_boxes`)."""


def frame_labels(
    actors: np.ndarray, ego_states: np.ndarray, t: int, spec: Any, dt_s: float, kind: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """``(labels (C, X, Y), valid (C,))`` of frame ``t``: channel ``c`` rasterises the actors of
    step ``t + round(times_s[c] / dt_s)`` (only those of ``kind`` when given) in the vehicle frame
    of ``t``; steps past the episode's end are invalid (all-zero labels)."""
    from services.core.occupancy import rasterize_boxes

    pose = tuple(float(v) for v in ego_states[t, [0, 1, 3]])
    steps = [t + round(tc / dt_s) for tc in spec.times_s]
    valid = np.array([k < len(actors) for k in steps])
    keep = (lambda a: a[:, 6] > 0) if kind is None else (lambda a: a[:, 6] == kind)
    sets = [
        actors[k][keep(actors[k])] if ok else np.zeros((0, 7)) for k, ok in zip(steps, valid, strict=True)
    ]
    return rasterize_boxes(spec, pose, sets).probs, valid


def _cameras(root: str) -> tuple[dict[str, dict], dict[str, float]]:
    from clients.harness.dataset import read_manifest

    manifest = read_manifest(root)
    return (
        {e["name"]: e["camera"] for e in manifest["episodes"]},
        {e["name"]: float(e.get("dt_s", STEP_S)) for e in manifest["episodes"]},
    )


def _frame_plan(root: str, names: list[str], stride: int, max_frames: int) -> list[tuple[str, int]]:
    """Every ``stride``-th frame of each episode, thinned evenly to at most ``max_frames``."""
    from clients.harness.dataset import read_manifest

    steps = {e["name"]: int(e["steps"]) for e in read_manifest(root)["episodes"]}
    plan = [(n, t) for n in names for t in range(0, steps[n], stride)]
    if len(plan) > max_frames:
        keep = np.linspace(0, len(plan) - 1, max_frames).round().astype(int)
        plan = [plan[i] for i in keep]
    return plan


def build_cache(root: str, plan: list[tuple[str, int]], spec: Any) -> dict:
    """Images ``(N, 3, H, W)`` uint8, per-frame camera dicts, uint8 labels (0 free, 1 a vehicle's
    cell, 2 a pedestrian's) and validity of ``plan``."""
    import torch
    from tqdm import tqdm

    from clients.harness.dataset import load_episode

    cameras, dts = _cameras(root)
    images, cams, labels, valid = [], [], [], []
    by_episode: dict[str, list[int]] = {}
    for name, t in plan:
        by_episode.setdefault(name, []).append(t)
    bar = tqdm(total=len(plan), unit="frame", desc="frames", dynamic_ncols=True)
    for name, ts in by_episode.items():
        ep = load_episode(root, name)
        if "actors" not in ep:
            raise ValueError(
                f"episode {name} has no 'actors' array: recollect the data set with this version of `dgp collect`"
            )
        images.append(torch.from_numpy(ep["images"][ts]).permute(0, 3, 1, 2).contiguous())
        for t in ts:
            lab, ok = frame_labels(ep["actors"], ep["ego_states"], t, spec, dts[name])
            ped, _ = frame_labels(ep["actors"], ep["ego_states"], t, spec, dts[name], kind=PEDESTRIAN_KIND)
            labels.append(torch.from_numpy((lab + ped).astype(np.uint8)))  # 0 free, 1 vehicle, 2 pedestrian
            valid.append(torch.from_numpy(ok))
            cams.append(cameras[name])
        bar.update(len(ts))
    bar.close()
    return {
        "images": torch.cat(images),
        "cameras": cams,
        "labels": torch.stack(labels),
        "valid": torch.stack(valid),
    }


def _camera_batch(cache: dict, index: Any) -> Any:
    from services.perception.oft import CameraBatch

    return CameraBatch.from_infos([cache["cameras"][int(i)] for i in index])


def _loss(net: Any, cache: dict, index: Any, pos_weight: float, ped_weight: float = 1.0) -> Any:
    """Masked BCE: ``pos_weight`` on occupied cells, times ``ped_weight`` on a pedestrian's."""
    import torch
    import torch.nn.functional as F

    logits = net(cache["images"][index], _camera_batch(cache, index))
    kinds = cache["labels"][index]
    labels = (kinds >= 1).float()
    mask = cache["valid"][index][:, :, None, None].float().expand_as(logits)
    per_cell = F.binary_cross_entropy_with_logits(
        logits, labels, pos_weight=torch.tensor(pos_weight), reduction="none"
    )
    if ped_weight != 1.0:
        per_cell = per_cell * torch.where(kinds == PEDESTRIAN_KIND, ped_weight, 1.0)
    return (per_cell * mask).sum() / mask.sum().clamp_min(1.0)


def evaluate(net: Any, cache: dict, spec: Any, limit: int | None = None) -> dict[str, Any]:
    """IoU / precision / recall per channel at ``p >= 0.5`` and recall by forward range
    (channel 0, the present) over the cached frames (the first ``limit``)."""
    import torch

    c = len(spec.times_s)
    tp, fp, fn = np.zeros(c), np.zeros(c), np.zeros(c)
    x_centres, _ = spec.cell_centres()
    range_hits, range_total = np.zeros(len(RANGES_M)), np.zeros(len(RANGES_M))
    ped_hits, ped_total = np.zeros(len(RANGES_M)), np.zeros(len(RANGES_M))
    n = len(cache["labels"]) if limit is None else min(limit, len(cache["labels"]))
    was_training = net.training
    net.eval()
    for i in range(0, n, 32):
        index = torch.arange(i, min(i + 32, n))
        with torch.no_grad():
            pred = (torch.sigmoid(net(cache["images"][index], _camera_batch(cache, index))) >= 0.5).numpy()
        lab = cache["labels"][index].numpy() >= 1
        val = cache["valid"][index].numpy()
        for ch in range(c):
            v = val[:, ch]
            p, y = pred[v, ch], lab[v, ch]
            tp[ch] += np.sum(p & y)
            fp[ch] += np.sum(p & ~y)
            fn[ch] += np.sum(~p & y)
        for r, (lo, hi) in enumerate(RANGES_M):
            rows = (x_centres >= lo) & (x_centres < hi)
            y = lab[:, 0, rows]
            range_hits[r] += np.sum(pred[:, 0, rows] & y)
            range_total[r] += np.sum(y)
            ped = cache["labels"][index].numpy()[:, 0, rows] == PEDESTRIAN_KIND
            ped_hits[r] += np.sum(pred[:, 0, rows] & ped)
            ped_total[r] += np.sum(ped)
    net.train(was_training)
    return {
        "frames": n,
        "times_s": list(spec.times_s),
        "iou": (tp / np.maximum(tp + fp + fn, 1)).round(4).tolist(),
        "precision": (tp / np.maximum(tp + fp, 1)).round(4).tolist(),
        "recall": (tp / np.maximum(tp + fn, 1)).round(4).tolist(),
        "recall_by_range_t0": {
            f"{lo:.0f}-{hi:.0f} m": round(float(h / max(m, 1)), 4)
            for (lo, hi), h, m in zip(RANGES_M, range_hits, range_total, strict=True)
        },
        "pedestrian_recall_by_range_t0": {
            f"{lo:.0f}-{hi:.0f} m": round(float(h / max(m, 1)), 4)
            for (lo, hi), h, m in zip(RANGES_M, ped_hits, ped_total, strict=True)
        },
        "pedestrian_cells_t0": int(ped_total.sum()),
        "occupied_fraction_t0": round(float((tp[0] + fn[0]) / max(n * spec.nx * spec.ny, 1)), 5),
    }


def train(args: Args) -> dict[str, Any]:
    """Fit the network; write the checkpoint, args and metrics; returns the metrics."""
    import torch

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    out = Path(args.out)
    stem = out.with_suffix("")
    out.parent.mkdir(parents=True, exist_ok=True)
    state_path = Path(f"{stem}.train.pt")
    net = _initial_net(args)
    frames = _load_frames(args, net.config.spec)
    run = _new_run(args, net, rng)
    if args.resume and state_path.exists():
        _resume(run, args, state_path)
    net.train()
    t1 = time.perf_counter()
    _fit(run, frames.train, args, state_path)
    train_s = time.perf_counter() - t1
    metrics = _final_metrics(args, out, net, frames, run.losses, train_s)
    write_json(Path(f"{stem}.metrics.json"), metrics, sort_keys=False)
    write_json(Path(f"{stem}.args.json"), asdict(args), sort_keys=False)
    return metrics


def _initial_net(args: Args) -> Any:
    """A fresh :class:`~services.perception.occupancy.OccupancyNet` of the network options, with the
    weights of ``--init`` when given (``ValueError`` if its network differs)."""
    from services.perception.occupancy import OccupancyNet

    net = OccupancyNet(net_config(args))
    if args.init:
        init = OccupancyNet.load(args.init)
        if init.config != net.config:
            raise ValueError(
                f"--init {args.init}: its network {init.config} differs from the options' {net.config}"
            )
        net.load_state_dict(init.state_dict())
        print(f"initialised from {args.init}")
    return net


@dataclass
class _Frames:
    """The in-memory frames (:func:`build_cache`) of both splits, their episodes and the load time."""

    train: dict
    held_out: dict
    train_names: list[str]
    held_out_names: list[str]
    seconds: float
    """wall-clock seconds to build both caches"""


def _load_frames(args: Args, spec: Any) -> _Frames:
    """The training frames (``--stride``, ``--max-frames``) and the held-out ones (``--eval-stride``)."""
    train_names, held_out = split(args)
    t0 = time.perf_counter()
    cache = build_cache(args.data, _frame_plan(args.data, train_names, args.stride, args.max_frames), spec)
    eval_cache = build_cache(args.data, _frame_plan(args.data, held_out, args.eval_stride, 10**9), spec)
    return _Frames(cache, eval_cache, train_names, held_out, time.perf_counter() - t0)


@dataclass
class _Run:
    """A training run's mutable state: network, optimiser, schedule, minibatch draw, next step, losses."""

    net: Any
    opt: Any
    sched: Any
    rng: np.random.Generator
    start: int = 0
    losses: list[float] = field(default_factory=list)


def _new_run(args: Args, net: Any, rng: np.random.Generator) -> _Run:
    """AdamW with warm-up and cosine decay (:mod:`training.schedule`) over ``args.steps`` steps."""
    import torch

    from training.schedule import warmup_cosine_lr

    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda k: warmup_cosine_lr(1.0, k, args.steps, args.warmup_steps)
    )
    return _Run(net, opt, sched, rng)


def _resume(run: _Run, args: Args, state_path: Path) -> None:
    """Continue ``run`` from the training state at ``state_path``, with a fresh minibatch draw."""
    import torch

    state = torch.load(state_path, weights_only=True)
    run.net.load_state_dict(state["net"])
    run.opt.load_state_dict(state["opt"])
    run.sched.load_state_dict(state["sched"])
    run.start, run.losses = int(state["step"]), list(state["losses"])
    run.rng = np.random.default_rng([args.seed, run.start])  # fresh batches, not a replay of the first ones
    print(f"resumed from {state_path} at step {run.start}")


def _fit(run: _Run, cache: dict, args: Args, state_path: Path) -> None:
    """The optimiser steps from ``run.start`` to ``args.steps`` on random minibatches of ``cache``,
    saving the training state every ``--checkpoint-every`` steps and at the end."""
    import torch
    from tqdm import tqdm

    n = len(cache["labels"])
    bar = tqdm(
        range(run.start, args.steps), initial=run.start, total=args.steps, unit="step", dynamic_ncols=True
    )
    for step in bar:
        index = torch.from_numpy(run.rng.integers(0, n, args.batch_size))
        loss = _loss(run.net, cache, index, args.pos_weight, args.ped_weight)
        run.opt.zero_grad(set_to_none=True)
        loss.backward()
        run.opt.step()
        run.sched.step()
        run.losses.append(float(loss.detach()))
        bar.set_postfix(loss=f"{np.mean(run.losses[-50:]):.4f}")
        if (step + 1) % args.checkpoint_every == 0 or step + 1 == args.steps:
            _save_state(run, step + 1, state_path)


def _save_state(run: _Run, step: int, state_path: Path) -> None:
    """The resumable state after ``step`` steps, through ``<stem>.train.tmp`` (its name is part of
    the bytes ``torch.save`` writes)."""
    import torch

    state = {
        "net": run.net.state_dict(),
        "opt": run.opt.state_dict(),
        "sched": run.sched.state_dict(),
        "step": step,
        "losses": run.losses,
    }
    tmp = state_path.with_suffix(".tmp")
    torch.save(state, tmp)
    tmp.replace(state_path)


def _final_metrics(
    args: Args, out: Path, net: Any, frames: _Frames, losses: list[float], train_s: float
) -> dict[str, Any]:
    """Save ``net`` to ``out`` and score the written (float16) file: held-out metrics, the run's
    facts and the metrics on (at most 1000) training frames."""
    from services.perception.occupancy import OccupancyNet

    version = net.save(out)
    loaded = OccupancyNet.load(out)  # the metrics are those of the written (float16) file
    spec = net.config.spec
    metrics = evaluate(loaded, frames.held_out, spec)
    metrics |= {
        "model_version": version,
        "steps": args.steps,
        "train_frames": len(frames.train["labels"]),
        "train_episodes": len(frames.train_names),
        "held_out_episodes": len(frames.held_out_names),
        "cache_seconds": round(frames.seconds, 1),
        "train_seconds_this_run": round(train_s, 1),
        "loss_first_50": round(float(np.mean(losses[:50])), 5) if losses else None,
        "loss_last_50": round(float(np.mean(losses[-50:])), 5) if losses else None,
        "train_metrics": evaluate(loaded, frames.train, spec, limit=1000),
    }
    return metrics


def split(args: Args) -> tuple[list[str], list[str]]:
    """``(training, held-out)`` episode names: the shared split (``split_episodes``), or
    ``--held-out`` and the rest; the held-out list cut to ``--eval-episodes``."""
    from clients.harness.dataset import read_manifest, split_episodes

    train_names, held_out = split_episodes(read_manifest(args.data))
    if args.held_out:
        named = [n for n in args.held_out.split(",") if n]
        missing = set(named) - set(train_names) - set(held_out)
        if missing:
            raise ValueError(f"--held-out names episodes not in the data set: {sorted(missing)}")
        train_names, held_out = sorted(set(train_names + held_out) - set(named)), sorted(named)
    return train_names, held_out[: args.eval_episodes]


def evaluate_checkpoint(args: Args) -> dict[str, Any]:
    """The held-out metrics of the checkpoint ``args.evaluate`` (same split and frames as training
    would use), written to ``<out stem>.metrics.json``."""
    import torch

    from services.perception.occupancy import OccupancyNet

    torch.set_num_threads(args.threads)
    net = OccupancyNet.load(args.evaluate)
    _train_names, held_out = split(args)
    spec = net.config.spec
    cache = build_cache(args.data, _frame_plan(args.data, held_out, args.eval_stride, 10**9), spec)
    metrics = evaluate(net, cache, spec) | {
        "model_version": net.model_version,
        "checkpoint": args.evaluate,
        "held_out_episodes": len(held_out),
    }
    out = Path(args.out).with_suffix("")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    write_json(Path(f"{out}.metrics.json"), metrics, sort_keys=False)
    return metrics


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    if args.evaluate:
        try:
            metrics = evaluate_checkpoint(args)
        except (OSError, ValueError) as exc:
            print(f"dgp train occupancy: {exc}")
            return 2
        print(json.dumps(metrics, indent=1))
        return 0
    try:
        metrics = train(args)
    except ValueError as exc:
        print(f"dgp train occupancy: {exc}")
        return 2
    print(json.dumps({k: metrics[k] for k in ("iou", "recall", "precision", "recall_by_range_t0")}, indent=1))
    if not math.isfinite(metrics.get("loss_last_50") or 0.0):
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
