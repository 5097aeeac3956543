"""What ``/proc/cpuinfo`` says about this CPU: its feature flags and model name (Linux; other
systems get ``None`` and the callers fall back to torch's own capability report)."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["CPUINFO", "cpu_flags", "cpu_model"]

CPUINFO = "/proc/cpuinfo"


def _field(name: str, cpuinfo_path: str | os.PathLike[str]) -> str | None:
    """The value of the first ``name : value`` line of ``cpuinfo_path``, or None."""
    try:
        text = Path(cpuinfo_path).read_text()
    except OSError:
        return None
    for line in text.splitlines():
        if line.startswith(name):
            return line.split(":", 1)[-1].strip()
    return None


def cpu_flags(cpuinfo_path: str | os.PathLike[str] = CPUINFO) -> frozenset[str] | None:
    """The first processor's feature flags (``avx2``, ``amx_bf16``, ...), or None without a
    readable ``flags`` line."""
    value = _field("flags", cpuinfo_path)
    return None if value is None else frozenset(value.split())


def cpu_model(cpuinfo_path: str | os.PathLike[str] = CPUINFO) -> str | None:
    """The first processor's ``model name``, or None."""
    return _field("model name", cpuinfo_path)
