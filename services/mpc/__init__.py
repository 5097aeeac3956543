"""Conformant planning: batched box-constrained iLQR (:mod:`.ilqr`) and the planner (:mod:`.planner`).

The public names are re-exported lazily so that ``import services.mpc`` stays cheap.
"""

from __future__ import annotations

from importlib import import_module
from typing import Any

__all__ = ["ILQRConfig", "ILQRSolution", "Planner", "PlannerConfig", "goal_set_from_frenet", "solve"]

_WHERE = {
    "ILQRConfig": "services.mpc.ilqr",
    "ILQRSolution": "services.mpc.ilqr",
    "solve": "services.mpc.ilqr",
    "Planner": "services.mpc.planner",
    "PlannerConfig": "services.mpc.planner",
    "goal_set_from_frenet": "services.mpc.planner",
}


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        return getattr(import_module(_WHERE[name]), name)
    raise AttributeError(f"module 'services.mpc' has no attribute {name!r}")
