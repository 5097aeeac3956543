"""The one list of the stack's services, importable at no cost (no zenoh, no pydantic).

``dgp serve`` offers these (and the router), ``dgp up`` supervises them, and their ``ERROR``,
``RPC`` and ``ALIVE`` keys (:mod:`services.runtime.topics`) carry these names. Each lives in
``services/<name with _ for ->/service.py``.
"""

from __future__ import annotations

__all__ = ["SERVICES", "service_module"]

SERVICES = ("perception", "goal-flow", "mpc", "cil", "gateway")
"""The services, in ``dgp up``'s start order."""


def service_module(name: str) -> str:
    """The module that runs service ``name``: ``"goal-flow"`` -> ``"services.goal_flow.service"``."""
    return f"services.{name.replace('-', '_')}.service"
