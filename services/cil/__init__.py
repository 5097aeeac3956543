"""The conditional-imitation (CIL) baseline: a head that regresses the command from the embedding.

``services.cil.model`` holds the pure model (:class:`CilHead`, :class:`CilConfig`);
``service.py`` is the thin zenoh shell around it (``dgp serve cil``). The names below are
re-exported lazily so that importing the package does not import torch.
"""

from __future__ import annotations

from typing import Any

__all__ = ["CilConfig", "CilHead", "command_from_output", "read_checkpoint_info"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from services.cil import model

        return getattr(model, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
