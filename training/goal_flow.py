r"""``dgp train goal-flow``: maximum-likelihood training of the conditional goal flow (docs/design.md §1.2).

One readable file, CleanRL style: the arguments are the :class:`Args` dataclass (argparse
flags of the same names), saved as JSON beside the checkpoint.

**Data.** Expert demonstrations written by ``dgp collect`` (:mod:`clients.harness.dataset`),
split into training and held-out sets **by episode** (:func:`split_episodes`). For step ``t``
the target is the expert's state ``horizon`` steps later, expressed in the Frenet frame of the
route the agent saw at ``t``:

.. math::
    x_{goal} = \mathrm{states\_to\_frenet}(\mathrm{CubicSplinePath}(w_t), s_{t+H})
             = [s_m, d_m, speed_mps, dyaw_rad].

Episodes the expert did not drive (``dgp collect --driver dgp``) are skipped, since their future
is not a demonstration; with ``--on-policy`` those that carry expert goal labels at this horizon
train too, with ``s_{t+H}`` the label (the state the expert reaches from the visited state, on a
copy of the simulator): the DAgger aggregate. They are never held out.

**Context** ``m`` (256-d: the perception's embedding size), one of

* ``--context perception`` (DGP's context): the frozen perception encoder's embedding,
  ``PerceptionRuntime.from_checkpoint(--perception).embed(image_t, camera, waypoints_t in the
  vehicle frame, v_t, v_ref_t)`` — the perception service's own path (bf16 where the CPU
  supports it, else fp32; uncompiled), once per frame; or, with ``--finetune-perception``, the
  jointly fine-tuned encoder's (below). Needs a data set with images.
* ``--context state`` — a **stand-in, not DGP's context**, so that the flow can be trained and
  evaluated before a perception checkpoint exists: non-visual features only, zero-padded to
  256: ``speed/10``, ``target_speed/10``, the route waypoints in the vehicle frame ``/20 m``
  (2P values), the route heading at each waypoint relative to the ego yaw (P), the route
  curvature ``x10`` at 2 m steps ahead of the ego's projection (20), and the ego's Frenet
  offset ``d/2`` and heading error ``dyaw`` (2). It sees no obstacles or traffic.

**Objective.** Minimise the negative log-likelihood
:math:`-\frac1B\sum_b \log p_\theta(x_{goal,b} \mid m_b)` (nats, original units, see
:mod:`services.goal_flow.model`) with Adam; the goal normaliser is fitted on the *training* goals
before the first step. A **single-mode baseline** — an MLP ``m -> x_goal`` (normalised units,
mean-squared error) with the same hidden sizes — is trained on the same minibatches for the same
number of steps, so the two can be compared on the same held-out frames. ``train_nll_initial``
/ ``train_nll_final``: the NLL over all training frames before / after; ``train_loss_first`` /
``train_loss_last``: the mean minibatch loss over the first / last ``train_loss_window`` steps.

**Joint fine-tuning** (``--finetune-perception``, with ``--context perception``): the encoder
of ``--perception`` is trained together with the flow instead of being frozen. Each step
streams ``--finetune-batch-size`` frames *with images* from the training episodes (shuffled
episode and step order, through a shuffle buffer of ``--finetune-shuffle-buffer`` frames),
computes their Frenet goals as above (frames with a non-finite goal are skipped), and minimises

.. math::
    L = -\frac1B\sum_b \log p_\theta(x_{goal,b} \mid m_b)
        + w_{vae} \, L_{vae}(\text{batch}), \qquad m_b = \mu_\phi(\text{observation}_b),

where :math:`\mu_\phi` is the perception's VAE posterior mean (its embedding) and
:math:`L_{vae}` its pre-training objective (:meth:`PerceptionNet.vae_loss`: next frame, next
speed and steering at ``t + 1``, state, KL), weighted by ``--finetune-vae-weight``, which keeps
the encoder from forgetting what it learnt while the NLL adapts it to the goals. Both terms come
from one pass through the encoder. One Adam optimiser holds two parameter groups: the flow at
``--lr`` and the perception at ``--finetune-lr`` (linear warm-up over ``--finetune-warmup-steps``,
then the same cosine decay to a tenth); each group's gradient norm is clipped to
``--grad-clip``. The perception runs under bf16 autocast where ``--finetune-precision`` (via
:func:`training.perception.training_precision`) picks it; the flow's log-density is computed in
float32 outside autocast. The baseline MLP is trained on the same ``m`` (detached). The held-out
frames are embedded by the *fine-tuned* encoder: for the final metrics through the saved
checkpoint and :class:`PerceptionRuntime`, exactly as served; for the periodic held-out NLL with
the network in eval mode. The training objective is tracked on a **probe**: one fixed training
minibatch with fixed VAE noise, in training mode with the batch-norm running statistics left
untouched, before and after training (``finetune.probe_initial`` / ``probe_final``; the whole
training set's NLL is not measured, since its contexts change with the encoder:
``train_nll_initial`` / ``train_nll_final`` are ``null``).

The flow trained this way expects the fine-tuned encoder's embeddings: its checkpoint's
``perception_model_version`` is the fine-tuned perception's version, and that checkpoint
(``<stem>.perception.safetensors``) must then be the one the perception service serves
(``DGP_PERCEPTION_CHECKPOINT``).

**Held-out metrics** (``metrics.json``), for ``K = --num-goals`` samples per frame:

* ``nll``: mean :math:`-\log p(x_{goal} \mid m)` over held-out frames (nats).
* ``min_fde_at_k``: mean over frames of :math:`\min_k \lVert xy_k - xy_{goal} \rVert` [m], where
  ``xy_k`` are the sampled Frenet goals placed on the frame's route (``frenet_to_states``) and
  ``xy_goal`` the expert's position ``horizon`` steps ahead. ``min_ade_at_k`` is reported with the
  same value: the flow predicts a single goal *state* (not a trajectory), so the average over the
  trajectory's points degenerates to that one point — ADE = FDE here by definition.
* ``fde_at_1``: the same error for one sample (the first of the ``K``).
* ``junction_coverage``: among frames **approaching or inside a junction** (the route within
  ``--junction-lookahead-m`` ahead enters one of the town's junction areas, from the simulator's
  map of the manifest's town; :func:`junction_flags`), the share
  where at least one of the ``K`` samples lies within ``--coverage-radius-m`` of the expert's
  goal. ``coverage`` is the same over all held-out frames.
* ``baseline_fde``: the baseline MLP's error [m] on the same frames (its one prediction), and
  ``baseline_junction_coverage`` (its one prediction within the radius).

Outputs (paths from ``--out``, default ``models/goal_flow.safetensors``): the checkpoint (with
metadata ``horizon_steps``, ``context`` and ``perception_model_version`` added), ``<stem>.args.json``,
``<stem>.metrics.json``, ``<stem>.junction.png`` (samples over a top-down view of the route at
the held-out junction frame whose samples spread widest along the route) and ``<stem>.train.pt`` (resumable training
state: weights, optimiser, step, per-step losses; with fine-tuning also the perception weights,
whose optimiser state is the second parameter group; ``--resume``; read with
``weights_only=True``). With ``--finetune-perception`` also ``<stem>.perception.safetensors``:
the fine-tuned perception checkpoint (float16 weights), whose model version is recorded as
``perception_model_version`` (metrics keep the starting one as ``perception_initial_model_version``,
and ``finetuned_perception: true`` with the ``perception_checkpoint`` path).
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from services.core.constants import STEP_S
from training.artefacts import write_json
from training.cli import dataclass_parser
from training.schedule import warmup_cosine_lr

__all__ = [
    "Args",
    "GoalData",
    "STATE_CONTEXT_FEATURES",
    "parse_args",
    "output_paths",
    "state_context",
    "load_goal_data",
    "evaluate",
    "train",
    "main",
]

CONTEXT_DIM = 256
STATE_CONTEXT_FEATURES = "speed,target_speed,waypoints_vehicle,route_heading,curvature_ahead,frenet_d_dyaw"
"""What the ``--context state`` stand-in vector holds (in this order, then zeros)."""
_CURVATURE_STEPS = 20
_CURVATURE_SPACING_M = 2.0


@dataclass
class Args:
    """Arguments of ``dgp train goal-flow`` (each is a ``--flag`` of the same name, ``_`` -> ``-``)."""

    data: str = "data/town01"
    """data set folder written by ``dgp collect``"""
    out: str = "models/goal_flow.safetensors"
    """checkpoint path; args, metrics, figure and training state are written beside it"""
    context: str = "perception"
    """``perception`` (DGP's context, needs --perception) or ``state`` (non-visual stand-in)"""
    perception: str = ""
    """perception checkpoint (.safetensors): its embedding is the context (frozen unless fine-tuned)"""
    perception_precision: str = "fp32"
    """path of the frozen perception that embeds the frames: fp32 (the same embeddings on every CPU), or
    auto / int8 / bf16 as the perception service picks them (auto with the shipped int8 calibration frames,
    models/perception.calibration.npz: the embeddings the service will give on this CPU; int8 embedded about
    twice as fast as fp32 in batches of 8 on a 2-core AVX2 CPU)"""
    embedding_cache: bool = True
    """keep the frozen perception's frame embeddings under <data>/embeddings/ and reuse them
    (training.embedding_cache; --no-embedding-cache computes every one afresh)"""
    on_policy: bool = False
    """also train on the on-policy episodes of --data (``dgp collect --driver dgp``) whose expert goal
    labels have this horizon: DAgger's aggregate (every labelled step, thinned to --stride steps apart; they
    are never held out, so the held-out metrics stay those of expert episodes)"""
    finetune_perception: bool = False
    """fine-tune the perception encoder jointly: minimise NLL(goal | m) + w * VAE loss on image minibatches"""
    finetune_batch_size: int = 16
    """frames with images per fine-tuning step"""
    finetune_lr: float = 1e-4
    """Adam learning rate of the perception parameters when fine-tuning (warm-up, then cosine to lr/10)"""
    finetune_warmup_steps: int = 100
    """linear warm-up of the perception learning rate from 0 (the flow starts untrained)"""
    finetune_vae_weight: float = 1.0
    """weight w of the perception's VAE loss in the fine-tuning objective (keeps the encoder's features)"""
    finetune_shuffle_buffer: int = 256
    """frames held in memory to mix episodes within a fine-tuning minibatch"""
    finetune_mix_episodes: int = 16
    """fine-tuning: episodes streamed at once, interleaved, so that a batch mixes episodes"""
    finetune_precision: str = "auto"
    """fine-tuning compute: bf16 (autocast), fp32, or auto (bf16 on CUDA or CPUs with AMX/AVX512-BF16)"""
    horizon: int = 40
    """goal = expert state this many 0.05 s steps ahead"""
    stride: int = 1
    """use every stride-th frame"""
    holdout_fraction: float = 0.2
    """share of episodes held out"""
    split_seed: int = 0
    """seed of the episode split"""
    steps: int = 5000
    """optimiser steps"""
    batch_size: int = 256
    """minibatch size"""
    lr: float = 1e-3
    """Adam learning rate of the flow and the baseline (cosine-decayed to lr/10)"""
    weight_decay: float = 0.0
    """Adam weight decay"""
    grad_clip: float = 5.0
    """gradient-norm clip (per model: flow, baseline, perception)"""
    flow: str = "maf"
    """``maf`` or ``nsf``"""
    transforms: int = 3
    """autoregressive transforms"""
    hidden: str = "128,128"
    """hidden sizes of each transform's hyper-network (and of the baseline MLP)"""
    context_encoder: str = "128"
    """hidden sizes of the context encoder MLP ("" = none)"""
    num_goals: int = 64
    """K samples per held-out frame"""
    junction_source: str = "auto"
    """how frames near a junction are found: ``town`` (the route ahead enters one of the data set's
    town's junction areas), ``curvature`` (the route ahead turns more than --junction-curvature),
    ``auto`` (town when the manifest names a known town)"""
    junction_curvature: float = 0.05
    """|curvature| [1/m] above which the route ahead counts as a junction turn (``curvature`` source)"""
    junction_lookahead_m: float = 20.0
    """how far ahead of the ego's projection the curvature is checked [m]"""
    coverage_radius_m: float = 2.0
    """a sample covers the expert's goal within this distance [m]"""
    eval_every: int = 500
    """held-out NLL every this many steps (0 = only at the end)"""
    eval_max: int = 2000
    """at most this many held-out frames for the sampling metrics"""
    checkpoint_every: int = 1000
    """save the training state every this many steps"""
    resume: bool = False
    """continue from <stem>.train.pt"""
    seed: int = 0
    """torch / numpy seed"""
    threads: int = 0
    """torch intra-op threads (0 = torch's default)"""
    device: str = "cpu"
    """torch device for training"""
    figure: bool = True
    """write the junction figure"""
    quiet: bool = False
    """no progress bar"""


def _hidden(text: str) -> tuple[int, ...]:
    return tuple(int(v) for v in text.split(",") if v.strip())


def parse_args(argv: list[str] | None = None) -> Args:
    """:class:`Args` from the command line (one flag per field, help from the field docs)."""
    parser = dataclass_parser(
        Args,
        "dgp train goal-flow",
        "Maximum-likelihood training of the conditional goal flow on expert demonstrations (perception "
        "encoder frozen, or fine-tuned jointly with --finetune-perception).",
    )
    args = Args(**vars(parser.parse_args(argv)))
    if args.junction_source not in ("auto", "town", "curvature"):
        parser.error(f"--junction-source must be auto, town or curvature, got {args.junction_source!r}")
    from services.perception.inference import PRECISIONS

    if args.perception_precision not in PRECISIONS:
        parser.error(f"--perception-precision must be one of {PRECISIONS}, got {args.perception_precision!r}")
    if args.context not in ("perception", "state"):
        parser.error(f"--context must be perception or state, got {args.context!r}")
    if args.context == "perception" and not args.perception:
        parser.error(
            "--context perception needs --perception CHECKPOINT (a trained perception model); "
            "to train before perception exists use the non-visual stand-in --context state"
        )
    if args.horizon < 1 or args.stride < 1 or args.steps < 0 or args.batch_size < 1 or args.num_goals < 1:
        parser.error("horizon, stride, batch-size and num-goals must be >= 1, steps >= 0")
    if args.finetune_perception:
        if args.context != "perception":
            parser.error(
                "--finetune-perception fine-tunes the perception encoder: it needs --context perception"
            )
        if (
            min(args.finetune_batch_size, args.finetune_shuffle_buffer, args.finetune_mix_episodes) < 1
            or args.finetune_warmup_steps < 0
        ):
            parser.error(
                "--finetune-batch-size, --finetune-shuffle-buffer and --finetune-mix-episodes must be >= 1, "
                "--finetune-warmup-steps >= 0"
            )
        if not (args.finetune_lr > 0 and args.finetune_vae_weight >= 0):
            parser.error("--finetune-lr must be > 0 and --finetune-vae-weight >= 0")
        if args.finetune_precision not in ("auto", "bf16", "fp32"):
            parser.error(f"--finetune-precision must be auto, bf16 or fp32, got {args.finetune_precision!r}")
    return args


def output_paths(out: str | Path) -> dict[str, Path]:
    """``checkpoint``, ``args``, ``metrics``, ``figure``, ``state`` and (written when fine-tuning)
    ``perception`` paths for ``--out``."""
    ckpt = Path(out)
    stem = ckpt.with_suffix("") if ckpt.suffix == ".safetensors" else ckpt
    return {
        "checkpoint": ckpt,
        "args": Path(f"{stem}.args.json"),
        "metrics": Path(f"{stem}.metrics.json"),
        "figure": Path(f"{stem}.junction.png"),
        "state": Path(f"{stem}.train.pt"),
        "perception": Path(f"{stem}.perception.safetensors"),
    }


# ----------------------------------------------------------------------------- data


@dataclass
class GoalData:
    """Frames of one split as arrays.

    Attributes:
        goals: ``(N, 4)`` expert goals ``[s_m, d_m, speed_mps, dyaw_rad]`` on the route at ``t``.
        goal_xy: ``(N, 2)`` the expert's world position ``horizon`` steps ahead [m].
        context: ``(N, C)`` float32 contexts m (``C = 256``, the perception's embedding size).
        waypoints: ``(N, P, 2)`` the route at ``t`` (world frame) [m].
        ego: ``(N, 4)`` ego states at ``t``.
        junction: ``(N,)`` bool, route curvature ahead above the threshold.
        max_curvature: ``(N,)`` the max |curvature| ahead [1/m].
        frames: ``[(episode, t)]``.
    """

    goals: np.ndarray
    goal_xy: np.ndarray
    context: np.ndarray
    waypoints: np.ndarray
    ego: np.ndarray
    junction: np.ndarray
    max_curvature: np.ndarray
    frames: list[tuple[str, int]]

    def __len__(self) -> int:
        return int(self.goals.shape[0])


def state_context(
    ego: np.ndarray, waypoints: np.ndarray, target_speed_mps: float, path: Any, ego_frenet: np.ndarray
) -> np.ndarray:
    """The ``--context state`` stand-in vector ``(256,)`` float32 (see the module docstring).

    Args:
        ego: ``[x_m, y_m, speed_mps, yaw_rad]``.
        waypoints: ``(P, 2)`` world-frame route points.
        target_speed_mps: the route's speed [m/s].
        path: ``CubicSplinePath`` through ``waypoints``.
        ego_frenet: the ego's ``[s_m, d_m, speed_mps, dyaw_rad]`` on ``path``.
    """
    x, y, v, yaw = (float(a) for a in ego)
    c, s = math.cos(yaw), math.sin(yaw)
    d = np.asarray(waypoints, dtype=np.float64) - [x, y]
    local = np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]])
    s_wp, _ = path.to_frenet(np.asarray(waypoints, dtype=np.float64))
    rel_heading = np.angle(np.exp(1j * (path.heading(s_wp) - yaw)))
    s_ahead = ego_frenet[0] + _CURVATURE_SPACING_M * np.arange(_CURVATURE_STEPS)
    curvature = path.curvature(s_ahead)
    parts = [
        [v / 10.0, target_speed_mps / 10.0],
        (local / 20.0).ravel(),
        rel_heading,
        10.0 * curvature,
        [ego_frenet[1] / 2.0, ego_frenet[3]],
    ]
    vec = np.concatenate([np.asarray(p, dtype=np.float64).ravel() for p in parts])
    if vec.size > CONTEXT_DIM:
        raise ValueError(f"state context has {vec.size} features, more than {CONTEXT_DIM}")
    out = np.zeros(CONTEXT_DIM, dtype=np.float32)
    out[: vec.size] = vec
    return out


def _frame_goal(sample: Any) -> tuple[np.ndarray, np.ndarray, Any] | None:
    """The Frenet goal of one :class:`~clients.harness.dataset.Sample` (module docstring):
    ``(goal, ego_frenet, path)`` — the expert's state ``horizon`` steps ahead and the ego's state,
    each ``[s_m, d_m, speed_mps, dyaw_rad]`` on ``path``, the ``CubicSplinePath`` through the
    route at ``t`` — or ``None`` when either is not finite (the state projects off the route)."""
    from services.core.frenet import states_to_frenet
    from services.core.spline import CubicSplinePath

    path = CubicSplinePath(np.asarray(sample.waypoints_xy_m, dtype=np.float64))
    goal = states_to_frenet(path, np.asarray(sample.goal_state, dtype=np.float64))
    ego_f = states_to_frenet(path, np.asarray(sample.ego_state, dtype=np.float64))
    if not (np.all(np.isfinite(goal)) and np.all(np.isfinite(ego_f))):
        return None
    return goal, ego_f, path


def road_map(town: str) -> str:
    """The road map a training town drives on (``town01_busy`` -> ``town01``; a map's own name
    otherwise): :attr:`clients.sim.suites.SuiteSpec.town`."""
    from clients.sim.suites import SUITES

    return SUITES[town].town if town in SUITES else town


def junction_flags(
    args: Args,
    manifest: dict[str, Any],
    waypoints: list[np.ndarray],
    egos: list[np.ndarray],
    kmax: np.ndarray,
    episodes: list[str] | None = None,
) -> np.ndarray:
    """``(N,)`` bool: frames **approaching or inside a junction**.

    ``town`` source: some point of the route polyline within ``--junction-lookahead-m`` ahead of
    the ego (the waypoints densified to 0.5 m, measured from the waypoint nearest the ego) lies
    inside one of the town's junction areas (:attr:`clients.sim.builder.Town.junction_polygons`;
    roundabouts included). ``curvature`` source: ``max |kappa|`` of the route over the same
    stretch exceeds ``--junction-curvature`` (catches turns, misses straight crossings).

    The town of each frame is that of its episode (``episodes[i]``, named ``<town>_<seed>`` by
    ``dgp collect``), mapped to its road map (``town01_busy`` drives on town01's roads): a folder
    may mix towns. Without ``episodes`` every frame is of the manifest's ``town``.
    """
    source = args.junction_source
    town = manifest.get("town")
    if source == "auto":
        source = "town" if town else "curvature"
    if source == "curvature":
        return kmax > args.junction_curvature
    if source != "town":
        raise ValueError(f"--junction-source must be auto, town or curvature, got {source!r}")
    from matplotlib.path import Path as PolygonPath

    from clients.sim.towns import get_town

    polygons_of: dict[str, list[Any]] = {}

    def polygons(name: str) -> list[Any]:
        roads = road_map(name)
        if roads not in polygons_of:
            try:
                found = get_town(roads).junction_polygons
            except (KeyError, ValueError) as exc:
                raise ValueError(
                    f"--junction-source town: unknown town {name!r} in the data set ({exc})"
                ) from exc
            polygons_of[roads] = [PolygonPath(np.asarray(poly)[:, :2]) for poly in found]
        return polygons_of[roads]

    towns = [str(town)] * len(waypoints) if episodes is None else [e.rsplit("_", 1)[0] for e in episodes]
    flags = np.zeros(len(waypoints), dtype=bool)
    for i, (wp, ego) in enumerate(zip(waypoints, egos, strict=True)):
        wp = wp[np.all(np.isfinite(wp), axis=1)]
        start = int(np.argmin(np.linalg.norm(wp - ego[:2], axis=1)))
        seg = wp[start:]
        if len(seg) < 2:
            continue
        steps = np.linalg.norm(np.diff(seg, axis=0), axis=1)
        arc = np.concatenate([[0.0], np.cumsum(steps)])
        dense_s = np.arange(0.0, min(arc[-1], args.junction_lookahead_m) + 1e-9, 0.5)
        pts = np.column_stack([np.interp(dense_s, arc, seg[:, 0]), np.interp(dense_s, arc, seg[:, 1])])
        flags[i] = any(poly.contains_points(pts).any() for poly in polygons(towns[i]))
    return flags


CACHE_SAVE_EVERY = 1024
"""New embeddings after which :func:`load_goal_data` writes the cache (not only at the end)."""


class _FrameEmbedder:
    """The ``--context perception`` rows of :func:`load_goal_data`: each frame's embedding from
    the cache, or queued and embedded :data:`BATCH` frames at a time by the frozen encoder."""

    BATCH = 32

    def __init__(self, args: Args, perception: Any, cameras: dict[str, Any], ctx: list[Any]) -> None:
        from training.embedding_cache import EmbeddingCache

        self.args, self.perception, self.cameras, self.ctx = args, perception, cameras, ctx
        self.cache = EmbeddingCache.for_encoder(args.data, perception) if args.embedding_cache else None
        # (image, waypoints_vehicle, episode, (speed_mps, target_speed_mps)), its row and frame time
        self.pending: list[tuple[np.ndarray, np.ndarray, str, tuple[float, float]]] = []
        self.pending_rows: list[tuple[int, float]] = []

    def add(self, sample: Any, waypoints_xy_m: np.ndarray) -> None:
        """Append ``sample``'s embedding to ``ctx`` (``None`` until the next :meth:`flush`)."""
        from services.perception.waypoints import waypoints_to_vehicle

        if sample.image is None:
            raise ValueError(_no_images_message(self.args, sample.episode))
        cached = self.cache.get(sample.episode, sample.t) if self.cache is not None else None
        self.ctx.append(cached)
        if cached is None:
            ego = sample.ego_state
            local = waypoints_to_vehicle(waypoints_xy_m, ego[:2], float(ego[3])).numpy()
            speeds = (float(ego[2]), float(sample.target_speed_mps))
            self.pending.append((sample.image, local.astype(np.float32), sample.episode, speeds))
            self.pending_rows.append((len(self.ctx) - 1, sample.t))
        if len(self.pending) >= self.BATCH:
            self.flush()

    def flush(self) -> None:
        """Embed the queued frames into their rows (and the cache, saved every
        :data:`CACHE_SAVE_EVERY` new ones, so that an interrupted run keeps what it embedded)."""
        if not self.pending:
            return
        embedded = embed_frames(self.perception, self.pending, self.cameras)
        for (row, t), frame, m in zip(self.pending_rows, self.pending, embedded, strict=True):
            self.ctx[row] = m
            if self.cache is not None:
                self.cache.put(frame[2], t, m)
        self.pending.clear()
        self.pending_rows.clear()
        if self.cache is not None and self.cache.unsaved >= CACHE_SAVE_EVERY:
            self.cache.save()

    def finish(self, progress: bool) -> None:
        """Embed what is still queued and save the cache."""
        self.flush()
        if self.cache is not None:
            self.cache.save()
            if progress and self.cache.hits:
                print(
                    f"dgp train goal-flow: {self.cache.hits} embeddings from {self.cache.folder}, "
                    f"{self.cache.misses} computed"
                )


def load_goal_data(
    args: Args,
    episodes: list[str],
    perception: Any | None = None,
    progress: bool = True,
    contexts: bool = True,
) -> GoalData:
    """Read the frames of ``episodes``: Frenet goals, contexts, junction flags (module docstring).

    ``perception`` (for ``--context perception``) is anything with the
    :meth:`PerceptionRuntime.embed` signature. With ``contexts=False`` no images are read and
    ``context`` is ``(N, 0)`` (the goals alone, e.g. to fit the normaliser before fine-tuning).
    A versioned frozen encoder's embeddings are read from and added to the data set's
    :class:`~training.embedding_cache.EmbeddingCache` (unless ``--no-embedding-cache``).
    """
    from tqdm import tqdm

    from clients.harness.dataset import iter_samples, read_manifest

    manifest = read_manifest(args.data)
    cameras = {e["name"]: e.get("camera") for e in manifest["episodes"]}
    images = contexts and args.context == "perception"
    rows: dict[str, list[Any]] = {k: [] for k in ("goals", "xy", "ctx", "wp", "ego", "kmax", "frames")}
    embedder = _FrameEmbedder(args, perception, cameras, rows["ctx"]) if images else None
    samples = iter_samples(
        args.data,
        episodes,
        horizon=args.horizon,
        images=images,
        stride=args.stride,
        goal_labels=args.on_policy,
    )
    for sample in tqdm(samples, desc="frames", unit="fr", disable=not progress, leave=False):
        found = _frame_goal(sample)
        if found is None:
            continue
        goal, ego_f, path = found
        wp = np.asarray(sample.waypoints_xy_m, dtype=np.float64)
        s_check = ego_f[0] + np.linspace(0.0, args.junction_lookahead_m, 41)
        rows["kmax"].append(float(np.max(np.abs(path.curvature(s_check)))))
        rows["goals"].append(goal)
        rows["xy"].append(np.asarray(sample.goal_state[:2], dtype=np.float64))
        rows["wp"].append(wp)
        rows["ego"].append(np.asarray(sample.ego_state, dtype=np.float64))
        rows["frames"].append((sample.episode, sample.t))
        if embedder is not None:
            embedder.add(sample, wp)
        elif contexts:
            rows["ctx"].append(state_context(sample.ego_state, wp, sample.target_speed_mps, path, ego_f))
    if embedder is not None:
        embedder.finish(progress)
    if not rows["goals"]:
        raise ValueError(f"{args.data}: no usable frames in episodes {episodes} (horizon {args.horizon})")
    kmax = np.asarray(rows["kmax"])
    n = len(rows["goals"])
    junction = junction_flags(args, manifest, rows["wp"], rows["ego"], kmax, [e for e, _ in rows["frames"]])
    return GoalData(
        goals=np.stack(rows["goals"]),
        goal_xy=np.stack(rows["xy"]),
        context=np.stack(rows["ctx"]).astype(np.float32) if contexts else np.zeros((n, 0), np.float32),
        waypoints=np.stack(rows["wp"]),
        ego=np.stack(rows["ego"]),
        junction=junction,
        max_curvature=kmax,
        frames=rows["frames"],
    )


def _no_images_message(args: Args, episode: str) -> str:
    return (
        f"{args.data}: episode {episode} has no images; --context perception needs a "
        "data set collected with images (or use the stand-in --context state)"
    )


def embed_frames(
    net: Any, batch: list[tuple[np.ndarray, np.ndarray, str, tuple[float, float]]], cameras: dict[str, Any]
) -> list[np.ndarray]:
    """Perception embeddings (``net.embed``, see :meth:`PerceptionRuntime.embed`) of ``(image HxWx3
    uint8, waypoints_vehicle, episode, (speed_mps, target_speed_mps))`` frames."""
    import torch

    by_episode: dict[str, list[int]] = {}
    for i, (_, _, ep, _) in enumerate(batch):
        by_episode.setdefault(ep, []).append(i)
    result: dict[int, np.ndarray] = {}
    for ep, idx in by_episode.items():
        camera = cameras.get(ep)
        if camera is None:
            raise ValueError(f"episode {ep}: no camera in the manifest")
        image = torch.from_numpy(np.stack([batch[i][0] for i in idx])).permute(0, 3, 1, 2).contiguous()
        route = torch.from_numpy(np.stack([batch[i][1] for i in idx]))
        speeds = torch.tensor([batch[i][3] for i in idx], dtype=torch.float32)
        m = net.embed(image, camera, route, speeds[:, 0], speeds[:, 1]).float().cpu().numpy()
        for j, i in enumerate(idx):
            result[i] = m[j]
    return [result[i] for i in range(len(batch))]


# ------------------------------------------------------------------------ models


def _baseline(hidden: tuple[int, ...], context_dim: int = CONTEXT_DIM, goal_dim: int = 4) -> Any:
    """The single-mode baseline: MLP ``m -> normalised goal``."""
    from torch import nn

    layers: list[nn.Module] = []
    width = context_dim
    for h in hidden:
        layers += [nn.Linear(width, h), nn.ReLU()]
        width = h
    layers.append(nn.Linear(width, goal_dim))
    return nn.Sequential(*layers)


# ------------------------------------------------------------------- fine-tuning


def _finetune_batches(
    args: Args, episodes: list[str], rng: np.random.Generator
) -> Iterator[tuple[list[Any], np.ndarray]]:
    """Endless fine-tuning minibatches: ``finetune_batch_size`` samples with images (horizon
    ``args.horizon``: each has its goal state, and the frame, speed and expert command at
    ``t + 1`` that the VAE term reconstructs) and their Frenet goals ``(B, 4)``.

    Epochs over the training episodes, interleaved across ``finetune_mix_episodes`` episodes at a
    time (:func:`clients.harness.dataset.iter_interleaved`, order from ``rng``; so that a batch
    mixes episodes and the batch-norm statistics are not per episode; images are copies), frames
    without a finite goal skipped, through a buffer of ``finetune_shuffle_buffer`` frames
    (:func:`training.batches.shuffle_buffer_batches`, as perception training does).
    """
    from clients.harness.dataset import iter_interleaved
    from training.batches import shuffle_buffer_batches
    from training.perception import SAMPLE_HISTORY

    def epoch() -> Iterator[tuple[Any, np.ndarray]]:
        samples = iter_interleaved(
            args.data,
            episodes,
            rng,
            mix_episodes=args.finetune_mix_episodes,
            horizon=args.horizon,
            history=SAMPLE_HISTORY,
            stride=args.stride,
        )
        for sample in samples:
            found = _frame_goal(sample)
            if found is None:
                continue
            if sample.image is None or sample.next_image is None:
                raise ValueError(_no_images_message(args, sample.episode))
            yield sample, found[0]

    batches = shuffle_buffer_batches(
        epoch,
        args.finetune_shuffle_buffer,
        args.finetune_batch_size,
        rng,
        f"{args.data}: no usable training frames in {episodes} (horizon {args.horizon})",
    )
    for items in batches:
        yield [sample for sample, _ in items], np.stack([goal for _, goal in items])


def _autocast(precision: str, device: str) -> Any:
    """bf16 autocast on ``device`` when ``precision == "bf16"`` (else a disabled one)."""
    import torch

    kind = "cuda" if device.startswith("cuda") else "cpu"
    return torch.autocast(kind, dtype=torch.bfloat16, enabled=precision == "bf16")


class _EvalEncoder:
    """The network being fine-tuned behind :meth:`PerceptionRuntime.embed`'s signature (what
    :func:`load_goal_data` takes): eval mode (batch-norm running statistics), no gradients,
    autocast per the training precision; its training mode is restored afterwards."""

    def __init__(self, net: Any, precision: str, device: str) -> None:
        self.net, self.precision, self.device = net, precision, device

    def embed(
        self, image: Any, camera: Any, waypoints_vehicle: Any, speed_mps: Any, target_speed_mps: Any
    ) -> Any:
        """Embeddings ``(B, embedding_dim)`` float32 (see :meth:`PerceptionNet.encode`)."""
        import torch

        was_training = self.net.training
        self.net.eval()
        try:
            with torch.no_grad(), _autocast(self.precision, self.device):
                m = self.net(
                    image.to(self.device),
                    camera,
                    waypoints_vehicle.to(self.device),
                    speed_mps,
                    target_speed_mps,
                )
        finally:
            self.net.train(was_training)
        return m.float()


def _finetune_loss(
    net: Any, flow: Any, batch: dict[str, Any], goals: Any, args: Args, precision: str, generator: Any = None
) -> tuple[Any, dict[str, Any], Any]:
    """The joint objective ``NLL(goal | m) + w_vae * L_vae`` on one batch (module docstring).

    ``vae_loss`` encodes the batch itself; ``m`` (the posterior mean, with its graph) is taken from
    that same encoder pass by a forward hook on ``net.encoder`` (the module whose output is the
    ``VaeParams``) instead of encoding twice. The perception runs under autocast per
    ``precision``; the flow's log-density in float32 outside it. Returns ``(loss, terms, m)``:
    ``terms`` holds ``loss``, ``nll`` and the VAE terms as ``vae_<name>``.
    """
    from services.perception.model import VAE_BATCH_KEYS

    captured: list[Any] = []
    handle = net.encoder.register_forward_hook(lambda _module, _inputs, out: captured.append(out))
    try:
        with _autocast(precision, args.device):
            vae = net.vae_loss({k: batch[k] for k in VAE_BATCH_KEYS}, generator=generator)
    finally:
        handle.remove()
    if len(captured) != 1:
        raise RuntimeError(f"vae_loss ran the perception encoder {len(captured)} times, expected once")
    m = captured[0].mean.float()
    nll = -flow.log_prob(goals, m).mean()
    loss = nll + args.finetune_vae_weight * vae["loss"].float()
    return loss, {"loss": loss, "nll": nll, **{f"vae_{k}": v for k, v in vae.items()}}, m


def _probe(
    net: Any, flow: Any, batch: dict[str, Any], goals: Any, args: Args, precision: str
) -> dict[str, float]:
    """The fine-tuning objective's terms on one fixed batch with fixed VAE noise (seed
    ``args.seed``), in training mode (batch statistics) but leaving the batch-norm running
    statistics untouched: comparable before and after training."""
    import torch

    saved = {name: b.clone() for name, b in net.named_buffers()}
    was_training = net.training
    net.train()
    try:
        with torch.no_grad():
            gen = torch.Generator().manual_seed(args.seed)
            _, terms, _ = _finetune_loss(net, flow, batch, goals, args, precision, gen)
    finally:
        with torch.no_grad():
            for name, b in net.named_buffers():
                b.copy_(saved[name])
        net.train(was_training)
    return {name: float(value) for name, value in terms.items()}


def _mean_nll(flow: Any, data: GoalData, batch: int = 4096) -> float:
    """Mean ``-log p(goal | m)`` over ``data`` (nats)."""
    import torch

    total = 0.0
    with torch.no_grad():
        for i in range(0, len(data), batch):
            g = torch.as_tensor(data.goals[i : i + batch], dtype=torch.float32)
            c = torch.as_tensor(data.context[i : i + batch], dtype=torch.float32)
            total += float(-flow.log_prob(g, c).sum())
    return total / max(len(data), 1)


def evaluate(
    flow: Any, baseline: Any, data: GoalData, args: Args, seed: int = 0
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Held-out metrics (module docstring) and, for the figure, the junction frame whose samples
    spread widest along the route (the most multi-modal one).

    Returns ``(metrics, figure_data)``.
    """
    import torch

    from services.core.frenet import frenet_to_states
    from services.core.spline import CubicSplinePath

    flow.eval()
    baseline.eval()
    rng = np.random.default_rng(seed)
    n = len(data)
    idx = np.arange(n) if n <= args.eval_max else np.sort(rng.choice(n, args.eval_max, replace=False))
    gen = torch.Generator().manual_seed(seed)
    min_fde, fde1, covered, base_fde, base_cov = [], [], [], [], []
    figure: dict[str, Any] = {}
    best_spread = -1.0
    with torch.no_grad():
        ctx = torch.as_tensor(data.context[idx], dtype=torch.float32)
        base_u = baseline(ctx)
        base_goals = flow.normaliser.inverse(base_u).double().numpy()
    for j, i in enumerate(idx):
        path = CubicSplinePath(data.waypoints[i])
        goals, log_prob = flow.sample(torch.as_tensor(data.context[i]), args.num_goals, gen)
        xy = frenet_to_states(path, goals.double().numpy())[:, :2]
        dist = np.linalg.norm(xy - data.goal_xy[i], axis=1)
        min_fde.append(float(dist.min()))
        fde1.append(float(dist[0]))
        covered.append(bool(dist.min() <= args.coverage_radius_m))
        b_xy = frenet_to_states(path, base_goals[j])[:2]
        b_dist = float(np.linalg.norm(b_xy - data.goal_xy[i]))
        base_fde.append(b_dist)
        base_cov.append(b_dist <= args.coverage_radius_m)
        # figure: the junction frame (any frame if none) whose samples spread widest along the route
        spread = float(np.ptp(goals[:, 0].double().numpy())) + (1e6 if data.junction[i] else 0.0)
        if spread > best_spread:
            best_spread = spread
            figure = {
                "path": path,
                "waypoints": data.waypoints[i],
                "ego": data.ego[i],
                "samples_xy": xy,
                "log_prob": log_prob.double().numpy(),
                "goal_xy": data.goal_xy[i],
                "baseline_xy": b_xy,
                "frame": data.frames[i],
                "max_curvature": float(data.max_curvature[i]),
                "junction": bool(data.junction[i]),
            }
    junction = data.junction[idx]
    cov = np.asarray(covered)
    bcov = np.asarray(base_cov)
    metrics = {
        "frames": int(n),
        "frames_sampled": int(idx.size),
        "junction_frames": int(junction.sum()),
        "nll": _mean_nll(flow, data),
        "min_ade_at_k": float(np.mean(min_fde)),
        "min_fde_at_k": float(np.mean(min_fde)),
        "fde_at_1": float(np.mean(fde1)),
        "coverage": float(cov.mean()),
        "junction_coverage": float(cov[junction].mean()) if junction.any() else None,
        "baseline_fde": float(np.mean(base_fde)),
        "baseline_coverage": float(bcov.mean()),
        "baseline_junction_coverage": float(bcov[junction].mean()) if junction.any() else None,
        "k": int(args.num_goals),
        "coverage_radius_m": float(args.coverage_radius_m),
    }
    return metrics, figure


def _figure(path: Path, fig_data: dict[str, Any], args: Args) -> None:
    """Samples over a top-down view of the route at one frame (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    route = fig_data["path"]
    s = np.linspace(-5.0, route.length_m + 10.0, 200)
    centre = route.position(s)
    fig, ax = plt.subplots(figsize=(6, 6), dpi=120)
    ego = fig_data["ego"]
    if fig_data.get("town"):  # the map around the ego: junction areas and every lane's centre line
        from clients.sim.towns import get_town

        town = get_town(str(fig_data["town"]))
        for poly in town.junction_polygons:
            ax.add_patch(plt.Polygon(np.asarray(poly)[:, :2], color="0.88", zorder=0))
        for lane in town.network.lanes:
            pts = np.asarray(lane.points)
            if np.min(np.linalg.norm(pts - ego[:2], axis=1)) < 60.0:
                ax.plot(pts[:, 0], pts[:, 1], "-", color="0.8", lw=0.6, zorder=1)
    ax.plot(centre[:, 0], centre[:, 1], "-", color="0.6", lw=1, label="route centre line")
    wp = fig_data["waypoints"]
    ax.plot(wp[:, 0], wp[:, 1], ".", color="0.4", ms=3)
    sc = ax.scatter(
        fig_data["samples_xy"][:, 0],
        fig_data["samples_xy"][:, 1],
        c=fig_data["log_prob"],
        s=12,
        cmap="viridis",
        label=f"{args.num_goals} flow samples",
    )
    fig.colorbar(sc, ax=ax, label="log p(goal | m)")
    ax.plot(ego[0], ego[1], "ks", ms=7, label="ego at t")
    ax.arrow(ego[0], ego[1], 3 * math.cos(ego[3]), 3 * math.sin(ego[3]), color="k", width=0.15)
    ax.plot(*fig_data["goal_xy"], "r*", ms=14, label=f"expert goal (t + {args.horizon} steps)")
    ax.plot(*fig_data["baseline_xy"], "bx", ms=10, mew=2, label="single-mode baseline")
    ax.add_patch(plt.Circle(fig_data["goal_xy"], args.coverage_radius_m, color="r", fill=False, ls="--"))
    ep, t = fig_data["frame"]
    kind = "junction" if fig_data["junction"] else "no junction in held-out set; max curvature"
    ax.set_title(f"{ep} t={t}: {kind}, max |kappa| {fig_data['max_curvature']:.3f} 1/m", fontsize=9)
    ax.set_aspect("equal")
    ax.set_xlim(ego[0] - 35.0, ego[0] + 35.0)
    ax.set_ylim(ego[1] - 35.0, ego[1] + 35.0)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def _add_metadata(path: Path, extra: dict[str, str]) -> None:
    """Rewrite a safetensors file atomically with ``extra`` metadata keys (tensors and hash
    unchanged; :func:`services.runtime.checkpoints.add_metadata`)."""
    from services.runtime.checkpoints import add_metadata

    add_metadata(path, extra)


# ------------------------------------------------------------------------- train


# ------------------------------------------------------------------------ the training run


@dataclass
class _Context:
    """Where the flow's context ``m`` comes from.

    Attributes:
        runtime: frozen mode: the service's own inference path at ``--perception-precision``
            (uncompiled); else None.
        net: fine-tuning mode: the perception network trained with the flow; else None.
        version: the perception model version the context comes from ("" for ``--context state``).
        precision: the fine-tuning autocast precision ("fp32" when not fine-tuning).
    """

    runtime: Any = None
    net: Any = None
    version: str = ""
    precision: str = "fp32"


def _load_context(args: Args, device: Any) -> _Context:
    """The context source for ``args`` (see :class:`_Context`), announced on stderr."""
    if args.finetune_perception:
        from services.perception.model import PerceptionNet
        from training.perception import training_precision

        net = PerceptionNet.load(args.perception).to(device)
        precision = training_precision(args.finetune_precision, args.device)
        print(
            f"dgp train goal-flow: fine-tuning perception {net.model_version}, {precision} on {args.device}",
            file=sys.stderr,
        )
        return _Context(net=net, version=net.model_version, precision=precision)
    if args.context == "perception":
        from services.perception.inference import PerceptionRuntime
        from services.perception.int8 import DEFAULT_CALIBRATION

        runtime = PerceptionRuntime.from_checkpoint(
            args.perception,
            compile=False,
            precision=args.perception_precision,
            calibration=DEFAULT_CALIBRATION,
        )
        print(
            f"dgp train goal-flow: perception {runtime.model_version}, {runtime.precision} "
            f"({runtime.precision_reason})",
            file=sys.stderr,
        )
        return _Context(runtime=runtime, version=runtime.model_version)
    return _Context()


@dataclass
class _Run:
    """The models, their optimisers and the progress of one training run (what the resumable
    state holds). ``opt`` has one parameter group per model: ``[flow]`` or ``[flow, perception]``."""

    flow: Any
    baseline: Any
    opt: Any
    opt_base: Any
    step: int = 0
    history: list[dict[str, float]] = field(default_factory=list)
    losses: list[float] = field(default_factory=list)


def _build_run(args: Args, context_dim: int, train_goals: np.ndarray, net: Any, device: Any) -> _Run:
    """A fresh flow (normaliser fitted on the training goals), the baseline and their optimisers."""
    import torch

    from services.goal_flow.model import GoalFlow, GoalFlowConfig

    config = GoalFlowConfig(
        context_dim=context_dim,
        flow=args.flow,
        transforms=args.transforms,
        hidden_features=_hidden(args.hidden),
        context_encoder=_hidden(args.context_encoder),
    )
    flow = GoalFlow(config)
    flow.fit_normaliser(train_goals)
    baseline = _baseline(_hidden(args.hidden), context_dim)
    flow.to(device)
    baseline.to(device)
    groups: list[dict[str, Any]] = [{"params": list(flow.parameters()), "lr": args.lr}]
    if net is not None:
        groups.append({"params": list(net.parameters()), "lr": args.finetune_lr})
    opt = torch.optim.Adam(groups, lr=args.lr, weight_decay=args.weight_decay)
    opt_base = torch.optim.Adam(baseline.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    return _Run(flow, baseline, opt, opt_base)


def _resume(run: _Run, path: Path, ctx: _Context, device: Any) -> None:
    """Continue ``run`` from the resumable state at ``path``; refuses a state of the other mode
    or of another starting perception."""
    import torch

    if not path.exists():
        raise FileNotFoundError(f"--resume: no training state at {path}")
    state = torch.load(path, map_location=device, weights_only=True)
    finetune = ctx.net is not None
    if ("perception" in state) != finetune:
        was = "with" if "perception" in state else "without"
        raise ValueError(f"--resume: {path} is from a run {was} --finetune-perception")
    if finetune and state["perception_initial_model_version"] != ctx.version:
        raise ValueError(
            f"--resume: {path} fine-tunes perception "
            f"{state['perception_initial_model_version']}, not --perception {ctx.version}"
        )
    run.flow.load_state_dict(state["flow"])
    run.baseline.load_state_dict(state["baseline"])
    if finetune:
        ctx.net.load_state_dict(state["perception"])
    run.opt.load_state_dict(state["opt"])
    run.opt_base.load_state_dict(state["opt_base"])
    run.step = int(state["step"])
    run.history = json.loads(state["history"])
    run.losses = [float(v) for v in state["losses"].tolist()] if "losses" in state else []
    torch.set_rng_state(state["rng"].cpu())


def _save_state(run: _Run, path: Path, ctx: _Context) -> None:
    """The resumable state of ``run`` (and of the perception being fine-tuned), atomically."""
    import torch

    from training.artefacts import save_torch_state

    extra = {}
    if ctx.net is not None:
        extra = {"perception": ctx.net.state_dict(), "perception_initial_model_version": ctx.version}
    state = {
        "flow": run.flow.state_dict(),
        "baseline": run.baseline.state_dict(),
        "opt": run.opt.state_dict(),
        "opt_base": run.opt_base.state_dict(),
        "step": run.step,
        "history": json.dumps(run.history),
        "losses": torch.tensor(run.losses, dtype=torch.float64),
        "rng": torch.get_rng_state(),
        **extra,
    }
    save_torch_state(path, state)


class _FrozenObjective:
    """Mode 1: the flow alone, on contexts computed once (frozen perception or the state
    stand-in). A step draws a minibatch with replacement from the training frames."""

    def __init__(self, run: _Run, data: GoalData, device: Any) -> None:
        import torch

        self.goals = torch.as_tensor(data.goals, dtype=torch.float32, device=device)
        self.context = torch.as_tensor(data.context, dtype=torch.float32, device=device)
        self.initial_nll = _mean_nll(run.flow.cpu(), data) if run.step == 0 else None
        run.flow.to(device)
        self.device = device

    def loss(self, run: _Run, args: Args) -> tuple[Any, Any, Any, Any]:
        """``(loss, nll, goals, context)`` of one minibatch: the flow's mean NLL."""
        import torch

        n = self.goals.shape[0]
        idx = torch.randint(0, n, (min(args.batch_size, n),), device=self.device)
        g, c = self.goals[idx], self.context[idx]
        nll = -run.flow.log_prob(g, c).mean()
        return nll, nll, g, c


class _FinetuneObjective:
    """Mode 2: the perception network and the flow together on image minibatches, ``NLL(goal |
    m) + w_vae * L_vae`` (:func:`_finetune_loss`); a fixed probe batch measures the objective
    before and after."""

    def __init__(
        self, run: _Run, args: Args, episodes: list[str], cameras: dict[str, Any], ctx: _Context
    ) -> None:
        import torch

        from training.artefacts import to_device
        from training.perception import make_batch

        net = ctx.net
        stream = _finetune_batches(args, episodes, np.random.default_rng(args.seed + run.step))
        decoder_hw = (net.config.decoder_height_px, net.config.decoder_width_px)

        def next_batch() -> tuple[dict[str, Any], Any]:
            samples, goals = next(stream)
            batch = to_device(make_batch(samples, cameras, decoder_hw), args.device)
            return batch, torch.as_tensor(goals, dtype=torch.float32, device=torch.device(args.device))

        self.next_batch, self.net, self.precision = next_batch, net, ctx.precision
        self.probe = next_batch()
        self.probe_initial = (
            _probe(net, run.flow, *self.probe, args, ctx.precision) if run.step == 0 else None
        )
        net.train()

    def loss(self, run: _Run, args: Args) -> tuple[Any, Any, Any, Any]:
        """``(loss, nll, goals, m)`` of one minibatch (the perception's learning rate follows its
        own warm-up and cosine schedule)."""
        run.opt.param_groups[1]["lr"] = warmup_cosine_lr(
            args.finetune_lr, run.step, args.steps, args.finetune_warmup_steps
        )
        batch, g = self.next_batch()
        loss, terms, m = _finetune_loss(self.net, run.flow, batch, g, args, self.precision)
        return loss, terms["nll"], g, m.detach()


def _optimise(
    run: _Run, objective: Any, args: Args, held_out_now: Any, state_path: Path, ctx: _Context
) -> None:
    """Steps ``run.step .. args.steps``: the objective's loss for the flow (and the perception),
    the baseline's MSE on the same batch, held-out NLL every ``eval_every`` steps, the resumable
    state every ``checkpoint_every`` steps and at the end."""
    import torch
    from tqdm import tqdm

    device = torch.device(args.device)
    bar = tqdm(total=args.steps, initial=run.step, desc="goal-flow", unit="step", disable=args.quiet)
    while run.step < args.steps:
        run.flow.train()
        run.baseline.train()
        lr = warmup_cosine_lr(args.lr, run.step, args.steps)
        run.opt.param_groups[0]["lr"] = lr
        for group in run.opt_base.param_groups:
            group["lr"] = lr
        loss, nll, g, c = objective.loss(run, args)
        run.opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(run.flow.parameters(), args.grad_clip)
        if ctx.net is not None:
            torch.nn.utils.clip_grad_norm_(ctx.net.parameters(), args.grad_clip)
        run.opt.step()
        base_loss = (run.baseline(c) - run.flow.normaliser(g)).square().mean()
        run.opt_base.zero_grad(set_to_none=True)
        base_loss.backward()
        torch.nn.utils.clip_grad_norm_(run.baseline.parameters(), args.grad_clip)
        run.opt_base.step()
        run.losses.append(float(loss.detach()))
        if not math.isfinite(run.losses[-1]):
            raise FloatingPointError(f"training loss is {run.losses[-1]} at step {run.step}")
        run.step += 1
        bar.update(1)
        if run.step % 25 == 0:
            bar.set_postfix(nll=f"{float(nll.detach()):.3f}", base_mse=f"{float(base_loss.detach()):.3f}")
        if args.eval_every > 0 and run.step % args.eval_every == 0 and run.step < args.steps:
            run.flow.eval()
            entry = {
                "step": run.step,
                "train_nll_batch": float(nll.detach()),
                "held_out_nll": _mean_nll(run.flow.cpu(), held_out_now()),
            }
            run.flow.to(device)
            run.history.append(entry)
            bar.write(f"step {run.step}: held-out NLL {entry['held_out_nll']:.3f}")
        if args.checkpoint_every > 0 and run.step % args.checkpoint_every == 0:
            _save_state(run, state_path, ctx)
    bar.close()
    _save_state(run, state_path, ctx)


def train(args: Args) -> dict[str, Any]:
    """Run the whole job (module docstring); returns the metrics written to ``metrics.json``.

    The two modes differ only in where the context comes from (:class:`_Context`) and in the
    objective of a step (:class:`_FrozenObjective`, :class:`_FinetuneObjective`).
    """
    import torch

    from clients.harness.dataset import expert_episodes, goal_labelled_episodes, read_manifest, split_episodes

    finetune = args.finetune_perception
    if finetune and args.context != "perception":
        raise ValueError("--finetune-perception needs --context perception and --perception CHECKPOINT")
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    paths = output_paths(args.out)
    progress = not args.quiet
    t0 = time.monotonic()
    device = torch.device(args.device)
    ctx = _load_context(args, device)

    full_manifest = read_manifest(args.data)
    manifest, not_expert = expert_episodes(full_manifest)
    labelled = goal_labelled_episodes(full_manifest, args.horizon) if args.on_policy else []
    skipped = sorted(set(not_expert) - set(labelled))
    if skipped:
        print(
            f"dgp train goal-flow: skipping {len(skipped)} episodes not driven by the expert "
            f"(their future is not a demonstration{'' if args.on_policy else '; --on-policy takes those with goal labels'}): "
            f"{', '.join(skipped[:5])}{' ...' if len(skipped) > 5 else ''}"
        )
    if args.on_policy and not labelled:
        raise ValueError(
            f"{args.data}: --on-policy, but no on-policy episodes with goal labels at horizon {args.horizon}"
        )
    if args.on_policy and finetune:
        raise ValueError(
            "--on-policy with --finetune-perception is not supported (the image batches read expert episodes)"
        )
    if not manifest["episodes"]:
        raise ValueError(f"{args.data}: no expert-driven episodes (goal-flow training imitates the expert)")
    cameras = {e["name"]: e.get("camera") for e in manifest["episodes"]}
    train_eps, held_eps = split_episodes(manifest, args.holdout_fraction, args.split_seed)
    if not held_eps:
        raise ValueError(f"{args.data}: need at least 2 episodes for a held-out split by episode")
    train_eps = sorted(train_eps + labelled)
    # fine-tuning reads the training goals alone here (the normaliser), and embeds the held-out
    # frames with the encoder as it is when they are evaluated
    train_data = load_goal_data(args, train_eps, ctx.runtime, progress, contexts=not finetune)
    held_data = load_goal_data(args, held_eps, ctx.runtime, progress, contexts=not finetune)
    if len(train_data) < 2:
        raise ValueError(f"only {len(train_data)} training frames")

    def held_out_now() -> GoalData:
        if ctx.net is None:
            return held_data
        return load_goal_data(
            args, held_eps, _EvalEncoder(ctx.net, ctx.precision, args.device), progress=False
        )

    context_dim = ctx.net.config.embedding_dim if finetune else int(train_data.context.shape[1])
    run = _build_run(args, context_dim, train_data.goals, ctx.net, device)
    if args.resume:
        _resume(run, paths["state"], ctx, device)
    objective: Any
    if finetune:
        objective = _FinetuneObjective(run, args, train_eps, cameras, ctx)
    else:
        objective = _FrozenObjective(run, train_data, device)
    _optimise(run, objective, args, held_out_now, paths["state"], ctx)
    return _finish(args, run, ctx, objective, paths, manifest, train_eps, held_eps, train_data, held_data, t0)


def _finish(
    args: Args,
    run: _Run,
    ctx: _Context,
    objective: Any,
    paths: dict[str, Path],
    manifest: dict[str, Any],
    train_eps: list[str],
    held_eps: list[str],
    train_data: GoalData,
    held_data: GoalData,
    t0: float,
) -> dict[str, Any]:
    """Write the checkpoint(s), evaluate on the held-out episodes, write metrics, args and figure."""
    finetune = ctx.net is not None
    perception_version = ctx.version
    finetune_metrics: dict[str, Any] | None = None
    if finetune:
        probe_final = _probe(ctx.net, run.flow, *objective.probe, args, ctx.precision)
        perception_version = ctx.net.cpu().eval().save(paths["perception"], half=True)
        from services.perception.inference import PerceptionRuntime

        # the held-out contexts as served: the saved (float16) checkpoint through the runtime
        runtime = PerceptionRuntime.from_checkpoint(paths["perception"], compile=False)
        held_data = load_goal_data(args, held_eps, runtime, not args.quiet)
        finetune_metrics = {
            "training_precision": ctx.precision,
            "held_out_precision": runtime.precision,
            "probe_frames": int(objective.probe[1].shape[0]),
            "probe_initial": objective.probe_initial,
            "probe_final": probe_final,
        }
    flow, baseline, losses = run.flow.cpu().eval(), run.baseline.cpu().eval(), run.losses
    version = flow.save(paths["checkpoint"])
    _add_metadata(
        paths["checkpoint"],
        {
            "horizon_steps": str(args.horizon),
            "dt_s": str(STEP_S),
            "context": args.context,
            "perception_model_version": perception_version,
        },
    )
    metrics, fig_data = evaluate(flow, baseline, held_data, args, seed=args.seed)
    window = max(1, min(20, len(losses) // 5))
    metrics = {
        "model_version": version,
        "context": args.context,
        "context_is_stand_in": args.context == "state",
        "perception_model_version": perception_version,
        "perception_initial_model_version": ctx.version,
        "finetuned_perception": finetune,
        "encoder_precision": ctx.runtime.precision if ctx.runtime is not None else ctx.precision,
        "perception_checkpoint": str(paths["perception"]) if finetune else args.perception,
        "horizon_steps": args.horizon,
        "steps": run.step,
        "train_episodes": train_eps,
        "held_out_episodes": held_eps,
        "train_frames": len(train_data),
        "train_nll_initial": None if finetune else objective.initial_nll,
        "train_nll_final": None if finetune else _mean_nll(flow, train_data),
        "train_loss_first": float(np.mean(losses[:window])) if losses else None,
        "train_loss_last": float(np.mean(losses[-window:])) if losses else None,
        "train_loss_window": window,
        "finetune": finetune_metrics,
        "held_out": metrics,
        "history": run.history,
        "wall_s": time.monotonic() - t0,
    }
    write_json(paths["args"], dataclasses.asdict(args))
    write_json(paths["metrics"], metrics)
    if args.figure and fig_data:
        fig_data["town"] = road_map(fig_data["frame"][0].rsplit("_", 1)[0])  # the frame's own town
        _figure(paths["figure"], fig_data, args)
    return metrics


def main(argv: list[str] | None = None) -> int:
    """``dgp train goal-flow``; returns the exit status."""
    args = parse_args(argv)
    try:
        metrics = train(args)
    except (ValueError, FileNotFoundError, FloatingPointError) as exc:
        print(f"dgp train goal-flow: {exc}", file=sys.stderr)
        return 2
    h = metrics["held_out"]
    print(
        f"goal-flow {metrics['model_version']} ({metrics['context']} context): held-out NLL {h['nll']:.3f}, "
        f"minFDE@{h['k']} {h['min_fde_at_k']:.2f} m, FDE@1 {h['fde_at_1']:.2f} m, "
        f"baseline FDE {h['baseline_fde']:.2f} m, junction coverage {h['junction_coverage']} "
        f"({h['junction_frames']} junction frames) -> {args.out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
