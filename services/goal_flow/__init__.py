"""Goal prediction (docs/design.md §1.2): a conditional normalising flow over Frenet goals.

``services.goal_flow.model`` holds the pure model (:class:`GoalFlow`, :class:`GoalFlowConfig`,
:class:`GoalNormaliser`); ``service.py`` is the thin zenoh shell around it. The names below are
re-exported lazily so that importing the package does not import torch.
"""

from __future__ import annotations

from typing import Any

__all__ = ["ConditionedGoalFlow", "GoalFlow", "GoalFlowConfig", "GoalNormaliser", "read_checkpoint_info"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from services.goal_flow import model

        return getattr(model, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
