"""The learning-rate schedule the training scripts share.

.. math::
    \\eta(k) = \\eta_{peak} (k + 1) / W \\quad (k < W), \\qquad
    \\eta(k) = \\eta_{peak} \\left(0.1 + 0.45 (1 + \\cos(\\pi \\min(1, (k - W) / (K - W))))\\right)

a linear warm-up over ``W`` steps, then a cosine decay from the peak to a tenth of it at step
``K``.

>>> [round(warmup_cosine_lr(1.0, k, steps=10, warmup=2), 3) for k in (0, 1, 2, 6, 10)]
[0.5, 1.0, 1.0, 0.55, 0.1]
"""

from __future__ import annotations

import math

__all__ = ["warmup_cosine_lr"]


def warmup_cosine_lr(peak: float, step: int, steps: int, warmup: int = 0) -> float:
    """Learning rate at ``step`` (0-based) of ``steps`` (see the module docstring)."""
    if step < warmup:
        return peak * (step + 1) / warmup
    frac = (step - warmup) / max(1, steps - warmup)
    return peak * (0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * min(1.0, frac))))
