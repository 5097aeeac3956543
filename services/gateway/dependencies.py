"""What the gateway's routes share, held on ``app.state.gateway`` (:class:`GatewayState`), and
the FastAPI dependencies that read it: the API key check and the running pipeline.

A route never closes over :func:`services.gateway.app.create_app`'s locals; it asks for
``Depends(gateway_state)`` (or one of the dependencies below), so each route module stands on
its own and a test can build the app around a stand-in pipeline
(``create_app(settings, pipeline=...)``).
"""

from __future__ import annotations

import hmac
from dataclasses import dataclass
from typing import Annotated, Any, Protocol

from fastapi import Depends, Request

from services.gateway.errors import GatewayError
from services.gateway.metrics import GatewayMetrics
from services.gateway.settings import GatewaySettings

__all__ = [
    "GatewayState",
    "PipelineLike",
    "StateDep",
    "current_pipeline",
    "gateway_state",
    "require_api_key",
    "require_api_key_for_metrics",
]


class PipelineLike(Protocol):
    """What the routes use of :class:`services.gateway.pipeline.Pipeline`."""

    bus: Any  # .live_instances() -> {service: [instance ids]}

    def predict(self, options: Any, image: Any, num_goals: int) -> Any: ...


@dataclass
class GatewayState:
    """The gateway's shared state.

    Attributes:
        settings: the gateway's settings (limits, timeouts, auth).
        metrics: its Prometheus registry.
        api_key: the key every ``/v1`` request (and ``/metrics`` unless public) must carry;
            ``None`` with ``auth = none``.
        pipeline: the pipeline over the bus while the app runs (``None`` while it starts or
            stops: requests then get 503).
        inflight: predict-goals requests being computed (one event loop: no lock needed).
    """

    settings: GatewaySettings
    metrics: GatewayMetrics
    api_key: str | None
    pipeline: PipelineLike | None = None
    inflight: int = 0


def gateway_state(request: Request) -> GatewayState:
    """The app's :class:`GatewayState`."""
    return request.app.state.gateway


StateDep = Annotated[GatewayState, Depends(gateway_state)]
"""A route or dependency parameter ``state: StateDep`` receives the app's :class:`GatewayState`."""


def require_api_key(request: Request, state: StateDep) -> None:
    """401 unless the gateway's API key came in ``X-API-Key`` or ``Authorization: Bearer``
    (compared in constant time)."""
    if state.api_key is None:
        return
    given = request.headers.get("x-api-key")
    if given is None:
        scheme, _, token = request.headers.get("authorization", "").partition(" ")
        given = token.strip() if scheme.lower() == "bearer" else None
    if not given:
        raise GatewayError(
            401,
            "unauthorized",
            "missing API key: send it in the X-API-Key header (or Authorization: Bearer <key>)",
            {"WWW-Authenticate": "Bearer"},
        )
    if not hmac.compare_digest(given.encode(), state.api_key.encode()):
        raise GatewayError(401, "unauthorized", "wrong API key", {"WWW-Authenticate": "Bearer"})


def require_api_key_for_metrics(request: Request, state: StateDep) -> None:
    """:func:`require_api_key` unless ``metrics_public`` opens ``/metrics`` on purpose."""
    if not state.settings.metrics_public:
        require_api_key(request, state)


def current_pipeline(state: StateDep) -> PipelineLike:
    """The running pipeline; 503 ``unavailable`` while the gateway starts or stops."""
    if state.pipeline is None:
        raise GatewayError(503, "unavailable", "the gateway is starting or stopping")
    return state.pipeline
