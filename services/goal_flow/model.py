r"""Conditional normalising flow over Frenet goals: :math:`p_\theta(x_{goal} \mid m)` (docs/design.md §1.2).

A goal is ``x = [s_m, d_m, speed_mps, dyaw_rad]`` in the route's Frenet frame (arc length [m],
signed lateral offset [m], speed [m/s], yaw minus the route heading [rad]); the context ``m`` is
the perception embedding (``context_dim = 256`` by default). The model is the composition

.. math::
    u = (x - \mu) / \sigma, \qquad h = E(m), \qquad z = f_\theta(u \mid h), \qquad z \sim N(0, I)

with a fitted per-feature standardisation (:class:`GoalNormaliser`), an optional context encoder
MLP ``E`` and a zuko masked autoregressive flow ``f`` (MAF: affine, NSF: rational-quadratic
spline transforms). The change of variables gives the density in the original units,

.. math::
    \log p(x \mid m) = \log N(f(u \mid h); 0, I) + \log |\det \partial f / \partial u|
        - \sum_i \log \sigma_i .

Sampling draws ``z`` and inverts ``f`` (sequential over the 4 features for a fully
autoregressive transform). :meth:`GoalFlow.sample` conditions the flow on one context once
(:meth:`GoalFlow.condition`: encoder output, the context's share of every hyper-network's
first layer, masked weights) and then produces ``K`` goals and their log-densities in one
batched pass. The Cartesian states of the goals come from ``services.core.frenet``
(``frenet_to_states``), not from this module.

Checkpoints are one safetensors file: the weights (optionally float16), the config and a
content hash (:attr:`GoalFlow.model_version`) in its metadata. Loading never unpickles.

Example:
    >>> import torch
    >>> flow = GoalFlow(GoalFlowConfig())
    >>> goals, log_prob = flow.sample(torch.randn(256), num_goals=64)
    >>> goals.shape, log_prob.shape
    (torch.Size([64, 4]), torch.Size([64]))
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
import zuko
from torch import Tensor, nn
from zuko.flows.autoregressive import MaskedAutoregressiveTransform
from zuko.nn import MaskedLinear
from zuko.transforms import MonotonicAffineTransform
from zuko.utils import unpack

from services.runtime import checkpoints

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_FORMAT_VERSION",
    "GoalFlowConfig",
    "GoalNormaliser",
    "GoalFlow",
    "ConditionedGoalFlow",
    "read_checkpoint_info",
]

CHECKPOINT_FORMAT = "dgp.goal_flow"
"""Value of the ``format`` metadata key of a goal-flow checkpoint."""
CHECKPOINT_FORMAT_VERSION = "1"
"""Version of the checkpoint layout; bump when the tensor names or metadata change."""

_ACTIVATIONS: dict[str, Callable[[], nn.Module]] = {"relu": nn.ReLU, "elu": nn.ELU, "silu": nn.SiLU}
_FLOWS = ("maf", "nsf")
_MAX_NUM_GOALS = 65536
_LOG_2PI = math.log(2.0 * math.pi)
_AFFINE_LOG_SLOPE = math.log(1e-3)  # zuko MonotonicAffineTransform's default minimum slope


@dataclass(frozen=True)
class GoalFlowConfig:
    """Architecture of a :class:`GoalFlow`; saved in every checkpoint.

    Attributes:
        context_dim: length of the context vector m (the perception embedding).
        goal_dim: length of a goal (4 for ``[s_m, d_m, speed_mps, dyaw_rad]``).
        flow: ``"maf"`` (affine autoregressive transforms) or ``"nsf"`` (monotonic
            rational-quadratic splines on ``[-5, 5]`` in normalised units).
        transforms: number of autoregressive transforms (feature order alternates).
        hidden_features: hidden layer sizes of each transform's masked hyper-network.
        context_encoder: hidden sizes of the context encoder MLP (each ``Linear`` followed by
            the activation); ``()`` feeds the raw context to the flow.
        activation: ``"relu"``, ``"elu"`` or ``"silu"``, for encoder and hyper-networks.
        bins: spline bins per feature (NSF only).
        min_std: lower bound on a fitted normaliser standard deviation (goal units).
    """

    context_dim: int = 256
    goal_dim: int = 4
    flow: str = "maf"
    transforms: int = 3
    hidden_features: tuple[int, ...] = (128, 128)
    context_encoder: tuple[int, ...] = (128,)
    activation: str = "relu"
    bins: int = 8
    min_std: float = 1e-3

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden_features", tuple(int(h) for h in self.hidden_features))
        object.__setattr__(self, "context_encoder", tuple(int(h) for h in self.context_encoder))
        if self.flow not in _FLOWS:
            raise ValueError(f"flow must be one of {_FLOWS}, got {self.flow!r}")
        if self.activation not in _ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(_ACTIVATIONS)}, got {self.activation!r}")
        if self.context_dim < 1 or self.goal_dim < 2:
            raise ValueError(
                f"need context_dim >= 1 and goal_dim >= 2, got {self.context_dim}, {self.goal_dim}"
            )
        if self.transforms < 1 or self.bins < 2:
            raise ValueError(f"need transforms >= 1 and bins >= 2, got {self.transforms}, {self.bins}")
        if not self.hidden_features or min(self.hidden_features) < 1:
            raise ValueError(f"hidden_features must be positive sizes, got {self.hidden_features}")
        if self.context_encoder and min(self.context_encoder) < 1:
            raise ValueError(f"context_encoder must be positive sizes, got {self.context_encoder}")
        if not self.min_std > 0.0:
            raise ValueError(f"min_std must be > 0, got {self.min_std}")

    @property
    def flow_context_dim(self) -> int:
        """Length of the context the flow itself sees (the encoder output, or ``context_dim``)."""
        return self.context_encoder[-1] if self.context_encoder else self.context_dim

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples become lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> GoalFlowConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError``."""
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown GoalFlowConfig keys: {sorted(unknown)}")
        return cls(**data)


class GoalNormaliser(nn.Module):
    r"""Per-feature standardisation ``u = (x - mean) / std`` of goals, fitted on training goals.

    The map's log-determinant is :math:`\log|\det \partial u / \partial x| = -\sum_i \log \sigma_i`
    (constant), which :class:`GoalFlow` adds so that densities are in the original units
    (per m, per m/s, per rad). Unfitted it is the identity (mean 0, std 1).

    Example:
        >>> norm = GoalNormaliser(2)
        >>> norm.fit(torch.tensor([[0.0, 10.0], [2.0, 14.0]]))
        >>> norm.mean.tolist(), norm.std.tolist()
        ([1.0, 12.0], [1.0, 2.0])
    """

    mean: Tensor
    std: Tensor

    def __init__(self, dim: int, min_std: float = 1e-3) -> None:
        super().__init__()
        self.min_std = float(min_std)
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))

    @torch.no_grad()
    def fit(self, goals: Tensor | np.ndarray) -> None:
        """Set mean and (population) std per feature from ``goals`` ``(N, dim)``; std >= ``min_std``."""
        x = _checked(goals, "goals", (None, self.mean.shape[0]))
        if x.shape[0] < 2:
            raise ValueError(f"need at least 2 goals to fit the normaliser, got {x.shape[0]}")
        x = x.to(torch.float64)
        self.mean.copy_(x.mean(0))
        self.std.copy_(x.std(0, correction=0).clamp_min(self.min_std))

    def forward(self, goals: Tensor) -> Tensor:
        """Normalised goals ``(goals - mean) / std``."""
        return (goals - self.mean) / self.std

    def inverse(self, u: Tensor) -> Tensor:
        """Goals in original units ``mean + std * u``."""
        return self.mean + self.std * u

    def log_abs_det(self) -> Tensor:
        r"""``log|det du/dx| = -sum_i log std_i`` (a scalar)."""
        return -self.std.log().sum()


class GoalFlow(nn.Module):
    """Conditional normalising flow ``p(goal | context)`` over Frenet goals, in original units.

    Shapes: goals ``(B, goal_dim)`` ``[s_m, d_m, speed_mps, dyaw_rad]``, contexts
    ``(B, context_dim)``; a single context ``(context_dim,)`` or ``(1, context_dim)`` is
    broadcast over the batch. Inputs must be finite; violations raise ``ValueError``.

    Example:
        >>> flow = GoalFlow(GoalFlowConfig(context_dim=8, hidden_features=(16,), context_encoder=()))
        >>> flow.log_prob(torch.zeros(3, 4), torch.zeros(3, 8)).shape
        torch.Size([3])
    """

    def __init__(self, config: GoalFlowConfig | None = None) -> None:
        super().__init__()
        cfg = config or GoalFlowConfig()
        self.config = cfg
        act = _ACTIVATIONS[cfg.activation]
        layers: list[nn.Module] = []
        width = cfg.context_dim
        for h in cfg.context_encoder:
            layers += [nn.Linear(width, h), act()]
            width = h
        self.context_encoder = nn.Sequential(*layers)
        common: dict[str, Any] = {
            "transforms": cfg.transforms,
            "hidden_features": cfg.hidden_features,
            "activation": act,
        }
        if cfg.flow == "maf":
            self.flow: zuko.flows.Flow = zuko.flows.MAF(cfg.goal_dim, cfg.flow_context_dim, **common)
        else:
            self.flow = zuko.flows.NSF(cfg.goal_dim, cfg.flow_context_dim, bins=cfg.bins, **common)
        self.normaliser = GoalNormaliser(cfg.goal_dim, cfg.min_std)
        self._model_version: str | None = None

    # ------------------------------------------------------------------ density
    def encode(self, context: Tensor) -> Tensor:
        """Context encoder output ``(B, flow_context_dim)`` for contexts ``(B, context_dim)``."""
        return self.context_encoder(context)

    def transform(self, goals: Tensor, context: Tensor) -> tuple[Tensor, Tensor]:
        """Map goals to the base: ``z = f(normalise(goals) | E(context))`` and ``log|det dz/dgoals|``.

        Returns ``z`` ``(B, goal_dim)`` and the log-determinant ``(B,)`` of the whole map from
        original units, normaliser included.
        """
        x, c = self._batch(goals, context)
        z, ladj = self.flow(self.encode(c)).transform.call_and_ladj(self.normaliser(x))
        return z, ladj + self.normaliser.log_abs_det()

    def inverse(self, z: Tensor, context: Tensor) -> Tensor:
        """Goals in original units from base points ``z`` ``(B, goal_dim)``: the inverse of :meth:`transform`."""
        zz, c = self._batch(z, context, name="z")
        u = self.flow(self.encode(c)).transform.inv(zz)
        return self.normaliser.inverse(u)

    def log_prob(self, goals: Tensor, context: Tensor) -> Tensor:
        """``log p(goals | context)`` ``(B,)`` in the original units (nats per m² · m/s · rad)."""
        z, ladj = self.transform(goals, context)
        return _std_normal_log_prob(z) + ladj

    # ----------------------------------------------------------------- sampling
    @torch.inference_mode()
    def condition(self, context: Tensor | np.ndarray) -> ConditionedGoalFlow:
        """Precompute everything that depends only on one ``context`` ``(context_dim,)``/``(1, context_dim)``."""
        c = _checked(context, "context", (self.config.context_dim,), allow_leading_one=True)
        c = c.to(self._dtype())
        return ConditionedGoalFlow(self, self.encode(c))

    @torch.inference_mode()
    def condition_batch(self, contexts: Tensor | np.ndarray) -> ConditionedGoalFlow:
        """:meth:`condition` for ``B`` contexts ``(B, context_dim)`` at once: its :meth:`sample`
        draws ``(B, K, goal_dim)`` goals, row ``b`` from ``p(. | contexts[b])``."""
        c = _checked(contexts, "contexts", (None, self.config.context_dim)).to(self._dtype())
        return ConditionedGoalFlow(self, self.encode(c), batched=True)

    @torch.inference_mode()
    def sample(
        self, context: Tensor | np.ndarray, num_goals: int, generator: torch.Generator | None = None
    ) -> tuple[Tensor, Tensor]:
        """Draw ``num_goals`` goals ``(K, goal_dim)`` and their ``log_prob`` ``(K,)`` for one context.

        Equivalent to ``x ~ p(. | context)`` followed by :meth:`log_prob` on ``x``, in one pass
        (goals in original units; convert them with ``services.core.frenet.frenet_to_states``).
        """
        return self.condition(context).sample(num_goals, generator)

    # --------------------------------------------------------------- checkpoint
    def fit_normaliser(self, goals: Tensor | np.ndarray) -> None:
        """Fit the goal normaliser on training goals ``(N, goal_dim)`` (call before training)."""
        self.normaliser.fit(goals)

    @property
    def model_version(self) -> str:
        """``goal-flow-<flow>-<sha256[:12]>`` of the checkpoint this model was saved to or loaded
        from; for a model never saved, of its current weights (float32)."""
        if self._model_version is not None:
            return self._model_version
        return checkpoints.content_version(
            _version_prefix(self.config), self.config.to_dict(), self._tensors()
        )

    def save(self, path: str | os.PathLike[str], half: bool = False) -> str:
        """Write a safetensors checkpoint atomically; returns the model version.

        ``half=True`` stores the flow and encoder weights as float16 (normaliser and masks keep
        their dtype); they are cast back to float32 on load. The layout and the hash are those of
        :mod:`services.runtime.checkpoints`, plus the metadata key ``weights_dtype``.
        """
        version = checkpoints.save_checkpoint(
            path,
            self._tensors(half),
            format=CHECKPOINT_FORMAT,
            format_version=CHECKPOINT_FORMAT_VERSION,
            config=self.config.to_dict(),
            prefix=_version_prefix(self.config),
            extra_metadata={"weights_dtype": "float16" if half else "float32"},
        )
        self._model_version = version
        return version

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> GoalFlow:
        """Load a checkpoint written by :meth:`save` (float32, eval mode); verifies its content hash."""
        info = read_checkpoint_info(path)
        config = GoalFlowConfig.from_dict(info["config"])
        tensors = checkpoints.load_checkpoint_tensors(path, info, prefix=_version_prefix(config))
        model = cls(config)
        checkpoints.load_state_into(model, tensors, source=path)
        model._model_version = info["model_version"]
        return model.eval()

    # ------------------------------------------------------------------ helpers
    def _tensors(self, half: bool = False) -> dict[str, Tensor]:
        """State dict as contiguous CPU tensors; with ``half``, flow/encoder floats as float16
        (the normaliser keeps its dtype)."""
        return checkpoints.state_tensors(self, half, keep=("normaliser.",))

    def _dtype(self) -> torch.dtype:
        return self.normaliser.mean.dtype

    def _batch(self, x: Tensor, context: Tensor, name: str = "goals") -> tuple[Tensor, Tensor]:
        dtype = self._dtype()
        xx = _checked(x, name, (None, self.config.goal_dim)).to(dtype)
        c = _checked(context, "context", (None, self.config.context_dim), allow_unbatched=True).to(dtype)
        if c.shape[0] == 1 and xx.shape[0] != 1:
            c = c.expand(xx.shape[0], -1)
        elif c.shape[0] != xx.shape[0]:
            raise ValueError(f"batch sizes disagree: {name} {xx.shape[0]}, context {c.shape[0]}")
        return xx, c


class ConditionedGoalFlow:
    r"""A :class:`GoalFlow` fixed to one context, for fast repeated sampling.

    For every autoregressive transform the context's contribution to the first hyper-network
    layer, :math:`W_c h + b`, and the masked weights are computed once; sampling then inverts
    each transform with ``passes`` evaluations of the (context-free) rest of the network:

    .. math:: u^{(p+1)} = g^{-1}(y; \phi(u^{(p)})), \quad p = 0, \dots, P - 1,

    where pass ``p`` fixes the features of autoregressive rank ``p``. The parameters
    :math:`\phi` of the last pass depend only on already-exact features, so they also give
    the exact log-determinant without a further network evaluation. The weights are
    snapshotted: build a new one after the model changes.
    """

    def __init__(self, model: GoalFlow, encoded_context: Tensor, batched: bool = False) -> None:
        self._normaliser_mean = model.normaliser.mean.clone()
        self._normaliser_std = model.normaliser.std.clone()
        self._normaliser_ladj = model.normaliser.log_abs_det()
        self._dim = model.config.goal_dim
        h = encoded_context if batched else encoded_context.reshape(-1)
        self._batch = int(h.shape[0]) if batched else None
        self._stages = [_Stage(t, h) for t in model.flow.transform.transforms]

    def sample(self, num_goals: int, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        """``num_goals`` goals ``(K, goal_dim)`` in original units and their ``log_prob`` ``(K,)``;
        for a batch of ``B`` contexts (:meth:`GoalFlow.condition_batch`) ``(B, K, goal_dim)`` and
        ``(B, K)``, the base noise drawn as one ``(B, K, goal_dim)`` tensor (with torch's CPU
        generator, the numbers ``B`` draws of ``(K, goal_dim)`` would give in turn when
        ``K * goal_dim`` is a multiple of 16)."""
        if isinstance(num_goals, bool) or not isinstance(num_goals, int | np.integer):
            raise ValueError(f"num_goals must be an int, got {type(num_goals).__name__}")
        if not 1 <= num_goals <= _MAX_NUM_GOALS:
            raise ValueError(f"num_goals must be in [1, {_MAX_NUM_GOALS}], got {num_goals}")
        with torch.inference_mode():
            mean = self._normaliser_mean
            shape = (
                (int(num_goals), self._dim)
                if self._batch is None
                else (self._batch, int(num_goals), self._dim)
            )
            z = torch.randn(*shape, generator=generator, dtype=mean.dtype)
            log_prob = _std_normal_log_prob(z) + self._normaliser_ladj
            y = z
            for stage in reversed(self._stages):
                y, ladj = stage.inverse_and_ladj(y)
                log_prob = log_prob + ladj
            return mean + self._normaliser_std * y, log_prob

    def log_prob(self, goals: Tensor | np.ndarray) -> Tensor:
        """``log p(goals | context)`` in original units, the same as :meth:`GoalFlow.log_prob` with
        this object's context but without encoding it again: goals ``(R, goal_dim)`` give ``(R,)``;
        for a batch of ``B`` contexts, ``(B, R, goal_dim)`` give ``(B, R)`` (row ``b`` under
        context ``b``). One pass per stage, ``u -> f(u; phi(u))`` (the forward of a masked
        autoregressive transform needs no iteration), then ``log N(z) + sum log|det| + log|det|``
        of the normaliser."""
        with torch.inference_mode():
            mean = self._normaliser_mean
            u = (torch.as_tensor(goals, dtype=mean.dtype) - mean) / self._normaliser_std
            ladj = torch.full(u.shape[:-1], float(self._normaliser_ladj), dtype=mean.dtype)
            for stage in self._stages:
                u, stage_ladj = stage.forward_and_ladj(u)
                ladj = ladj + stage_ladj
            return _std_normal_log_prob(u) + ladj


class _Stage:
    """One zuko ``MaskedAutoregressiveTransform`` with its context folded into the first layer."""

    def __init__(self, transform: nn.Module, h: Tensor) -> None:
        if not isinstance(transform, MaskedAutoregressiveTransform):
            raise TypeError(f"unsupported transform {type(transform).__name__}")
        self.univariate = transform.univariate
        self.shapes = transform.shapes
        self.total = transform.total
        self.passes = transform.passes
        layers = list(transform.hyper)
        first = layers[0]
        if not isinstance(first, MaskedLinear):
            raise TypeError("expected a MaskedLinear first hyper-network layer")
        w = first.weight * first.mask
        features = first.in_features - h.shape[-1]
        self.w_in = w[:, :features].contiguous()
        # one context: (hidden,); B contexts: (B, 1, hidden), broadcast over each one's K samples
        self.b_in = F.linear(h, w[:, features:], first.bias)
        if h.ndim == 2:
            self.b_in = self.b_in[:, None, :]
        self.rest: list[Callable[[Tensor], Tensor]] = []
        for layer in layers[1:]:
            if isinstance(layer, MaskedLinear):
                bias = None if layer.bias is None else layer.bias.clone()
                self.rest.append(_masked_linear(layer.weight * layer.mask, bias))
            else:
                self.rest.append(layer)

    def _params(self, x: Tensor) -> Tensor:
        """Hyper-network output ``(..., K, features, total)`` for inputs ``x`` ``(..., K, features)``."""
        phi = F.linear(x, self.w_in, self.b_in) if self.b_in.ndim == 1 else F.linear(x, self.w_in) + self.b_in
        for layer in self.rest:
            phi = layer(phi)
        return phi.unflatten(-1, (-1, self.total))

    def forward_and_ladj(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """``y = f(x)`` and ``log|det df/dx|`` at ``x`` ``(K,)``: one hyper-network pass."""
        phi = self._params(x)
        if self.univariate is MonotonicAffineTransform:
            shift, raw = phi[..., 0], phi[..., 1]
            log_scale = raw / (1.0 + (raw / _AFFINE_LOG_SLOPE).abs())
            return x * torch.exp(log_scale) + shift, log_scale.sum(-1)
        g = self.univariate(*unpack(phi, self.shapes))
        y = g(x)
        return y, g.log_abs_det_jacobian(x, y).sum(-1)

    def inverse_and_ladj(self, y: Tensor) -> tuple[Tensor, Tensor]:
        """``x = f^{-1}(y)`` and the forward ``log|det df/dx|`` at ``x`` ``(K,)``."""
        x = torch.zeros_like(y)
        if self.univariate is MonotonicAffineTransform:
            # zuko's f(x) = exp(a') x + b with the soft-clipped log-scale a' = a / (1 + |a / log slope|)
            for _ in range(self.passes):
                phi = self._params(x)
                shift, raw = phi[..., 0], phi[..., 1]
                log_scale = raw / (1.0 + (raw / _AFFINE_LOG_SLOPE).abs())
                x = (y - shift) * torch.exp(-log_scale)
            return x, log_scale.sum(-1)
        for _ in range(self.passes):
            g = self.univariate(*unpack(self._params(x), self.shapes))
            x = g.inv(y)
        return x, g.log_abs_det_jacobian(x, y).sum(-1)


def _masked_linear(weight: Tensor, bias: Tensor | None) -> Callable[[Tensor], Tensor]:
    def apply(x: Tensor) -> Tensor:
        return F.linear(x, weight, bias)

    return apply


def read_checkpoint_info(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Metadata of a goal-flow checkpoint without loading its weights.

    Returns ``{"format", "format_version", "config" (dict), "model_version", "weights_dtype"}``;
    raises ``ValueError`` if the file is not a goal-flow checkpoint of a known version.
    """
    return checkpoints.read_checkpoint_metadata(
        path, format=CHECKPOINT_FORMAT, format_version=CHECKPOINT_FORMAT_VERSION, kind="goal-flow"
    )


def _std_normal_log_prob(z: Tensor) -> Tensor:
    """``log N(z; 0, I)`` summed over the last axis."""
    return -0.5 * (z.square().sum(-1) + z.shape[-1] * _LOG_2PI)


def _version_prefix(config: GoalFlowConfig) -> str:
    """``goal-flow-<flow>``: the model-version prefix (the hash follows, see :mod:`services.runtime.checkpoints`)."""
    return f"goal-flow-{config.flow}"


def _checked(
    value: Tensor | np.ndarray | Sequence[float],
    name: str,
    shape: tuple[int | None, ...],
    allow_unbatched: bool = False,
    allow_leading_one: bool = False,
) -> Tensor:
    """``value`` as a finite floating tensor of ``shape`` (``None`` = any size), else ``ValueError``.

    ``allow_unbatched`` accepts ``shape[1:]`` and adds the batch axis; ``allow_leading_one``
    accepts ``(1, *shape)`` and drops it.
    """
    try:
        t = torch.as_tensor(value)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise ValueError(f"{name} must be a numeric array, got {type(value).__name__}") from exc
    if not (t.is_floating_point() or t.dtype in (torch.int32, torch.int64)):
        raise ValueError(f"{name} must be a real numeric array, got dtype {t.dtype}")
    if allow_unbatched and t.ndim == len(shape) - 1:
        t = t.unsqueeze(0)
    if allow_leading_one and t.ndim == len(shape) + 1 and t.shape[0] == 1:
        t = t[0]
    want = (
        "(" + ", ".join("B" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
    )
    if t.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, t.shape, strict=True)):
        raise ValueError(f"{name} must have shape {want}, got {tuple(t.shape)}")
    if t.numel() == 0:
        raise ValueError(f"{name} must not be empty, got shape {tuple(t.shape)}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} contains NaN or infinite values")
    return t if t.is_floating_point() else t.to(torch.get_default_dtype())
