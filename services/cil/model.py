r"""The conditional-imitation baseline's head: the command regressed from the scene embedding.

Conditional imitation learning (CIL, Codevilla et al. 2018) maps an observation and a high-level
command straight to the controls. Here the observation is the frozen perception's embedding
``m`` (``SceneEmbedding.values``, 256-d) and the command is the route, which ``m`` already
encodes (its waypoint channel and route vector), so one branch suffices. Beside ``m`` the head
sees the ego speed ``v`` and the route's target speed ``v_ref`` (both in the ``SceneEmbedding``):

.. math::
    x = [m,\; v / s_v,\; v_{ref} / s_v] \in \mathbb{R}^{D+2}, \qquad
    u = (x - \mu) \oslash \sigma, \qquad
    [\hat\delta, \hat a] = \tanh(W_L\, \phi(\cdots \phi(W_1 u + b_1) \cdots) + b_L)

with the speed scale ``s_v`` (10 m/s), a per-feature standardisation ``(\mu, \sigma)`` fitted on
the training inputs (:meth:`CilHead.fit_normaliser`; the identity until fitted), an MLP with
activation ``\phi`` and a ``tanh`` output, so both outputs lie in ``(-1, 1)``:

* ``\hat\delta``: the normalised steer command (``NormalisedControl.steer``),
* ``\hat a``: one longitudinal value, split as ``throttle = max(a, 0)``, ``brake = max(-a, 0)``
  (:func:`command_from_output`; the expert never presses both at once, so its label is
  ``a = throttle - brake``).

Training (``training/cil.py``) minimises the mean squared error of ``[\hat\delta, \hat a]`` against
the expert's clean command. Checkpoints are one safetensors file in the layout of
:mod:`services.runtime.checkpoints` (format ``dgp.cil``, ``model_version = "cil-<sha256[:12]>"``
over config and tensors, checked on load; metadata ``perception_model_version``: the perception
whose embeddings the head was trained on). Loading never unpickles.

Example:
    >>> import torch
    >>> head = CilHead(CilConfig(embedding_dim=8, hidden=(16,)))
    >>> out = head(torch.zeros(3, 8), torch.full((3,), 5.0), torch.full((3,), 9.0))
    >>> out.shape, bool(out.abs().max() < 1.0)
    (torch.Size([3, 2]), True)
    >>> command_from_output(0.2, -0.5)
    NormalisedControl(throttle=0.0, brake=0.5, steer=0.2)
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from services.core.types import NormalisedControl
from services.runtime import checkpoints

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_FORMAT_VERSION",
    "VERSION_PREFIX",
    "CilConfig",
    "CilHead",
    "command_from_output",
    "read_checkpoint_info",
]

CHECKPOINT_FORMAT = "dgp.cil"
"""Value of the ``format`` metadata key of a CIL checkpoint."""
CHECKPOINT_FORMAT_VERSION = "1"
"""Version of the checkpoint layout; bump when the tensor names or metadata change."""
VERSION_PREFIX = "cil"
"""Prefix of :attr:`CilHead.model_version`."""

_ACTIVATIONS: dict[str, Callable[[], nn.Module]] = {"relu": nn.ReLU, "elu": nn.ELU, "silu": nn.SiLU}


@dataclass(frozen=True)
class CilConfig:
    """Architecture of a :class:`CilHead`; saved in every checkpoint.

    Attributes:
        embedding_dim: length ``D`` of the perception embedding m.
        hidden: hidden layer sizes of the MLP.
        activation: ``"relu"``, ``"elu"`` or ``"silu"``.
        dropout: dropout probability after each hidden layer (training only).
        speed_scale_mps: ``s_v`` [m/s]: the speeds enter as ``v / s_v``.
        min_std: lower bound on a fitted normaliser standard deviation.
    """

    embedding_dim: int = 256
    hidden: tuple[int, ...] = (256, 256)
    activation: str = "relu"
    dropout: float = 0.0
    speed_scale_mps: float = 10.0
    min_std: float = 1e-3

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        if self.embedding_dim < 1:
            raise ValueError(f"embedding_dim must be >= 1, got {self.embedding_dim}")
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"hidden must be positive sizes, got {self.hidden}")
        if self.activation not in _ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(_ACTIVATIONS)}, got {self.activation!r}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        if not (self.speed_scale_mps > 0.0 and self.min_std > 0.0):
            raise ValueError("speed_scale_mps and min_std must be > 0")

    @property
    def input_dim(self) -> int:
        """``D + 2``: the embedding plus the two speeds."""
        return self.embedding_dim + 2

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples become lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> CilConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError``."""
        unknown = set(data) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"unknown CilConfig keys: {sorted(unknown)}")
        return cls(**data)


def command_from_output(steer: float, a: float) -> NormalisedControl:
    r"""The normalised command of one head output: ``throttle = max(a, 0)``, ``brake = max(-a, 0)``,
    ``steer``; each clipped to its range (``[0, 1]``, ``[-1, 1]``) against rounding."""
    a = float(np.clip(a, -1.0, 1.0))
    return NormalisedControl(throttle=max(a, 0.0), brake=max(-a, 0.0), steer=float(np.clip(steer, -1.0, 1.0)))


class CilHead(nn.Module):
    """MLP ``[m, v, v_ref] -> [steer, a]`` in ``(-1, 1)`` (module docstring).

    Shapes: embeddings ``(B, D)``, speeds ``(B,)`` [m/s] (or scalars, broadcast); output
    ``(B, 2)`` ``[steer, a]``. Buffers ``input_mean`` / ``input_std`` ``(D + 2,)`` hold the fitted
    standardisation (stored in float32 even in a float16 checkpoint).
    """

    input_mean: Tensor
    input_std: Tensor

    def __init__(self, config: CilConfig | None = None) -> None:
        super().__init__()
        cfg = config or CilConfig()
        self.config = cfg
        act = _ACTIVATIONS[cfg.activation]
        layers: list[nn.Module] = []
        width = cfg.input_dim
        for h in cfg.hidden:
            layers += [nn.Linear(width, h), act()]
            if cfg.dropout > 0.0:
                layers.append(nn.Dropout(cfg.dropout))
            width = h
        layers.append(nn.Linear(width, 2))
        self.mlp = nn.Sequential(*layers)
        self.register_buffer("input_mean", torch.zeros(cfg.input_dim))
        self.register_buffer("input_std", torch.ones(cfg.input_dim))
        self._model_version: str | None = None

    # ------------------------------------------------------------------ forward
    def features(
        self, embedding: Tensor, speed_mps: Tensor | float, target_speed_mps: Tensor | float
    ) -> Tensor:
        """The raw input ``x = [m, v / s_v, v_ref / s_v]`` ``(B, D + 2)``; ``ValueError`` on a wrong
        embedding width."""
        m = torch.as_tensor(embedding, dtype=self.input_mean.dtype)
        if m.ndim == 1:
            m = m.unsqueeze(0)
        if m.ndim != 2 or m.shape[1] != self.config.embedding_dim:
            raise ValueError(f"embedding must be (B, {self.config.embedding_dim}), got {tuple(m.shape)}")
        scale = self.config.speed_scale_mps
        v = torch.as_tensor(speed_mps, dtype=m.dtype).reshape(-1).expand(m.shape[0]) / scale
        v_ref = torch.as_tensor(target_speed_mps, dtype=m.dtype).reshape(-1).expand(m.shape[0]) / scale
        return torch.cat([m, v[:, None], v_ref[:, None]], dim=1)

    def forward(
        self, embedding: Tensor, speed_mps: Tensor | float, target_speed_mps: Tensor | float
    ) -> Tensor:
        """``[steer, a]`` ``(B, 2)`` in ``(-1, 1)``."""
        x = self.features(embedding, speed_mps, target_speed_mps)
        return torch.tanh(self.mlp((x - self.input_mean) / self.input_std))

    @torch.inference_mode()
    def act(
        self, embedding: np.ndarray | Tensor, speed_mps: float, target_speed_mps: float
    ) -> NormalisedControl:
        """The command for one embedding ``(D,)`` and its speeds (eval mode is the caller's)."""
        steer, a = self(embedding, speed_mps, target_speed_mps)[0].tolist()
        return command_from_output(steer, a)

    @torch.no_grad()
    def fit_normaliser(self, embeddings: Tensor, speed_mps: Tensor, target_speed_mps: Tensor) -> None:
        """Set ``input_mean`` / ``input_std`` (population std, at least ``min_std``) from training
        inputs ``(N, D)``, ``(N,)``, ``(N,)``."""
        x = self.features(embeddings, speed_mps, target_speed_mps).double()
        if x.shape[0] < 2:
            raise ValueError(f"need at least 2 samples to fit the normaliser, got {x.shape[0]}")
        self.input_mean.copy_(x.mean(0))
        self.input_std.copy_(x.std(0, correction=0).clamp_min(self.config.min_std))

    # --------------------------------------------------------------- checkpoint
    @property
    def model_version(self) -> str:
        """``cil-<sha256[:12]>`` of the checkpoint this head was saved to or loaded from; for a head
        never saved, of its current (float32) weights."""
        if self._model_version is not None:
            return self._model_version
        return checkpoints.content_version(VERSION_PREFIX, self.config.to_dict(), self._tensors())

    def save(
        self, path: str | os.PathLike[str], *, perception_model_version: str = "", half: bool = False
    ) -> str:
        """Write a safetensors checkpoint atomically; returns the model version.

        ``half=True`` stores the MLP weights as float16 (the normaliser stays float32); they are
        cast back on load. Metadata beside the hashed content: ``weights_dtype`` and
        ``perception_model_version`` (the embeddings' model; empty = unknown).
        """
        version = checkpoints.save_checkpoint(
            path,
            self._tensors(half),
            format=CHECKPOINT_FORMAT,
            format_version=CHECKPOINT_FORMAT_VERSION,
            config=self.config.to_dict(),
            prefix=VERSION_PREFIX,
            extra_metadata={
                "weights_dtype": "float16" if half else "float32",
                "perception_model_version": str(perception_model_version),
            },
        )
        self._model_version = version
        return version

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> CilHead:
        """Load a checkpoint written by :meth:`save` (float32, eval mode); ``ValueError`` if it is
        not a CIL checkpoint or its content hash does not match (a tampered or corrupted file)."""
        info = read_checkpoint_info(path)
        config = CilConfig.from_dict(info["config"])
        tensors = checkpoints.load_checkpoint_tensors(path, info, prefix=VERSION_PREFIX)
        model = cls(config)
        checkpoints.load_state_into(model, tensors, source=path)
        model._model_version = info["model_version"]
        return model.eval()

    def _tensors(self, half: bool = False) -> dict[str, Tensor]:
        return checkpoints.state_tensors(self, half, keep=("input_",))


def read_checkpoint_info(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Metadata of a CIL checkpoint without loading its weights: ``format``, ``format_version``,
    ``config`` (dict), ``model_version``, ``weights_dtype``, ``perception_model_version``;
    ``ValueError`` if the file is not a CIL checkpoint of a known version."""
    return checkpoints.read_checkpoint_metadata(
        path, format=CHECKPOINT_FORMAT, format_version=CHECKPOINT_FORMAT_VERSION, kind="cil"
    )
