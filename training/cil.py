r"""``dgp train cil``: the conditional-imitation baseline's head on the frozen perception.

One readable file, CleanRL style: the arguments are the :class:`Args` dataclass (argparse
flags of the same names), saved as JSON beside the checkpoint.

**Data.** Expert demonstrations written by ``dgp collect`` (:mod:`clients.harness.dataset`),
split into training and held-out sets **by episode** with :func:`split_episodes` (seed 0,
20 %: the same 96 / 24 episodes of ``data/town01`` as perception and goal-flow). Training
frames: every ``--stride``-th step of each training episode; held-out frames: every
``--eval-stride``-th step of each held-out episode from ``t = eval_stride`` on (every frame has a
previous command, which the baseline repeats).

**Inputs.** The frozen perception's embedding of frame ``t``, computed exactly as the perception
service computes it: ``PerceptionRuntime.from_checkpoint(--perception, compile=False).embed(image_t,
camera, waypoints_t in the vehicle frame, v_t, v_ref_t)`` (batched per episode, through
``training.goal_flow``'s embedding helper), plus the ego speed ``v_t`` and target speed
``v_ref_t`` (:class:`services.cil.model.CilHead`). The perception is frozen, so a frame's
embedding never changes: embeddings are cached once in ``<out stem>.cil-cache.pt`` (float32,
one row per ``(episode, t)``), keyed to the perception ``model_version``; a rerun with the same
perception reuses every cached frame and embeds only frames it lacks (a run interrupted while
embedding resumes there; the cache is saved every ~2000 new frames). A cache of another
perception version is replaced.

**Objective.** The label of frame ``t`` is the expert's clean command ``expert_controls[t] =
[throttle, brake, steer]``, as ``y = [steer, a]`` with ``a = throttle - brake``. The head's output
``\hat y = [\hat\delta, \hat a] \in (-1, 1)^2`` minimises

.. math::
    L = \frac1B \sum_b w_\delta (\hat\delta_b - \delta_b)^2 + (\hat a_b - a_b)^2

(``w_delta = --steer-weight``, 1: steer weighted like ``a``) with AdamW, linear warm-up over
``--warmup-steps`` and cosine decay to a tenth (:func:`training.schedule.warmup_cosine_lr`), on
minibatches drawn uniformly from the training frames. The input standardisation is fitted on
the training inputs before the first step.

**Held-out metrics** (``<out stem>.metrics.json``, computed with the *written* checkpoint, as
served): over the held-out frames, ``steer_mae`` = mean ``|\hat\delta - \delta|`` and
``longitudinal_mae`` = mean ``|\hat a - a|`` (also ``throttle_mae`` / ``brake_mae`` of the split
command), against the "repeat the applied command of ``t - 1``" baseline, ``applied_controls[t -
1]`` (what ``Observation.last_control`` carries live; expert command plus the collection's action
noise): ``steer_mae_repeat`` / ``longitudinal_mae_repeat``. The same on (at most 4000) training
frames (``train``) shows the fit; ``history`` holds the held-out MAE every ``--eval-every`` steps
(reported, not used to pick the step count).

Outputs (paths from ``--out``, default ``models/cil.safetensors``): the checkpoint (metadata
``perception_model_version``; float16 weights with ``--half``), ``<stem>.args.json``,
``<stem>.metrics.json``, ``<stem>.train.pt`` (resumable training state: weights, optimiser,
step, losses, RNG; ``--resume``; read with ``weights_only=True``) and the cache.

Example::

    dgp train cil --data data/town01 --perception models/perception.safetensors \
        --out models/cil.safetensors --threads 1
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from training.artefacts import write_json
from training.cli import dataclass_parser
from training.schedule import warmup_cosine_lr

__all__ = [
    "Args",
    "CilData",
    "parse_args",
    "output_paths",
    "frame_plan",
    "load_data",
    "evaluate",
    "train",
    "main",
]

_CACHE_SAVE_EVERY = 2000
"""Save the embedding cache after this many newly embedded frames."""
_TRAIN_EVAL_MAX = 4000


@dataclass
class Args:
    """Arguments of ``dgp train cil`` (each is a ``--flag`` of the same name, ``_`` -> ``-``)."""

    data: str = "data/town01"
    """data set folder written by ``dgp collect`` (with images)"""
    perception: str = "models/perception.safetensors"
    """the frozen perception checkpoint whose embedding m the head reads"""
    out: str = "models/cil.safetensors"
    """checkpoint path; args, metrics, training state and the embedding cache are written beside it"""
    stride: int = 4
    """use every stride-th frame of the training episodes"""
    eval_stride: int = 8
    """use every eval-stride-th frame of the held-out episodes"""
    holdout_fraction: float = 0.2
    """share of episodes held out"""
    split_seed: int = 0
    """seed of the episode split"""
    steps: int = 4000
    """optimiser steps"""
    batch_size: int = 256
    """minibatch size"""
    lr: float = 1e-3
    """AdamW peak learning rate (linear warm-up, then cosine decay to lr/10)"""
    warmup_steps: int = 100
    """linear warm-up of the learning rate from 0"""
    weight_decay: float = 1e-2
    """AdamW weight decay"""
    grad_clip: float = 5.0
    """gradient-norm clip"""
    hidden: str = "256,256"
    """hidden sizes of the MLP"""
    dropout: float = 0.1
    """dropout after each hidden layer (training only)"""
    steer_weight: float = 1.0
    """weight of the steer term against the longitudinal term in the squared error"""
    embed_batch: int = 32
    """frames per perception forward pass while filling the cache"""
    eval_every: int = 500
    """held-out MAE every this many steps (0 = only at the end)"""
    checkpoint_every: int = 500
    """save the training state every this many steps"""
    half: bool = True
    """store the head's weights as float16 (the input standardisation stays float32)"""
    resume: bool = False
    """continue from <stem>.train.pt"""
    seed: int = 0
    """torch / numpy seed"""
    threads: int = 0
    """torch intra-op threads (0 = torch's default)"""
    quiet: bool = False
    """no progress bars"""


def _hidden(text: str) -> tuple[int, ...]:
    return tuple(int(v) for v in text.split(",") if v.strip())


def parse_args(argv: list[str] | None = None) -> Args:
    """:class:`Args` from the command line (one flag per field, help from the field docs)."""
    parser = dataclass_parser(
        Args,
        "dgp train cil",
        "Train the conditional-imitation baseline (dgp eval --agent cil): an MLP that regresses the "
        "expert's command [steer, throttle - brake] from the frozen perception's embedding m plus the "
        "ego and target speeds. Embeds every --stride-th frame of the training episodes once (cached in "
        "<out stem>.cil-cache.pt, keyed to the perception version), fits the head with MSE and AdamW, "
        "and writes the checkpoint, <stem>.args.json and <stem>.metrics.json (held-out steer and "
        "longitudinal MAE against repeating the command applied at t-1).",
    )
    args = Args(**vars(parser.parse_args(argv)))
    if min(args.stride, args.eval_stride, args.batch_size, args.embed_batch) < 1 or args.steps < 0:
        parser.error("--stride, --eval-stride, --batch-size and --embed-batch must be >= 1, --steps >= 0")
    if not _hidden(args.hidden):
        parser.error("--hidden needs at least one size, e.g. 256,256")
    if not (args.lr > 0 and args.steer_weight >= 0 and 0 <= args.dropout < 1):
        parser.error("--lr must be > 0, --steer-weight >= 0, --dropout in [0, 1)")
    return args


def output_paths(out: str | Path) -> dict[str, Path]:
    """``checkpoint``, ``args``, ``metrics``, ``state`` and ``cache`` paths for ``--out``."""
    ckpt = Path(out)
    stem = ckpt.with_suffix("") if ckpt.suffix == ".safetensors" else ckpt
    return {
        "checkpoint": ckpt,
        "args": Path(f"{stem}.args.json"),
        "metrics": Path(f"{stem}.metrics.json"),
        "state": Path(f"{stem}.train.pt"),
        "cache": Path(f"{stem}.cil-cache.pt"),
    }


# ----------------------------------------------------------------------------- data


@dataclass
class CilData:
    """Frames of one split as arrays.

    Attributes:
        embedding: ``(N, D)`` float32 perception embeddings m.
        speed_mps, target_speed_mps: ``(N,)`` ego and route target speed [m/s].
        target: ``(N, 2)`` the expert's ``[steer, throttle - brake]``.
        expert: ``(N, 3)`` the expert's ``[throttle, brake, steer]``.
        previous_applied: ``(N, 3)`` ``applied_controls[t - 1]`` (zeros at ``t = 0``).
        frames: ``[(episode, t)]``.
    """

    embedding: np.ndarray
    speed_mps: np.ndarray
    target_speed_mps: np.ndarray
    target: np.ndarray
    expert: np.ndarray
    previous_applied: np.ndarray
    frames: list[tuple[str, int]]

    def __len__(self) -> int:
        return len(self.frames)


def frame_plan(
    manifest: dict[str, Any], episodes: list[str], stride: int, start: int = 0
) -> list[tuple[str, int]]:
    """``[(episode, t)]`` for ``t = start, start + stride, ...`` below each episode's length."""
    steps = {e["name"]: int(e["steps"]) for e in manifest["episodes"]}
    return [(name, t) for name in episodes for t in range(start, steps[name], stride)]


class _EmbeddingCache:
    """``(episode, t) -> m`` rows on disk (module docstring), for one perception version."""

    def __init__(self, path: Path, perception_version: str) -> None:
        import torch

        self.path = path
        self.version = perception_version
        self.rows: dict[tuple[str, int], np.ndarray] = {}
        self.dirty = 0
        if path.exists():
            data = torch.load(path, weights_only=True)
            if data.get("perception_model_version") == perception_version:
                names = json.loads(data["episodes"])
                m = data["m"].numpy()
                for i, (name, t) in enumerate(zip(names, data["t"].tolist(), strict=True)):
                    self.rows[(name, int(t))] = m[i]
            else:
                print(
                    f"dgp train cil: {path} holds embeddings of perception "
                    f"{data.get('perception_model_version')!r}, not {perception_version}: recomputing",
                    file=sys.stderr,
                )

    def add(self, frames: list[tuple[str, int]], m: list[np.ndarray]) -> None:
        for frame, row in zip(frames, m, strict=True):
            self.rows[frame] = np.asarray(row, dtype=np.float32)
        self.dirty += len(frames)
        if self.dirty >= _CACHE_SAVE_EVERY:
            self.save()

    def save(self) -> None:
        import torch

        from training.artefacts import save_torch_state

        if not self.dirty and self.path.exists():
            return
        frames = list(self.rows)
        data = {
            "perception_model_version": self.version,
            "episodes": json.dumps([name for name, _ in frames]),
            "t": torch.tensor([t for _, t in frames], dtype=torch.int64),
            "m": torch.from_numpy(np.stack([self.rows[f] for f in frames]) if frames else np.zeros((0, 0))),
        }
        save_torch_state(self.path, data)
        self.dirty = 0


def load_data(
    data: str,
    frames: list[tuple[str, int]],
    runtime: Any,
    cache: _EmbeddingCache,
    *,
    embed_batch: int = 32,
    progress: bool = True,
    desc: str = "embed",
) -> CilData:
    """Embeddings (from ``cache``, else ``runtime.embed`` and added to it), speeds and labels of
    ``frames``. ``runtime`` has the :meth:`PerceptionRuntime.embed` signature."""
    from tqdm import tqdm

    from clients.harness.dataset import load_episode, read_manifest
    from services.perception.waypoints import waypoints_to_vehicle
    from training.goal_flow import embed_frames

    manifest = read_manifest(data)
    cameras = {e["name"]: e.get("camera") for e in manifest["episodes"]}
    by_episode: dict[str, list[int]] = {}
    for name, t in frames:
        by_episode.setdefault(name, []).append(t)
    missing = sum(1 for f in frames if f not in cache.rows)
    rows: dict[str, list[Any]] = {k: [] for k in ("speed", "target_speed", "expert", "previous")}
    bar = tqdm(total=missing, desc=desc, unit="fr", disable=not progress or not missing, dynamic_ncols=True)
    for name, ts in by_episode.items():
        todo = [t for t in ts if (name, t) not in cache.rows]
        ep = load_episode(data, name, images=bool(todo))
        if todo and "images" not in ep:
            raise ValueError(
                f"{data}: episode {name} has no images; the CIL head reads the perception embedding"
            )
        states, waypoints = ep["ego_states"], ep["waypoints_xy_m"]
        for i in range(0, len(todo), embed_batch):
            chunk = todo[i : i + embed_batch]
            pending = []
            for t in chunk:
                local = waypoints_to_vehicle(
                    np.asarray(waypoints[t], np.float64), states[t, :2], float(states[t, 3])
                )
                speeds = (float(states[t, 2]), float(ep["target_speed_mps"][t]))
                pending.append((ep["images"][t], local.numpy().astype(np.float32), name, speeds))
            cache.add([(name, t) for t in chunk], embed_frames(runtime, pending, cameras))
            bar.update(len(chunk))
        applied = ep["applied_controls"]
        idx = np.asarray(ts)
        rows["speed"].append(states[idx, 2])
        rows["target_speed"].append(ep["target_speed_mps"][idx])
        rows["expert"].append(ep["expert_controls"][idx])
        rows["previous"].append(np.where((idx > 0)[:, None], applied[np.maximum(idx - 1, 0)], 0.0))
    bar.close()
    cache.save()
    if not frames:
        raise ValueError(f"{data}: no frames to use")
    ordered = [(name, t) for name, ts in by_episode.items() for t in ts]
    expert = np.concatenate(rows["expert"]).astype(np.float32)
    return CilData(
        embedding=np.stack([cache.rows[f] for f in ordered]).astype(np.float32),
        speed_mps=np.concatenate(rows["speed"]).astype(np.float32),
        target_speed_mps=np.concatenate(rows["target_speed"]).astype(np.float32),
        target=np.column_stack([expert[:, 2], expert[:, 0] - expert[:, 1]]).astype(np.float32),
        expert=expert,
        previous_applied=np.concatenate(rows["previous"]).astype(np.float32),
        frames=ordered,
    )


# ----------------------------------------------------------------------------- metrics


def _predict(head: Any, data: CilData, batch: int = 4096) -> np.ndarray:
    """``(N, 2)`` head outputs ``[steer, a]`` in eval mode."""
    import torch

    was_training = head.training
    head.eval()
    out = []
    with torch.inference_mode():
        for i in range(0, len(data), batch):
            sl = slice(i, i + batch)
            out.append(
                head(
                    torch.from_numpy(data.embedding[sl]),
                    torch.from_numpy(data.speed_mps[sl]),
                    torch.from_numpy(data.target_speed_mps[sl]),
                ).numpy()
            )
    head.train(was_training)
    return np.concatenate(out).astype(np.float64)


def evaluate(head: Any, data: CilData) -> dict[str, Any]:
    """MAE of the head against the expert's command, and of the repeat-``t - 1`` baseline (module
    docstring)."""
    pred = _predict(head, data)
    y = data.target.astype(np.float64)
    prev = data.previous_applied.astype(np.float64)
    a = pred[:, 1]
    throttle, brake = np.maximum(a, 0.0), np.maximum(-a, 0.0)
    repeat = np.column_stack([prev[:, 2], prev[:, 0] - prev[:, 1]])
    return {
        "frames": len(data),
        "steer_mae": float(np.mean(np.abs(pred[:, 0] - y[:, 0]))),
        "longitudinal_mae": float(np.mean(np.abs(a - y[:, 1]))),
        "throttle_mae": float(np.mean(np.abs(throttle - data.expert[:, 0]))),
        "brake_mae": float(np.mean(np.abs(brake - data.expert[:, 1]))),
        "steer_rmse": float(np.sqrt(np.mean((pred[:, 0] - y[:, 0]) ** 2))),
        "longitudinal_rmse": float(np.sqrt(np.mean((a - y[:, 1]) ** 2))),
        "steer_mae_repeat": float(np.mean(np.abs(repeat[:, 0] - y[:, 0]))),
        "longitudinal_mae_repeat": float(np.mean(np.abs(repeat[:, 1] - y[:, 1]))),
    }


# ------------------------------------------------------------------------- train


def _embedded_data(
    args: Args, manifest: dict[str, Any], train_eps: list[str], held_eps: list[str], paths: dict[str, Path]
) -> tuple[CilData, CilData, str]:
    """The training and held-out frames with their embeddings, from the service's own inference
    path (uncompiled), so that the head is trained on the embeddings it is served; embeddings
    already in the run's cache are not computed again. Returns ``(train, held_out, perception
    model version)``."""
    from services.perception.inference import PerceptionRuntime

    if not Path(args.perception).is_file():
        raise FileNotFoundError(f"--perception {args.perception} does not exist")
    runtime = PerceptionRuntime.from_checkpoint(args.perception, compile=False)
    version = runtime.model_version
    print(
        f"dgp train cil: perception {version}, {runtime.precision} ({runtime.precision_reason}), "
        f"{len(train_eps)} training / {len(held_eps)} held-out episodes",
        file=sys.stderr,
    )
    cache = _EmbeddingCache(paths["cache"], version)
    paths["cache"].parent.mkdir(parents=True, exist_ok=True)
    embed = dict(embed_batch=args.embed_batch, progress=not args.quiet)
    train_data = load_data(
        args.data, frame_plan(manifest, train_eps, args.stride), runtime, cache, desc="embed train", **embed
    )
    held_plan = frame_plan(manifest, held_eps, args.eval_stride, start=args.eval_stride)
    held_data = load_data(args.data, held_plan, runtime, cache, desc="embed held-out", **embed)
    if len(train_data) < 2 or not len(held_data):
        raise ValueError(f"too few frames: {len(train_data)} training, {len(held_data)} held-out")
    return train_data, held_data, version


@dataclass
class _Run:
    """The head, its optimiser and the progress of one run (what the resumable state holds)."""

    head: Any
    opt: Any
    config: Any
    perception_version: str
    step: int = 0
    losses: list[float] = field(default_factory=list)
    history: list[dict[str, float]] = field(default_factory=list)

    def config_json(self) -> str:
        return json.dumps(self.config.to_dict(), sort_keys=True)


def _resume(run: _Run, path: Path) -> None:
    """Continue ``run`` from the state at ``path``; refuses one of another perception or head."""
    import torch

    if not path.exists():
        raise FileNotFoundError(f"--resume: no training state at {path}")
    state = torch.load(path, weights_only=True)
    if state["perception_model_version"] != run.perception_version or state["config"] != run.config_json():
        raise ValueError(f"--resume: {path} is from another perception model or head config")
    run.head.load_state_dict(state["head"])
    run.opt.load_state_dict(state["opt"])
    run.step = int(state["step"])
    run.losses = state["losses"].tolist()
    run.history = json.loads(state["history"])
    torch.set_rng_state(state["rng"])


def _save_state(run: _Run, path: Path) -> None:
    """The resumable state of ``run``, atomically."""
    import torch

    from training.artefacts import save_torch_state

    state = {
        "head": run.head.state_dict(),
        "opt": run.opt.state_dict(),
        "step": run.step,
        "losses": torch.tensor(run.losses, dtype=torch.float64),
        "history": json.dumps(run.history),
        "rng": torch.get_rng_state(),
        "perception_model_version": run.perception_version,
        "config": run.config_json(),
    }
    save_torch_state(path, state)


def _fit(run: _Run, args: Args, train_data: CilData, held_data: CilData, state_path: Path) -> None:
    """Steps ``run.step .. args.steps`` of AdamW on the weighted squared error of ``[steer,
    throttle - brake]`` (steer weighted ``steer_weight``), minibatches drawn with replacement;
    held-out MAEs every ``eval_every`` steps, the state every ``checkpoint_every`` and at the end."""
    import torch
    from tqdm import tqdm

    x = torch.from_numpy(train_data.embedding)
    v = torch.from_numpy(train_data.speed_mps)
    v_ref = torch.from_numpy(train_data.target_speed_mps)
    y = torch.from_numpy(train_data.target)
    weights = torch.tensor([args.steer_weight, 1.0])
    head, opt, n = run.head, run.opt, len(train_data)
    head.train()
    bar = tqdm(
        total=args.steps, initial=run.step, desc="cil", unit="step", disable=args.quiet, dynamic_ncols=True
    )
    while run.step < args.steps:
        lr = warmup_cosine_lr(args.lr, run.step, args.steps, args.warmup_steps)
        for group in opt.param_groups:
            group["lr"] = lr
        idx = torch.randint(0, n, (min(args.batch_size, n),))
        pred = head(x[idx], v[idx], v_ref[idx])
        loss = ((pred - y[idx]).square() * weights).sum(1).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(head.parameters(), args.grad_clip)
        opt.step()
        run.losses.append(float(loss.detach()))
        if not math.isfinite(run.losses[-1]):
            raise FloatingPointError(f"training loss is {run.losses[-1]} at step {run.step}")
        run.step += 1
        bar.update(1)
        if run.step % 25 == 0:
            bar.set_postfix(loss=f"{np.mean(run.losses[-25:]):.4f}")
        if args.eval_every > 0 and run.step % args.eval_every == 0 and run.step < args.steps:
            h = evaluate(head, held_data)
            run.history.append(
                {"step": run.step, "steer_mae": h["steer_mae"], "longitudinal_mae": h["longitudinal_mae"]}
            )
            bar.write(
                f"step {run.step}: held-out steer MAE {h['steer_mae']:.4f}, longitudinal {h['longitudinal_mae']:.4f}"
            )
        if args.checkpoint_every > 0 and run.step % args.checkpoint_every == 0:
            _save_state(run, state_path)
    bar.close()
    _save_state(run, state_path)


def train(args: Args) -> dict[str, Any]:
    """Run the whole job (module docstring); returns the metrics written to ``metrics.json``."""
    import torch

    from clients.harness.dataset import read_manifest, split_episodes
    from services.cil.model import CilConfig, CilHead

    if args.threads > 0:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    paths = output_paths(args.out)
    t0 = time.monotonic()

    manifest = read_manifest(args.data)
    train_eps, held_eps = split_episodes(manifest, args.holdout_fraction, args.split_seed)
    if not held_eps:
        raise ValueError(f"{args.data}: need at least 2 episodes for a held-out split by episode")
    train_data, held_data, perception_version = _embedded_data(args, manifest, train_eps, held_eps, paths)
    embed_s = time.monotonic() - t0

    config = CilConfig(
        embedding_dim=int(train_data.embedding.shape[1]), hidden=_hidden(args.hidden), dropout=args.dropout
    )
    head = CilHead(config)
    head.fit_normaliser(
        torch.from_numpy(train_data.embedding),
        torch.from_numpy(train_data.speed_mps),
        torch.from_numpy(train_data.target_speed_mps),
    )
    opt = torch.optim.AdamW(head.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    run = _Run(head, opt, config, perception_version)
    if args.resume:
        _resume(run, paths["state"])
    t1 = time.monotonic()
    _fit(run, args, train_data, held_data, paths["state"])
    train_s = time.monotonic() - t1

    head.eval()
    version = head.save(paths["checkpoint"], perception_model_version=perception_version, half=args.half)
    served = CilHead.load(paths["checkpoint"])  # the metrics are those of the written file
    n, losses = len(train_data), run.losses
    sub = np.linspace(0, n - 1, min(n, _TRAIN_EVAL_MAX)).round().astype(int)
    train_subset = CilData(
        *(getattr(train_data, f.name)[sub] for f in dataclasses.fields(CilData) if f.name != "frames"),
        frames=[train_data.frames[i] for i in sub],
    )
    window = max(1, min(50, len(losses) // 5))
    metrics = {
        "model_version": version,
        "perception_model_version": perception_version,
        "weights_dtype": "float16" if args.half else "float32",
        "config": config.to_dict(),
        "steps": run.step,
        "train_episodes": train_eps,
        "held_out_episodes": held_eps,
        "train_frames": n,
        "held_out": evaluate(served, held_data),
        "train": evaluate(served, train_subset),
        "train_loss_first": float(np.mean(losses[:window])) if losses else None,
        "train_loss_last": float(np.mean(losses[-window:])) if losses else None,
        "train_loss_window": window,
        "history": run.history,
        "embed_s": round(embed_s, 1),
        "train_s": round(train_s, 1),
        "wall_s": round(time.monotonic() - t0, 1),
    }
    write_json(paths["args"], dataclasses.asdict(args))
    write_json(paths["metrics"], metrics)
    return metrics


def main(argv: list[str] | None = None) -> int:
    """``dgp train cil``; returns the exit status."""
    args = parse_args(argv)
    try:
        metrics = train(args)
    except (ValueError, FileNotFoundError, FloatingPointError) as exc:
        print(f"dgp train cil: {exc}", file=sys.stderr)
        return 2
    h = metrics["held_out"]
    print(
        f"cil {metrics['model_version']} on perception {metrics['perception_model_version']}: held-out "
        f"({h['frames']} frames) steer MAE {h['steer_mae']:.4f} (repeat t-1: {h['steer_mae_repeat']:.4f}), "
        f"longitudinal MAE {h['longitudinal_mae']:.4f} (repeat t-1: {h['longitudinal_mae_repeat']:.4f}) "
        f"-> {args.out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
