"""The gateway's FastAPI application: :func:`create_app` assembles it.

Routes (see ``docs/http.md``), one router per resource in :mod:`services.gateway.routes`:

* ``POST /v1/predict-goals`` (:mod:`~services.gateway.routes.predict`) — JSON
  (:class:`~services.gateway.schemas.PredictGoalsRequest`, image inline as base64) or
  ``multipart/form-data`` (an ``image`` file part and a ``request`` part holding
  :class:`~services.gateway.schemas.MultipartRequest` JSON) ->
  :class:`~services.gateway.schemas.PredictGoalsResponse`.
* ``GET /v2/health/live``, ``GET /v2/health/ready`` (:mod:`~services.gateway.routes.health`).
* ``GET /metrics`` (:mod:`~services.gateway.routes.metrics`); ``GET /openapi.json`` and, when
  ``docs`` is on, ``/docs``.

Before any route: the Host-header check and the body-size limit
(:class:`~services.gateway.middleware.LimitsAndMetrics`). With an API key (the default) ``/v1/*``
and ``/metrics`` need it (:mod:`~services.gateway.dependencies`). Every error answers
``{"error": {"code": ..., "message": ...}}`` (:mod:`~services.gateway.handlers`); nothing a client
sends (nor a service that times out) stops the server.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import AsyncIterator
from typing import TYPE_CHECKING, Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from starlette.concurrency import run_in_threadpool

from services.gateway.dependencies import GatewayState, PipelineLike
from services.gateway.handlers import install_exception_handlers, validation_message
from services.gateway.metrics import GatewayMetrics
from services.gateway.middleware import LimitsAndMetrics
from services.gateway.routes import health, metrics, predict
from services.gateway.routes.paths import PREDICT_PATH, ROUTES
from services.gateway.schemas import MultipartRequest, PredictGoalsRequest
from services.gateway.settings import SERVICE, GatewaySettings
from services.runtime import codec

if TYPE_CHECKING:
    import zenoh

__all__ = ["PREDICT_PATH", "ROUTES", "create_app", "validation_message"]

log = logging.getLogger("dgp.gateway")


def _openapi_schema(app: FastAPI) -> dict[str, Any]:
    """FastAPI's schema plus both request bodies of ``POST /v1/predict-goals`` (parsed by hand)."""
    if app.openapi_schema:
        return app.openapi_schema
    schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
    components = schema.setdefault("components", {}).setdefault("schemas", {})
    for model in (PredictGoalsRequest, MultipartRequest):
        js = model.model_json_schema(ref_template="#/components/schemas/{model}")
        components.update(js.pop("$defs", {}))
        components[model.__name__] = js
    op = schema["paths"][PREDICT_PATH]["post"]
    op["requestBody"] = {
        "required": True,
        "content": {
            "application/json": {"schema": {"$ref": "#/components/schemas/PredictGoalsRequest"}},
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["image", "request"],
                    "properties": {
                        "image": {
                            "type": "string",
                            "format": "binary",
                            "description": "PNG/JPEG file, or raw RGB rows (then request.image says rgb8 and the size)",
                        },
                        "request": {
                            "type": "string",
                            "contentMediaType": "application/json",
                            "description": "JSON of MultipartRequest",
                        },
                    },
                },
                "encoding": {"request": {"contentType": "application/json"}},
            },
        },
    }
    app.openapi_schema = schema
    return schema


def create_app(
    settings: GatewaySettings,
    *,
    session: zenoh.Session | None = None,
    pipeline: PipelineLike | None = None,
) -> FastAPI:
    """The gateway application.

    Args:
        settings: limits, API key (resolved once, here: :func:`services.gateway.auth.resolve_api_key`),
            timeouts, bus endpoints.
        session: an open zenoh session to use (kept open); ``None`` opens one from ``settings``
            when the app starts (and closes it when it stops). Either way the app declares the
            liveliness token ``dgp/v1/alive/gateway/<instance_id>`` while it serves.
        pipeline: a stand-in for the pipeline over the bus (tests: every HTTP path in process,
            without a router); then no session is opened and no token declared.
    """
    from services.gateway.auth import resolve_api_key

    api_key = resolve_api_key(
        settings.auth,
        settings.api_key.get_secret_value() if settings.api_key is not None else None,
        settings.api_key_file,
    )
    state = GatewayState(settings=settings, metrics=GatewayMetrics(), api_key=api_key)

    @contextlib.asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        if pipeline is not None:
            state.pipeline = pipeline
            try:
                yield
            finally:
                state.pipeline = None
            return
        from services.gateway.pipeline import BusClient, Pipeline
        from services.runtime.bus import open_session
        from services.runtime.liveliness import declare_alive

        own = session is None
        bus_session = open_session(settings) if own else session
        token = None
        try:
            state.pipeline = Pipeline(BusClient(bus_session, settings), settings, state.metrics)
            await run_in_threadpool(codec.warm_image_decoders)
            token = declare_alive(bus_session, SERVICE, settings.instance_id)
            yield
        finally:
            if token is not None:
                with contextlib.suppress(Exception):
                    token.undeclare()
            state.pipeline = None
            if own:
                bus_session.close()

    app = FastAPI(
        title="DGP gateway",
        version="1.0.0",
        description="Goal prediction (and planning) for one camera frame and route, over the DGP services.",
        lifespan=lifespan,
        docs_url="/docs" if settings.docs else None,
        redoc_url=None,
    )
    app.state.gateway = state
    app.add_middleware(
        LimitsAndMetrics,
        max_body_bytes=settings.max_body_bytes,
        metrics=state.metrics,
        allowed_hosts=settings.allowed_hosts,
    )
    install_exception_handlers(app, state.metrics)
    for module in (predict, health, metrics):
        app.include_router(module.router)
    app.openapi = lambda: _openapi_schema(app)  # type: ignore[method-assign]
    return app
