"""Perception (docs/design.md §1.1): front camera + route -> embedding m in R^256.

* :mod:`.model`     — ``PerceptionNet`` (ResNet-18 + self-attention + OFT + route channel +
  encoder, VAE heads for pre-training), ``PerceptionConfig``, safetensors checkpoints.
* :mod:`.oft`       — camera geometry in torch, ``CameraBatch``, ``BevGrid`` and the
  integral-image orthographic feature transform.
* :mod:`.waypoints` — world -> vehicle transform and the one-hot route grid.
* :mod:`.inference` — ``PerceptionRuntime``: compiled bf16 / fp32 batch-1 CPU inference.

The names below are re-exported lazily so that importing the package does not import torch.
"""

from __future__ import annotations

from importlib import import_module
from typing import Any

__all__ = [
    "BevGrid",
    "CameraBatch",
    "OrthographicFeatureTransform",
    "PerceptionConfig",
    "PerceptionNet",
    "PerceptionRuntime",
    "rasterize_waypoints",
    "read_checkpoint_info",
    "waypoints_to_vehicle",
]

_SOURCES = {
    "BevGrid": "oft",
    "CameraBatch": "oft",
    "OrthographicFeatureTransform": "oft",
    "PerceptionConfig": "model",
    "PerceptionNet": "model",
    "read_checkpoint_info": "model",
    "PerceptionRuntime": "inference",
    "rasterize_waypoints": "waypoints",
    "waypoints_to_vehicle": "waypoints",
}


def __getattr__(name: str) -> Any:
    if name in _SOURCES:
        return getattr(import_module(f"services.perception.{_SOURCES[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
