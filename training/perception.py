"""``dgp train perception``: VAE pre-training of the perception network (docs/design.md §1.1).

One readable file, CleanRL style: the :class:`Args` dataclass is the command line (saved as JSON
beside the checkpoint), :func:`train` is the whole loop.

Data: a ``dgp collect`` folder (``--data DIR``), split by **episode** into training and held-out
sets (:func:`clients.harness.dataset.split_episodes`). A sample at step ``t`` becomes one row of
the VAE batch (:data:`services.perception.model.VAE_BATCH_KEYS`):

* ``image``: frame ``t`` as float in [0, 1], ``(3, H, W)``;
* ``camera``: the episode's camera from the manifest;
* ``waypoints_vehicle``: the route ahead in the vehicle frame [m],
  ``p_v = R(-psi_t) (p - (x_t, y_t))``;
* ``speed_mps``, ``target_speed_mps``: the ego speed and the route's target speed at ``t``;
* ``last_control``: the command applied at ``t - 1`` (zeros at ``t = 0``) and ``ego_history``
  (states ``t - 10 .. t``), which the decoder's dynamics context reads; its standardisation statistics come from the training episodes
  (:func:`context_statistics`) before the first step;
* ``next_image``: frame ``t + 1`` area-downsampled to the decoder size;
* ``next_speed_mps``: speed at ``t + 1``; ``next_steer``: ``next_expert_control[2]`` (the
  expert's normalised steering command at ``t + 1``).

The loss is :meth:`PerceptionNet.vae_loss` (next-frame MSE + speed/steer MSE + beta KL), minimised
with AdamW. Every ``--checkpoint-every`` steps the training state (weights, optimiser, step) goes
to ``<out stem>.train.pt``; ``--resume`` continues from it. At the end, on the held-out
episodes (posterior mean, no sampling):

* ``speed_mae_mps`` / ``steer_mae`` of the decoder's next-step predictions versus the
  "repeat the current value" baselines ``|v_t - v_{t+1}|`` and ``|delta_t - delta_{t+1}|``;
* ``recon_mse`` of the reconstructed next frame versus ``recon_mse_repeat`` (the current frame
  downsampled, as a prediction of the next).

It also records the training loss (means over the first and last steps) and the loss on one
fixed training batch with fixed noise before and after training (``probe_initial/final``).

Outputs (``--out`` default ``models/perception.safetensors``): the inference checkpoint
(safetensors, float32), ``<stem>.args.json``, ``<stem>.metrics.json`` and ``<stem>.recon.png``
(rows: input frame / true next frame / reconstructed next frame, at the decoder size).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import sys
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from training.artefacts import to_device, write_json
from training.cli import dataclass_parser
from training.schedule import warmup_cosine_lr

SAMPLE_HISTORY = 11
"""Ego states ``t - 10 .. t`` read per sample (``Sample.history``), for the dynamics context's
history terms (``PerceptionConfig.context_history <= SAMPLE_HISTORY - 1``)."""

__all__ = [
    "Args",
    "parse_args",
    "make_batch",
    "context_batch",
    "context_chunks",
    "context_statistics",
    "thinned_stride",
    "SAMPLE_HISTORY",
    "output_paths",
    "train",
    "evaluate",
    "main",
]


@dataclass
class Args:
    """Command line of ``dgp train perception`` (each field is ``--field-name``)."""

    data: str = ""
    """data set folder written by ``dgp collect`` (required)"""
    out: str = "models/perception.safetensors"
    """inference checkpoint to write; args/metrics/recon files go beside it"""
    steps: int = 5000
    """optimiser steps"""
    batch_size: int = 16
    """samples per step"""
    lr: float = 3e-4
    """AdamW peak learning rate (linear warm-up over --warmup-steps, then cosine decay to 10 %)"""
    warmup_steps: int = 100
    """learning-rate warm-up steps"""
    weight_decay: float = 1e-4
    """AdamW weight decay"""
    grad_clip: float = 5.0
    """gradient norm clip (0 = off)"""
    holdout_fraction: float = 0.2
    """fraction of the episodes held out for the final metrics"""
    seed: int = 0
    """seed of the split, the sample order, the weights and the VAE noise"""
    stride: int = 1
    """use every stride-th step of an episode"""
    shuffle_buffer: int = 256
    """samples held in memory to mix episodes within a batch"""
    mix_episodes: int = 16
    """episodes streamed at once, interleaved, so that a batch mixes episodes (~165 MB each in memory)"""
    checkpoint_every: int = 500
    """steps between training-state checkpoints (0 = only at the end)"""
    resume: bool = False
    """continue from <out stem>.train.pt if it exists"""
    eval_max_samples: int = 2000
    """cap on held-out samples evaluated (0 = all)"""
    recon_examples: int = 6
    """columns of the reconstruction PNG"""
    pretrained: str = ""
    """local ImageNet ResNet-18 weights (safetensors or torchvision .pth); empty = random init"""
    config_json: str = ""
    """JSON object of PerceptionConfig overrides, e.g. '{"kl_beta": 1e-3}'"""
    threads: int = 0
    """torch threads (0 = torch's default)"""
    precision: str = "auto"
    """training compute: "bf16" (autocast; OFT stays fp32), "fp32", or "auto" (bf16 where the CPU has AVX512-BF16/AMX or on CUDA)"""
    device: str = "cpu"
    """torch device, e.g. cpu or cuda"""
    half: bool = True
    """store the inference checkpoint's weights as float16 (half the size; loaded as float32)"""
    quiet: bool = False
    """no progress bar"""


def parse_args(argv: Sequence[str] | None = None) -> Args:
    """:class:`Args` from the command line: one ``--flag`` per field (booleans take ``--no-``)."""
    parser = dataclass_parser(
        Args,
        "dgp train perception",
        "VAE pre-training of the perception network on a `dgp collect` data set.",
    )
    ns = parser.parse_args(argv)
    args = Args(**vars(ns))
    if not args.data:
        parser.error("--data DIR is required")
    if min(args.steps, args.batch_size, args.stride, args.shuffle_buffer, args.mix_episodes) < 1:
        parser.error("--steps, --batch-size, --stride, --shuffle-buffer and --mix-episodes must be >= 1")
    if not 0.0 <= args.holdout_fraction < 1.0:
        parser.error("--holdout-fraction must be in [0, 1)")
    if args.precision not in ("auto", "bf16", "fp32"):
        parser.error(f"--precision must be auto, bf16 or fp32, got {args.precision!r}")
    return args


def output_paths(out: str | Path) -> dict[str, Path]:
    """Files of a run: ``checkpoint``, ``args``, ``metrics``, ``recon`` (PNG) and ``state``
    (resumable training state), all beside ``out``."""
    ckpt = Path(out)
    stem = ckpt.with_suffix("") if ckpt.suffix == ".safetensors" else ckpt
    return {
        "checkpoint": ckpt,
        "args": Path(f"{stem}.args.json"),
        "metrics": Path(f"{stem}.metrics.json"),
        "recon": Path(f"{stem}.recon.png"),
        "state": Path(f"{stem}.train.pt"),
    }


# ----------------------------------------------------------------------------------- data
def make_batch(
    samples: Sequence[Any], cameras: dict[str, dict], decoder_hw: tuple[int, int]
) -> dict[str, Any]:
    """Sample fields -> the VAE batch (:data:`~services.perception.model.VAE_BATCH_KEYS`), plus
    ``steer`` (the current expert steering, for the repeat baseline) and ``image_small`` (the
    current frame at the decoder size).

    Args:
        samples: :class:`clients.harness.dataset.Sample` with images.
        cameras: episode name -> camera dict (the manifest's ``camera`` entry).
        decoder_hw: ``(h, w)`` of the reconstructed frame.
    """
    import torch
    import torch.nn.functional as F

    from services.perception.oft import CameraBatch
    from services.perception.waypoints import waypoints_to_vehicle

    if any(s.image is None or s.next_image is None for s in samples):
        raise ValueError("perception training needs images (the data set was collected with --no-images)")
    image = torch.from_numpy(np.stack([s.image for s in samples])).permute(0, 3, 1, 2).float() / 255.0
    nxt = torch.from_numpy(np.stack([s.next_image for s in samples])).permute(0, 3, 1, 2).float() / 255.0
    ego = np.stack([s.ego_state for s in samples]).astype(np.float64)
    wp = np.stack([s.waypoints_xy_m for s in samples]).astype(np.float64)
    wp_vehicle = waypoints_to_vehicle(wp, ego[:, :2], ego[:, 3]).float()
    return {
        "image": image,
        "camera": CameraBatch.from_infos([cameras[s.episode] for s in samples]),
        "waypoints_vehicle": wp_vehicle,
        "next_image": F.interpolate(nxt, size=decoder_hw, mode="area"),
        "next_speed_mps": torch.tensor([s.next_speed_mps for s in samples], dtype=torch.float32),
        "next_steer": torch.tensor([float(s.next_expert_control[2]) for s in samples], dtype=torch.float32),
        "speed_mps": torch.tensor([float(s.ego_state[2]) for s in samples], dtype=torch.float32),
        "target_speed_mps": torch.tensor([float(s.target_speed_mps) for s in samples], dtype=torch.float32),
        "last_control": torch.from_numpy(np.stack([s.last_control for s in samples]).astype(np.float32)),
        "ego_history": torch.from_numpy(np.stack([s.history for s in samples]).astype(np.float64)),
        "steer": torch.tensor([float(s.expert_control[2]) for s in samples], dtype=torch.float32),
        "image_small": F.interpolate(image, size=decoder_hw, mode="area"),
    }


def context_batch(model: Any, samples: Sequence[Any]) -> Any:
    """The raw dynamics contexts ``q`` ``(B, context_dim)`` of :class:`Sample` s (images not needed)."""
    import torch

    from services.perception.waypoints import waypoints_to_vehicle

    ego = np.stack([s.ego_state for s in samples]).astype(np.float64)
    wp = np.stack([s.waypoints_xy_m for s in samples]).astype(np.float64)
    return model.dynamics_context(
        waypoints_to_vehicle(wp, ego[:, :2], ego[:, 3]).float(),
        torch.tensor(ego[:, 2], dtype=torch.float32),
        torch.tensor([s.target_speed_mps for s in samples], dtype=torch.float32),
        torch.from_numpy(np.stack([s.last_control for s in samples]).astype(np.float32)),
        torch.from_numpy(np.stack([s.history for s in samples]).astype(np.float64)),
    )


def thinned_stride(data: str, episodes: list[str], stride: int, limit: int | None) -> tuple[int, int]:
    """``(stride', total)``: the step stride that takes about ``limit`` horizon-1 samples from
    ``episodes``, evenly from every episode (at least ``stride``; ``limit=None``: ``stride``),
    and the number of horizon-1 steps they have. A cap must not mean "the first few episodes"."""
    from clients.harness.dataset import read_manifest

    steps = {e["name"]: int(e.get("steps", 0)) for e in read_manifest(data)["episodes"]}
    total = sum(max(steps.get(name, 0) - 1, 0) for name in episodes)
    if limit is None:
        return stride, total
    return max(stride, math.ceil(total / max(limit, 1))), total


def context_chunks(model: Any, samples: Iterable[Any], size: int = 1024) -> Iterator[tuple[list[Any], Any]]:
    """``(chunk, q)`` for consecutive chunks of up to ``size`` samples: the samples and their raw
    dynamics contexts (:func:`context_batch`)."""
    it = iter(samples)
    while chunk := list(itertools.islice(it, size)):
        yield chunk, context_batch(model, chunk)


def context_statistics(
    model: Any, data: str, episodes: list[str], stride: int = 1, max_samples: int = 50_000
) -> tuple[Any, Any]:
    """Per-feature mean and standard deviation of the decoder's dynamics context ``q``
    (:meth:`~services.perception.model.PerceptionNet.dynamics_context`) over the steps of
    ``episodes`` (no images are read; every episode thinned evenly to about ``max_samples``)."""
    import torch

    from clients.harness.dataset import iter_samples

    stride, _ = thinned_stride(data, episodes, stride, max_samples)
    samples = iter_samples(data, episodes, horizon=1, history=SAMPLE_HISTORY, images=False, stride=stride)
    rows = [q for _, q in context_chunks(model, samples)]
    if not rows:
        raise ValueError(f"no samples in episodes {episodes} of {data}")
    q = torch.cat(rows)
    return q.mean(0), q.std(0, unbiased=False)


def _mixed_samples(args: Args, episodes: list[str], rng: np.random.Generator) -> Iterator[Any]:
    """One epoch of horizon-1 training samples interleaved across ``args.mix_episodes`` episodes
    (:func:`clients.harness.dataset.iter_interleaved`; the order comes from ``rng``)."""
    from clients.harness.dataset import iter_interleaved

    return iter_interleaved(
        args.data,
        episodes,
        rng,
        mix_episodes=args.mix_episodes,
        horizon=1,
        history=SAMPLE_HISTORY,
        stride=args.stride,
    )


def _training_batches(args: Args, episodes: list[str], rng: np.random.Generator) -> Iterator[list[Any]]:
    """Endless lists of ``batch_size`` samples: epochs of :func:`_mixed_samples` through a shuffle
    buffer of ``shuffle_buffer`` samples (:func:`training.batches.shuffle_buffer_batches`)."""
    from training.batches import shuffle_buffer_batches

    return shuffle_buffer_batches(
        lambda: _mixed_samples(args, episodes, rng),
        args.shuffle_buffer,
        args.batch_size,
        rng,
        f"no training samples in {args.data} (episodes {episodes})",
    )


def training_precision(requested: str, device: str) -> str:
    """``"bf16"`` or ``"fp32"`` for ``--precision`` (``auto``: bf16 on CUDA and on CPUs with
    native bf16 matrix instructions, see :func:`services.perception.inference.cpu_bf16_support`)."""
    if requested != "auto":
        return requested
    if device.startswith("cuda"):
        return "bf16"
    from services.perception.inference import cpu_bf16_support

    return "bf16" if cpu_bf16_support()[0] else "fp32"


def _config_and_state(args: Args, state_path: Path) -> tuple[Any, dict[str, Any] | None]:
    """The network's configuration and, with ``--resume`` and a state on disk, that state (whose
    configuration wins); else ``PerceptionConfig(**--config-json)`` with ``--pretrained``."""
    import torch

    from services.perception.model import PerceptionConfig

    overrides = json.loads(args.config_json) if args.config_json else {}
    if not isinstance(overrides, dict):
        raise ValueError("--config-json must be a JSON object")
    if args.pretrained:
        overrides["pretrained_path"] = args.pretrained
    state = None
    if args.resume and state_path.exists():
        state = torch.load(state_path, map_location="cpu", weights_only=True)
        config = PerceptionConfig.from_dict(json.loads(state["config"]))
        print(f"dgp train perception: resuming {state_path} at step {int(state['step'])}", file=sys.stderr)
    else:
        if args.resume:
            print(f"dgp train perception: no {state_path}; starting from scratch", file=sys.stderr)
        config = PerceptionConfig(**overrides)
    if config.context_history + 1 > SAMPLE_HISTORY:
        raise ValueError(f"context_history must be <= {SAMPLE_HISTORY - 1}, got {config.context_history}")
    return config, state


def _optimise(
    model: Any,
    opt: Any,
    config: Any,
    args: Args,
    batches: Iterator[list[Any]],
    cameras: dict[str, Any],
    start_step: int,
    losses: list[float],
    state_path: Path,
) -> tuple[dict[str, float], dict[str, float], float, str]:
    """Steps ``start_step .. args.steps`` of the VAE objective (bf16 autocast where the CPU or GPU
    has it), the resumable state every ``checkpoint_every`` steps and at the end. A fixed probe
    batch (the stream's first) is scored before and after. Returns ``(probe_initial,
    probe_final, train_seconds, precision)``; ``losses`` grows in place."""
    import torch

    from services.perception.model import VAE_BATCH_KEYS

    precision = training_precision(args.precision, args.device)
    amp_device = "cuda" if args.device.startswith("cuda") else "cpu"
    print(f"dgp train perception: {precision} on {args.device}", file=sys.stderr)
    gen = torch.Generator().manual_seed(args.seed + start_step)
    decoder_hw = (config.decoder_height_px, config.decoder_width_px)
    keys = VAE_BATCH_KEYS
    probe = make_batch(next(batches), cameras, decoder_hw)
    probe = to_device({k: probe[k] for k in keys}, args.device)
    probe_initial = _probe_loss(model, probe, args.seed)
    bar = _progress(range(start_step, args.steps), args, start_step)
    t0 = time.perf_counter()
    model.train()
    for step in bar:
        batch = to_device(make_batch(next(batches), cameras, decoder_hw), args.device)
        for group in opt.param_groups:
            group["lr"] = warmup_cosine_lr(args.lr, step, args.steps, args.warmup_steps)
        with torch.autocast(amp_device, dtype=torch.bfloat16, enabled=precision == "bf16"):
            terms = model.vae_loss({k: batch[k] for k in keys}, generator=gen)
        opt.zero_grad(set_to_none=True)
        terms["loss"].backward()
        if args.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), args.grad_clip)
        opt.step()
        loss = float(terms["loss"].detach())
        if not math.isfinite(loss):
            raise FloatingPointError(f"training loss is {loss} at step {step}")
        losses.append(loss)
        if hasattr(bar, "set_postfix"):
            bar.set_postfix(loss=f"{loss:.4f}", recon=f"{float(terms['recon'].detach()):.4f}")
        done = step + 1
        if args.checkpoint_every > 0 and done % args.checkpoint_every == 0 and done < args.steps:
            _save_state(state_path, model, opt, config, done, losses)
    train_seconds = time.perf_counter() - t0
    probe_final = _probe_loss(model, probe, args.seed)
    _save_state(state_path, model, opt, config, args.steps, losses)
    return probe_initial, probe_final, train_seconds, precision


def train(args: Args) -> dict[str, Any]:
    """Run the pre-training described in the module docstring; returns the metrics dict."""
    import torch

    from clients.harness.dataset import read_manifest, split_episodes
    from services.perception.model import PerceptionNet

    if args.threads > 0:
        torch.set_num_threads(args.threads)
    paths = output_paths(args.out)
    manifest = read_manifest(args.data)
    cameras = {e["name"]: e["camera"] for e in manifest["episodes"]}
    train_eps, held_out = split_episodes(manifest, args.holdout_fraction, args.seed)
    if not held_out:
        raise ValueError("need at least two episodes (one is held out for the metrics)")
    config, state = _config_and_state(args, paths["state"])
    torch.manual_seed(args.seed)
    model = PerceptionNet(config, load_pretrained=state is None).to(args.device)
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    start_step, losses = 0, []
    if state is not None:
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        start_step, losses = int(state["step"]), [float(x) for x in state["losses"].tolist()]
    else:
        model.set_context_normalisation(*context_statistics(model, args.data, train_eps, args.stride))
    paths["args"].parent.mkdir(parents=True, exist_ok=True)
    write_json(paths["args"], dataclasses.asdict(args))

    batches = _training_batches(args, train_eps, np.random.default_rng(args.seed + start_step))
    probe_initial, probe_final, train_seconds, precision = _optimise(
        model, opt, config, args, batches, cameras, start_step, losses, paths["state"]
    )

    model.eval()
    metrics = evaluate(model.cpu().float(), args, held_out, cameras, paths["recon"])
    window = max(1, min(20, len(losses) // 5))
    metrics.update(
        steps=args.steps,
        train_episodes=train_eps,
        held_out_episodes=held_out,
        train_loss_first=float(np.mean(losses[:window])),
        train_loss_last=float(np.mean(losses[-window:])),
        train_loss_window=window,
        probe_initial=probe_initial,
        probe_final=probe_final,
        train_seconds_this_run=train_seconds,
        training_precision=precision,
        device=args.device,
    )
    version = model.save(paths["checkpoint"], half=args.half)
    metrics["model_version"] = version
    metrics["checkpoint"] = str(paths["checkpoint"])
    write_json(paths["metrics"], metrics)
    return metrics


def _probe_loss(model: Any, batch: dict[str, Any], seed: int) -> dict[str, float]:
    """The training objective on one fixed batch with fixed VAE noise, in training mode (batch
    statistics) but leaving the batch-norm running statistics untouched: comparable before and
    after training. Returns every term (``loss``, ``recon``, ``speed``, ``steer``, ``kl``), reported
    as ``probe_initial`` / ``probe_final``."""
    import torch

    saved = {name: b.clone() for name, b in model.named_buffers()}
    was_training = model.training
    model.train()
    try:
        with torch.no_grad():
            terms = model.vae_loss(batch, generator=torch.Generator().manual_seed(seed))
    finally:
        with torch.no_grad():
            for name, b in model.named_buffers():
                b.copy_(saved[name])
        model.train(was_training)
    return {name: float(value) for name, value in terms.items()}


def _progress(steps: range, args: Args, start: int) -> Any:
    if args.quiet:
        return steps
    from tqdm import tqdm

    return tqdm(steps, total=args.steps, initial=start, desc="perception", unit="step", dynamic_ncols=True)


def _save_state(path: Path, model: Any, opt: Any, config: Any, step: int, losses: list[float]) -> None:
    """Resumable state, written atomically (tensors and plain containers only: loads with
    ``weights_only=True``)."""
    import torch

    from training.artefacts import save_torch_state

    state = {
        "model": model.state_dict(),
        "optimizer": opt.state_dict(),
        "config": json.dumps(config.to_dict(), sort_keys=True),
        "step": step,
        "losses": torch.tensor(losses, dtype=torch.float64),
    }
    save_torch_state(path, state)


def evaluate(
    model: Any, args: Args, episodes: list[str], cameras: dict[str, dict], recon_png: Path | None = None
) -> dict[str, Any]:
    """Held-out metrics (see the module docstring) over ``episodes`` (at most about
    ``args.eval_max_samples``, taken evenly from every episode by a coarser step stride), in
    batches of ``args.batch_size``; writes the reconstruction grid (examples spread over the
    evaluated samples) to ``recon_png`` if given."""
    import torch

    from clients.harness.dataset import iter_samples

    cfg = model.config
    decoder_hw = (cfg.decoder_height_px, cfg.decoder_width_px)
    sums = dict(speed=0.0, speed_repeat=0.0, steer=0.0, steer_repeat=0.0, recon=0.0, recon_repeat=0.0)
    n = 0
    examples: list[tuple[Any, Any, Any]] = []
    pending: list[Any] = []

    def flush() -> None:
        nonlocal n
        batch = make_batch(pending, cameras, decoder_hw)
        with torch.inference_mode():
            params = model.encode(
                batch["image"],
                batch["camera"],
                batch["waypoints_vehicle"],
                batch["speed_mps"],
                batch["target_speed_mps"],
            )
            context = model.batch_context(batch)
            out = model.decode(params.mean, context)
        target = batch["next_image"]
        sums["speed"] += float((out.speed_mps - batch["next_speed_mps"]).abs().sum())
        sums["speed_repeat"] += float((batch["speed_mps"] - batch["next_speed_mps"]).abs().sum())
        sums["steer"] += float((out.steer - batch["next_steer"]).abs().sum())
        sums["steer_repeat"] += float((batch["steer"] - batch["next_steer"]).abs().sum())
        sums["recon"] += float((out.image.float() - target).square().mean(dim=(1, 2, 3)).sum())
        sums["recon_repeat"] += float((batch["image_small"] - target).square().mean(dim=(1, 2, 3)).sum())
        for i in range(len(pending)):
            if len(examples) < args.recon_examples and (n + i) % spacing == 0:
                examples.append((batch["image_small"][i], target[i], out.image[i].float()))
        n += len(pending)
        pending.clear()

    limit = args.eval_max_samples if args.eval_max_samples > 0 else None
    stride, total = thinned_stride(args.data, episodes, args.stride, limit)
    spacing = max(1, min(limit or total, total // max(stride, 1)) // max(1, args.recon_examples))
    for s in iter_samples(args.data, episodes, horizon=1, history=SAMPLE_HISTORY, stride=stride):
        pending.append(s)
        if len(pending) == args.batch_size:
            flush()
        if limit is not None and n + len(pending) >= limit:
            break
    if pending:
        flush()
    if n == 0:
        raise ValueError(f"no held-out samples in episodes {episodes}")
    if recon_png is not None and examples:
        _write_recon_grid(recon_png, examples)
    return {
        "held_out_samples": n,
        "speed_mae_mps": sums["speed"] / n,
        "speed_mae_repeat_mps": sums["speed_repeat"] / n,
        "steer_mae": sums["steer"] / n,
        "steer_mae_repeat": sums["steer_repeat"] / n,
        "recon_mse": sums["recon"] / n,
        "recon_mse_repeat": sums["recon_repeat"] / n,
    }


def _write_recon_grid(path: Path, examples: list[tuple[Any, Any, Any]]) -> None:
    """PNG grid, one column per example; rows input / true next / reconstructed next (2 px gaps)."""
    from PIL import Image

    rows = []
    for r in range(3):
        tiles = [
            (ex[r].clamp(0, 1).permute(1, 2, 0).numpy() * 255.0).round().astype(np.uint8) for ex in examples
        ]
        h = tiles[0].shape[0]
        gap = np.full((h, 2, 3), 255, np.uint8)
        rows.append(np.concatenate([t for tile in tiles for t in (tile, gap)][:-1], axis=1))
    gap_row = np.full((2, rows[0].shape[1], 3), 255, np.uint8)
    grid = np.concatenate([rows[0], gap_row, rows[1], gap_row, rows[2]], axis=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(grid).save(path)


def main(argv: Sequence[str] | None = None) -> int:
    """``dgp train perception [flags]``; returns the exit status."""
    args = parse_args(argv)
    try:
        metrics = train(args)
    except (ValueError, FloatingPointError, OSError) as exc:
        print(f"dgp train perception: {exc}", file=sys.stderr)
        return 1
    print(json.dumps({k: v for k, v in metrics.items() if not isinstance(v, list)}, indent=2, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
