"""``dgp train perception-decoder``: stage 2 of the perception pre-training (docs/design.md §1.1).

Stage 1 (``dgp train perception``) trains the whole VAE end to end, ~1 s per batch of 16 on a
2-core CPU: the decoder's next-speed and next-steering heads see only a few ten thousand
samples in that budget, too few to fit the centimetre-precise route geometry the steering
depends on. Stage 2 keeps the **encoder** (everything that makes the embedding ``m``) of a
stage-1 checkpoint (``--init``) fixed and refits the **decoder** ``p(x' | z, q)`` on cached
posteriors:

1. every ``--stride``-th training frame (and an evenly thinned held-out set) goes once through
   the frozen encoder in eval mode (``--precision``): ``mu``, ``log sigma^2``, the raw dynamics
   context ``q`` and the targets (next frame at the decoder size as uint8, next speed, next
   steering) are cached in ``<out stem>.decoder-cache.pt`` (reused when the init checkpoint, data,
   split and stride match);
2. ``q``'s standardisation is set from the cached training contexts;
3. the decoder is trained for ``--steps`` AdamW steps of ``--batch-size`` cached samples on
   :meth:`PerceptionNet.decoder_loss` with ``z = mu + sigma * eps`` (the VAE objective; its KL
   term is constant here). Tensors of the init's decoder whose names and shapes still fit are
   kept; the others start fresh;
4. the checkpoint is written and **loaded back** (float16 weights when ``--half``), and the held-out
   metrics of ``dgp train perception`` (:func:`training.perception.evaluate`: fp32, from the
   images, posterior mean) are computed on it. The held-out metrics of the cache (the encoder's
   ``--precision``) are logged every ``--eval-every`` steps as a curve; the final weights are
   the last step's, not a choice by held-out score.

The encoder tensors, and so the embedding ``m`` and the goal flow trained on it, are unchanged
(the metrics record ``encoder_unchanged``), but the model version changes with the decoder.

Example::

    dgp train perception-decoder --data data/town01 --init models/perception.safetensors \\
        --out models/perception.safetensors --steps 20000
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from training.artefacts import write_json
from training.cli import dataclass_parser
from training.schedule import warmup_cosine_lr

__all__ = ["Args", "parse_args", "load_encoder", "build_cache", "train", "main"]

_CACHE_FORMAT = 1
_ENCODER_PREFIXES = ("decoder.", "context_mean", "context_std")
"""State-dict names that are *not* the encoder."""


@dataclass
class Args:
    """Command line of ``dgp train perception-decoder`` (each field is ``--field-name``)."""

    data: str = ""
    """data set folder written by ``dgp collect`` (required)"""
    init: str = "models/perception.safetensors"
    """perception checkpoint (format 2 to 4) whose encoder is kept"""
    out: str = "models/perception.safetensors"
    """inference checkpoint to write; args/metrics/recon/cache files go beside it"""
    steps: int = 20000
    """decoder optimiser steps"""
    batch_size: int = 256
    """cached samples per step"""
    image_batch: int = 32
    """of those, samples whose next frame is decoded for the frame term (the costly part)"""
    lr: float = 1e-3
    """AdamW peak learning rate (warm-up, then cosine decay to 10 %)"""
    warmup_steps: int = 200
    """learning-rate warm-up steps"""
    weight_decay: float = 1e-4
    """AdamW weight decay"""
    holdout_fraction: float = 0.2
    """fraction of the episodes held out (must match stage 1's split to keep it honest)"""
    seed: int = 0
    """seed of the split (as in stage 1), the sampling and the VAE noise"""
    stride: int = 2
    """cache every stride-th training frame"""
    encode_batch: int = 32
    """frames per encoder pass while caching"""
    eval_max_samples: int = 3000
    """held-out samples (every held-out episode thinned evenly)"""
    eval_every: int = 2000
    """steps between held-out evaluations on the cache (0 = only at the end)"""
    recon_examples: int = 6
    """columns of the reconstruction PNG"""
    config_json: str = ""
    """JSON object of decoder-side PerceptionConfig overrides, e.g. '{"dynamics_hidden": 512}'"""
    threads: int = 0
    """torch threads (0 = torch's default)"""
    precision: str = "auto"
    """encoder compute while caching: "bf16", "fp32" or "auto" (as dgp train perception)"""
    device: str = "cpu"
    """torch device, e.g. cpu or cuda"""
    half: bool = True
    """store the checkpoint's weights as float16 (loaded as float32)"""
    quiet: bool = False
    """no progress bars"""


_DECODER_CONFIG_KEYS = frozenset(
    {
        "decoder_channels",
        "context_headings",
        "context_history",
        "context_route_points",
        "context_curvatures",
        "dynamics_hidden",
        "speed_delta_scale_mps",
        "steer_scale",
        "state_recon_scale_mps",
        "kl_beta",
        "speed_weight",
        "steer_weight",
        "state_weight",
    }
)


def parse_args(argv: Sequence[str] | None = None) -> Args:
    """:class:`Args` from the command line."""
    parser = dataclass_parser(
        Args,
        "dgp train perception-decoder",
        "Stage 2 of perception pre-training: refit the VAE decoder on a frozen encoder's cached posteriors.",
    )
    args = Args(**vars(parser.parse_args(argv)))
    if not args.data:
        parser.error("--data DIR is required")
    if min(args.steps, args.batch_size, args.image_batch, args.stride, args.encode_batch) < 1:
        parser.error("--steps, --batch-size, --image-batch, --stride and --encode-batch must be >= 1")
    if not 0.0 <= args.holdout_fraction < 1.0:
        parser.error("--holdout-fraction must be in [0, 1)")
    if args.precision not in ("auto", "bf16", "fp32"):
        parser.error(f"--precision must be auto, bf16 or fp32, got {args.precision!r}")
    return args


def output_paths(out: str | Path) -> dict[str, Path]:
    """Stage 1's files (:func:`training.perception.output_paths`) plus ``cache``."""
    from training.perception import output_paths as stage1_paths

    paths = stage1_paths(out)
    paths["cache"] = Path(str(paths["state"]).removesuffix(".train.pt") + ".decoder-cache.pt")
    return paths


# ------------------------------------------------------------------------------- encoder
def load_encoder(path: str | Path, overrides: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
    """A :class:`PerceptionNet` with the encoder of the checkpoint at ``path`` (format 2 to 4,
    content hash verified) and ``overrides`` (decoder-side config keys only) applied.

    Decoder tensors are copied where name and shape still fit. Returns the model (eval mode)
    and ``{"init_model_version", "kept_decoder", "new_decoder"}`` (tensor names)."""
    from safetensors import safe_open

    from services.perception.model import CHECKPOINT_FORMAT, PerceptionConfig, PerceptionNet
    from services.runtime import checkpoints

    overrides = dict(overrides or {})
    bad = set(overrides) - _DECODER_CONFIG_KEYS
    if bad:
        raise ValueError(f"only decoder-side config keys may change in stage 2, not {sorted(bad)}")
    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata() or {}
    version = meta.get("format_version")
    if meta.get("format") != CHECKPOINT_FORMAT or version not in ("2", "3", "4"):
        raise ValueError(
            f"{path}: not a perception checkpoint of format 2 to 4 ({meta.get('format')!r} {version!r})"
        )
    info = checkpoints.read_checkpoint_metadata(
        path, format=CHECKPOINT_FORMAT, format_version=version, kind="perception"
    )
    tensors = checkpoints.load_checkpoint_tensors(path, info, prefix="perception")
    known = {f.name for f in dataclasses.fields(PerceptionConfig)}
    config = PerceptionConfig(**({k: v for k, v in info["config"].items() if k in known} | overrides))
    model = PerceptionNet(config, load_pretrained=False)
    own = model.state_dict()
    encoder = {k for k in own if not k.startswith(_ENCODER_PREFIXES)}
    missing = sorted(encoder - set(tensors))
    if missing:
        raise ValueError(f"{path}: encoder tensors missing: {missing[:5]}")
    load, kept, new = {}, [], []
    for name, ref in own.items():
        t = tensors.get(name)
        if name in encoder:
            if t is None or t.shape != ref.shape:
                raise ValueError(f"{path}: encoder tensor {name} does not fit {tuple(ref.shape)}")
            load[name] = t.to(ref.dtype)
        elif name.startswith("decoder.") and t is not None and t.shape == ref.shape:
            load[name] = t.to(ref.dtype)
            kept.append(name)
        else:
            load[name] = ref
            if name.startswith("decoder."):
                new.append(name)
    model.load_state_dict(load)
    return model.eval(), {
        "init_model_version": info["model_version"],
        "kept_decoder": kept,
        "new_decoder": new,
    }


def encoder_digest(model: Any) -> str:
    """``encoder-<sha256[:12]>`` (:func:`services.runtime.checkpoints.content_version`) over the
    encoder's tensors (every state-dict entry outside the decoder) as float32, so a float16 copy
    of the same weights has the same digest: shows that stage 2 leaves them unchanged."""
    from services.runtime import checkpoints

    tensors = {
        name: t.float() if t.is_floating_point() else t
        for name, t in checkpoints.state_tensors(model).items()
        if not name.startswith(_ENCODER_PREFIXES)
    }
    return checkpoints.content_version("encoder", {}, tensors)


# --------------------------------------------------------------------------------- cache
def _encode_samples(
    model: Any, samples: list[Any], cameras: dict, precision: str, device: str
) -> dict[str, Any]:
    """One encoder pass over ``samples``: posterior, raw context and targets (CPU)."""
    import torch

    from training.artefacts import to_device
    from training.perception import make_batch

    cfg = model.config
    batch = make_batch(samples, cameras, (cfg.decoder_height_px, cfg.decoder_width_px))
    context = model.batch_context(batch)
    dev = to_device(batch, device)
    amp = "cuda" if device.startswith("cuda") else "cpu"
    with torch.inference_mode(), torch.autocast(amp, dtype=torch.bfloat16, enabled=precision == "bf16"):
        params = model.encode(
            dev["image"], dev["camera"], dev["waypoints_vehicle"], dev["speed_mps"], dev["target_speed_mps"]
        )
    to_u8 = lambda x: (x.clamp(0, 1) * 255.0).round().to(torch.uint8)  # noqa: E731
    out = {
        "mean": params.mean.float().cpu(),
        "log_var": params.log_var.float().cpu(),
        "context": context,
        "next_image": to_u8(batch["next_image"]),
        "next_speed_mps": batch["next_speed_mps"],
        "next_steer": batch["next_steer"],
        "speed_mps": batch["speed_mps"],
        "steer": batch["steer"],
    }
    return out


def _cache_split(
    model: Any,
    args: Args,
    episodes: list[str],
    cameras: dict,
    stride: int,
    limit: int | None,
    precision: str,
    desc: str,
) -> dict[str, Any]:
    from clients.harness.dataset import iter_samples
    from training.perception import SAMPLE_HISTORY

    parts: list[dict[str, Any]] = []
    pending: list[Any] = []
    bar = None if args.quiet else _tqdm(desc)
    n = 0
    for s in iter_samples(args.data, episodes, horizon=1, history=SAMPLE_HISTORY, stride=stride):
        pending.append(s)
        if len(pending) == args.encode_batch:
            parts.append(_encode_samples(model, pending, cameras, precision, args.device))
            n += len(pending)
            pending = []
            if bar is not None:
                bar.update(args.encode_batch)
        if limit is not None and n + len(pending) >= limit:
            break
    if pending:
        parts.append(_encode_samples(model, pending, cameras, precision, args.device))
    if bar is not None:
        bar.close()
    if not parts:
        raise ValueError(f"no samples in episodes {episodes} of {args.data}")
    import torch

    return {k: torch.cat([p[k] for p in parts]) for k in parts[0]}


def _tqdm(desc: str) -> Any:
    from tqdm import tqdm

    return tqdm(desc=desc, unit="frame", dynamic_ncols=True)


def build_cache(
    model: Any,
    args: Args,
    train_eps: list[str],
    held_out: list[str],
    cameras: dict,
    precision: str,
    key: dict[str, Any],
) -> dict[str, Any]:
    """The ``{"key", "train", "held_out"}`` cache (see the module docstring); read from
    ``<out stem>.decoder-cache.pt`` when its key matches, else computed and written there."""
    import torch

    from training.artefacts import save_torch_state
    from training.perception import thinned_stride

    path = output_paths(args.out)["cache"]
    limit = args.eval_max_samples if args.eval_max_samples > 0 else None
    eval_stride, _ = thinned_stride(args.data, held_out, args.stride, limit)
    if path.exists():
        cached = torch.load(path, map_location="cpu", weights_only=True)
        old = json.loads(cached.get("key", "{}"))
        if old == key:
            print(f"dgp train perception-decoder: using the cache {path}", file=sys.stderr)
            return cached
        if {k: v for k, v in old.items() if k != "context"} == {
            k: v for k, v in key.items() if k != "context"
        }:
            # same posteriors, another context layout: recompute q only (no images are read)
            print(f"dgp train perception-decoder: {path}: recomputing the contexts", file=sys.stderr)
            for part, eps, stride, cap in (
                ("train", train_eps, args.stride, None),
                ("held_out", held_out, eval_stride, limit),
            ):
                cached[part]["context"] = _recompute_contexts(model, args, eps, stride, cap, cached[part])
            cached["key"] = json.dumps(key, sort_keys=True)
            save_torch_state(path, cached)
            return cached
        print(f"dgp train perception-decoder: {path} is for other inputs; recomputing", file=sys.stderr)
    cache = {
        "key": json.dumps(key, sort_keys=True),
        "train": _cache_split(model, args, train_eps, cameras, args.stride, None, precision, "encode train"),
        "held_out": _cache_split(
            model, args, held_out, cameras, eval_stride, limit, precision, "encode held-out"
        ),
    }
    save_torch_state(path, cache)
    return cache


def _recompute_contexts(
    model: Any, args: Args, episodes: list[str], stride: int, limit: int | None, part: dict[str, Any]
) -> Any:
    """The raw contexts ``q`` of the samples of a cached split, in the cache's order (the same
    iteration as :func:`_cache_split`, without images); ``ValueError`` if they do not line up
    with the cached targets."""
    import itertools

    import torch

    from clients.harness.dataset import iter_samples
    from training.perception import SAMPLE_HISTORY, context_chunks

    samples = iter_samples(
        args.data, episodes, horizon=1, history=SAMPLE_HISTORY, images=False, stride=stride
    )
    if limit is not None:
        samples = itertools.islice(samples, limit)
    rows, steer = [], []
    for chunk, q in context_chunks(model, samples):
        rows.append(q)
        steer.extend(float(s.next_expert_control[2]) for s in chunk)
    q = torch.cat(rows) if rows else torch.zeros(0, model.config.context_dim)
    if q.shape[0] != part["next_steer"].shape[0] or not torch.equal(
        torch.tensor(steer, dtype=part["next_steer"].dtype), part["next_steer"]
    ):
        raise ValueError("the cached samples do not line up with the data set; delete the cache file")
    return q


# --------------------------------------------------------------------------------- train
def _cached_metrics(model: Any, part: dict[str, Any], batch_size: int = 512) -> dict[str, float]:
    """Held-out MAEs / MSE of the decoder at the cached posterior means, beside the repeat baselines."""
    import torch

    n = part["mean"].shape[0]
    sums = dict(speed=0.0, steer=0.0, recon=0.0)
    with torch.inference_mode():
        for i in range(0, n, batch_size):
            sl = slice(i, i + batch_size)
            out = model.decode(part["mean"][sl], part["context"][sl])
            sums["speed"] += float((out.speed_mps - part["next_speed_mps"][sl]).abs().sum())
            sums["steer"] += float((out.steer - part["next_steer"][sl]).abs().sum())
            target = part["next_image"][sl].float() / 255.0
            sums["recon"] += float((out.image.float() - target).square().mean(dim=(1, 2, 3)).sum())
    return {
        "speed_mae_mps": sums["speed"] / n,
        "speed_mae_repeat_mps": float((part["speed_mps"] - part["next_speed_mps"]).abs().mean()),
        "steer_mae": sums["steer"] / n,
        "steer_mae_repeat": float((part["steer"] - part["next_steer"]).abs().mean()),
        "recon_mse": sums["recon"] / n,
    }


def train(args: Args) -> dict[str, Any]:
    """Run stage 2 (module docstring); returns the metrics dict."""
    import torch

    if args.threads > 0:
        torch.set_num_threads(args.threads)
    paths = output_paths(args.out)
    inputs = _load_inputs(args)
    key = _cache_key(args, inputs)
    t0 = time.perf_counter()
    cache = build_cache(
        inputs.model, args, inputs.train_eps, inputs.held_out, inputs.cameras, inputs.precision, key
    )
    cache_seconds = time.perf_counter() - t0
    tr, ho = cache["train"], cache["held_out"]
    model = inputs.model.cpu().float()
    q = tr["context"]
    model.set_context_normalisation(q.mean(0), q.std(0, unbiased=False))
    paths["args"].parent.mkdir(parents=True, exist_ok=True)
    write_json(paths["args"], dataclasses.asdict(args))
    fit = _fit_decoder(model, args, tr, ho)
    metrics = _shipped_metrics(model, args, paths, inputs, tr["mean"].shape[0], fit, cache_seconds)
    write_json(paths["metrics"], metrics)
    return metrics


@dataclass
class _Inputs:
    """Stage 2's inputs: the frozen encoder (on ``--device``), its provenance and the episode split."""

    model: Any
    init: dict[str, Any]
    """:func:`load_encoder`'s ``{"init_model_version", "kept_decoder", "new_decoder"}``"""
    digest: str
    """:func:`encoder_digest` of the encoder as loaded"""
    precision: str
    """the encoder's compute while caching ("bf16" or "fp32")"""
    cameras: dict
    train_eps: list[str]
    held_out: list[str]


def _load_inputs(args: Args) -> _Inputs:
    """The episode split of ``--data`` and the encoder of ``--init`` with ``--config-json`` applied
    (``ValueError`` for a bad override, fewer than two episodes or too long a context history)."""
    from clients.harness.dataset import read_manifest, split_episodes
    from training.perception import SAMPLE_HISTORY, training_precision

    overrides = json.loads(args.config_json) if args.config_json else {}
    if not isinstance(overrides, dict):
        raise ValueError("--config-json must be a JSON object")
    manifest = read_manifest(args.data)
    cameras = {e["name"]: e["camera"] for e in manifest["episodes"]}
    train_eps, held_out = split_episodes(manifest, args.holdout_fraction, args.seed)
    if not held_out:
        raise ValueError("need at least two episodes (one is held out for the metrics)")
    model, init = load_encoder(args.init, overrides)
    if model.config.context_history + 1 > SAMPLE_HISTORY:
        raise ValueError(f"context_history must be <= {SAMPLE_HISTORY - 1}")
    model = model.to(args.device)
    digest = encoder_digest(model)
    precision = training_precision(args.precision, args.device)
    print(
        f"dgp train perception-decoder: encoder of {init['init_model_version']} ({precision})",
        file=sys.stderr,
    )
    return _Inputs(model, init, digest, precision, cameras, train_eps, held_out)


def _cache_key(args: Args, inputs: _Inputs) -> dict[str, Any]:
    """What the cached posteriors depend on (:func:`build_cache` reuses a cache of the same key)."""
    cfg = inputs.model.config
    return {
        "format": _CACHE_FORMAT,
        "encoder": inputs.digest,
        "data": str(Path(args.data).resolve()),
        "train": inputs.train_eps,
        "held_out": inputs.held_out,
        "stride": args.stride,
        "eval_max_samples": args.eval_max_samples,
        "precision": inputs.precision,
        "context": [
            cfg.context_headings,
            cfg.context_curvatures,
            cfg.context_history,
            cfg.context_route_points,
        ],
    }


@dataclass
class _DecoderFit:
    """What the decoder fit leaves: the cached held-out curve, the per-step losses and its duration."""

    curve: list[dict[str, float]]
    losses: list[float]
    seconds: float
    """wall-clock seconds of the optimiser steps"""


def _fit_decoder(model: Any, args: Args, tr: dict[str, Any], ho: dict[str, Any]) -> _DecoderFit:
    """``--steps`` AdamW steps of the decoder alone on the cached training samples ``tr``, with the
    cached held-out metrics of ``ho`` every ``--eval-every`` steps; leaves ``model`` in eval mode
    with every parameter trainable again."""
    import torch

    torch.manual_seed(args.seed)
    gen = torch.Generator().manual_seed(args.seed)
    decoder = model.decoder
    for p in model.parameters():
        p.requires_grad_(False)
    for p in decoder.parameters():
        p.requires_grad_(True)
    opt = torch.optim.AdamW(decoder.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    curve: list[dict[str, float]] = [{"step": 0, **_cached_metrics(model, ho)}]
    losses: list[float] = []
    bar = _step_bar(args)
    decoder.train()
    t1 = time.perf_counter()
    for step in bar:
        terms = _decoder_step(model, opt, args, tr, step, gen)
        loss = float(terms["loss"].detach())
        if not math.isfinite(loss):
            raise FloatingPointError(f"decoder loss is {loss} at step {step}")
        losses.append(loss)
        if hasattr(bar, "set_postfix") and step % 50 == 0:
            bar.set_postfix(loss=f"{loss:.4f}", steer=f"{float(terms['steer'].detach()):.3f}")
        done = step + 1
        if (args.eval_every > 0 and done % args.eval_every == 0) or done == args.steps:
            decoder.eval()
            curve.append({"step": done, **_cached_metrics(model, ho)})
            decoder.train()
    seconds = time.perf_counter() - t1
    model.eval()
    for p in model.parameters():
        p.requires_grad_(True)
    return _DecoderFit(curve, losses, seconds)


def _step_bar(args: Args) -> Any:
    """``range(args.steps)``, in a tqdm progress bar unless ``--quiet``."""
    bar: Any = range(args.steps)
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(bar, desc="decoder", unit="step", dynamic_ncols=True)
    return bar


def _decoder_step(
    model: Any, opt: Any, args: Args, tr: dict[str, Any], step: int, gen: Any
) -> dict[str, Any]:
    """One optimiser step on ``--batch-size`` cached samples drawn with ``gen`` at
    ``z = mu + sigma * eps`` (the first ``--image-batch`` with the frame term); returns the loss terms."""
    import torch

    from services.perception.model import VaeParams

    n = tr["mean"].shape[0]
    idx = torch.randint(0, n, (args.batch_size,), generator=gen)
    mu, lv = tr["mean"][idx], tr["log_var"][idx]
    z = mu + torch.exp(0.5 * lv) * torch.randn(mu.shape, generator=gen)
    batch = {k: tr[k][idx] for k in ("next_speed_mps", "next_steer")}
    batch["next_image"] = tr["next_image"][idx[: args.image_batch]]
    for group in opt.param_groups:
        group["lr"] = warmup_cosine_lr(args.lr, step, args.steps, args.warmup_steps)
    terms = model.decoder_loss(z, VaeParams(mu, lv), tr["context"][idx], batch, image_rows=args.image_batch)
    opt.zero_grad(set_to_none=True)
    terms["loss"].backward()
    opt.step()
    return terms


def _shipped_metrics(
    model: Any,
    args: Args,
    paths: dict[str, Path],
    inputs: _Inputs,
    train_samples: int,
    fit: _DecoderFit,
    cache_seconds: float,
) -> dict[str, Any]:
    """Write the checkpoint, load it back and return the held-out metrics of the written file
    (:func:`training.perception.evaluate`) with the run's facts."""
    from services.perception.model import PerceptionNet
    from training.perception import evaluate

    version = model.save(paths["checkpoint"], half=args.half)
    shipped = PerceptionNet.load(paths["checkpoint"])
    metrics = evaluate(shipped, _eval_args(args), inputs.held_out, inputs.cameras, paths["recon"])
    losses = fit.losses
    window = max(1, min(100, len(losses) // 5))
    metrics.update(
        stage=2,
        model_version=version,
        checkpoint=str(paths["checkpoint"]),
        init=inputs.init,
        encoder_digest=inputs.digest,
        encoder_unchanged=encoder_digest(shipped) == inputs.digest,
        train_episodes=inputs.train_eps,
        held_out_episodes=inputs.held_out,
        train_samples=train_samples,
        steps=args.steps,
        train_loss_first=float(np.mean(losses[:window])),
        train_loss_last=float(np.mean(losses[-window:])),
        cache_seconds=cache_seconds,
        train_seconds=fit.seconds,
        encoder_precision=inputs.precision,
        held_out_curve_cached=fit.curve,
    )
    return metrics


def _eval_args(args: Args) -> Any:
    """The fields :func:`training.perception.evaluate` reads, from stage 2's :class:`Args`."""
    from types import SimpleNamespace

    return SimpleNamespace(
        data=args.data,
        stride=args.stride,
        batch_size=16,
        eval_max_samples=args.eval_max_samples,
        recon_examples=args.recon_examples,
    )


def main(argv: Sequence[str] | None = None) -> int:
    """``dgp train perception-decoder [flags]``; returns the exit status."""
    args = parse_args(argv)
    try:
        metrics = train(args)
    except (ValueError, FloatingPointError, OSError) as exc:
        print(f"dgp train perception-decoder: {exc}", file=sys.stderr)
        return 1
    print(
        json.dumps(
            {k: v for k, v in metrics.items() if not isinstance(v, (list, dict))}, indent=2, sort_keys=True
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
