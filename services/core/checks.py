"""Checks of configuration values shared by the settings dataclasses of core, mpc and perception."""

from __future__ import annotations

import math

__all__ = ["require_non_negative"]


def require_non_negative(config: object, names: tuple[str, ...]) -> None:
    """Raise ``ValueError("<name> must be finite and >= 0, got <value>")`` for the first attribute
    of ``config`` named in ``names`` that is not a finite number ``>= 0``."""
    for name in names:
        value = getattr(config, name)
        if not (math.isfinite(value) and value >= 0.0):
            raise ValueError(f"{name} must be finite and >= 0, got {value}")
