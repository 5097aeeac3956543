"""Writing a training run's artefacts: one way for every script, always atomic.

A run writes its inference checkpoint (each model's own ``save``, atomic through
:mod:`services.runtime.checkpoints`), its arguments and metrics as JSON (:func:`write_json`) and a
resumable training state (:func:`save_torch_state`). Every write goes to a temporary file in
the target's folder and is renamed over it, so a run killed mid-write leaves the previous
artefact, never a torn one, and ``--resume`` always finds a readable state.

>>> import json, tempfile
>>> from pathlib import Path
>>> path = Path(tempfile.mkdtemp()) / "m.metrics.json"
>>> write_json(path, {"b": 1, "a": [0.5]})
>>> json.loads(path.read_text())
{'a': [0.5], 'b': 1}
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

__all__ = ["save_torch_state", "to_device", "write_json"]


def write_json(path: str | Path, data: Any, *, sort_keys: bool = True) -> None:
    """``data`` as indented JSON (2 spaces, a final newline), written atomically."""
    from services.runtime.checkpoints import atomic_write_bytes

    atomic_write_bytes(Path(path), (json.dumps(data, indent=2, sort_keys=sort_keys) + "\n").encode())


def save_torch_state(path: str | Path, state: dict[str, Any]) -> None:
    """A resumable training state (tensors and plain containers only, so that it loads with
    ``torch.load(..., weights_only=True)``), written atomically."""
    import torch

    from services.runtime.checkpoints import atomic_replace

    atomic_replace(Path(path), lambda tmp: torch.save(state, tmp))


def to_device(batch: dict[str, Any], device: str) -> dict[str, Any]:
    """A batch dict with every tensor moved to ``device`` (other values as they are)."""
    return {k: v.to(device) if hasattr(v, "to") and not isinstance(v, str) else v for k, v in batch.items()}
