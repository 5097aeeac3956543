"""The gateway's FastAPI application: :func:`create_app`.

Routes (see ``docs/http.md``):

* ``POST /v1/predict-goals`` — JSON (:class:`~services.gateway.schemas.PredictGoalsRequest`, image
  inline as base64) or ``multipart/form-data`` (an ``image`` file part and a ``request`` part
  holding :class:`~services.gateway.schemas.MultipartRequest` JSON) ->
  :class:`~services.gateway.schemas.PredictGoalsResponse`.
* ``GET /v2/health/live`` — 200 while the process serves; ``GET /v2/health/ready`` — 200 when
  perception, goal-flow and mpc each have a live instance on the bus, else 503 (body says which
  are missing either way).
* ``GET /metrics`` — Prometheus text; ``GET /openapi.json`` and ``/docs``.

Limits: request bodies above ``max_body_bytes`` get 413 (from ``Content-Length`` before anything
is read, or as soon as the streamed body passes the limit); ``num_goals`` above ``max_num_goals``
and more than ``max_waypoints`` waypoints get 422. With an API key configured, ``/v1/*`` needs it
in ``X-API-Key`` (or ``Authorization: Bearer <key>``), else 401; health, metrics and docs stay open.

Every error answers ``{"error": {"code": ..., "message": ...}}``; nothing a client sends (nor a
service that times out) stops the server.
"""

from __future__ import annotations

import contextlib
import hmac
import logging
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Sequence
from typing import TYPE_CHECKING, Any

from fastapi import Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse, Response
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException

from services.gateway.errors import GatewayError
from services.gateway.metrics import CONTENT_TYPE_LATEST, GatewayMetrics
from services.gateway.pipeline import BusClient, ImageSource, Pipeline
from services.gateway.schemas import (
    ErrorResponse,
    ImageMeta,
    LiveResponse,
    MultipartRequest,
    PredictGoalsOptions,
    PredictGoalsRequest,
    PredictGoalsResponse,
    ReadyResponse,
)
from services.gateway.settings import SERVICE, GatewaySettings
from services.runtime import codec

if TYPE_CHECKING:
    import zenoh

__all__ = ["PREDICT_PATH", "ROUTES", "create_app", "validation_message"]

log = logging.getLogger("dgp.gateway")

PREDICT_PATH = "/v1/predict-goals"
ROUTES = (PREDICT_PATH, "/v2/health/live", "/v2/health/ready", "/metrics", "/openapi.json", "/docs")
"""Route templates used as the ``route`` metrics label (anything else counts as ``"other"``)."""

_ERROR_CODES = {400: "malformed", 401: "unauthorized", 404: "not_found", 405: "method_not_allowed"}
_ASGIApp = Callable[[dict, Callable[[], Awaitable[dict]], Callable[[dict], Awaitable[None]]], Awaitable[None]]


def _error(status: int, code: str, message: str, headers: dict[str, str] | None = None) -> JSONResponse:
    body = ErrorResponse.model_validate({"error": {"code": code, "message": message}})
    return JSONResponse(body.model_dump(), status_code=status, headers=headers)


def _loc(loc: tuple[Any, ...]) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def validation_message(exc: ValidationError, prefix: str = "", limit: int = 5) -> str:
    """One line naming every invalid field: ``"waypoints[1][0]: Input should be a finite number"``."""
    errors = exc.errors(include_url=False)
    parts = []
    for err in errors[:limit]:
        where = _loc(tuple(err["loc"]))
        where = f"{prefix}.{where}" if prefix and where else (where or prefix)
        text = str(err["msg"]).removeprefix("Value error, ")
        parts.append(f"{where}: {text}" if where else text)
    if len(errors) > limit:
        parts.append(f"and {len(errors) - limit} more")
    return "; ".join(parts)


def _parse_options(cls: type[PredictGoalsOptions], text: str | bytes, what: str) -> Any:
    try:
        return cls.model_validate_json(text)
    except ValidationError as exc:
        errors = exc.errors(include_url=False)
        if errors and errors[0]["type"] == "json_invalid":
            detail = errors[0].get("ctx", {}).get("error", errors[0]["msg"])
            raise GatewayError(400, "malformed", f"{what} is not valid JSON: {detail}") from None
        raise GatewayError(422, "invalid_argument", validation_message(exc)) from None


def host_allowed(host_header: str, allowed: Sequence[str]) -> bool:
    """Whether a request's ``Host`` header names one of ``allowed`` (names without the port;
    ``"*"`` allows every host). Against DNS rebinding: a web page whose name resolves to
    127.0.0.1 still sends its own name as the Host."""
    if "*" in allowed:
        return True
    name = host_header.strip().lower()
    if name.startswith("["):  # [::1]:8080
        name = name[: name.find("]") + 1]
    else:
        name = name.rsplit(":", 1)[0] if name.count(":") == 1 else name
    return name in {a.lower() for a in allowed}


class _LimitsAndMetrics:
    """Pure ASGI middleware: the Host-header check (400 ``bad_host``), the body-size limit (413)
    and per-request metrics (route, status, time)."""

    def __init__(
        self,
        app: _ASGIApp,
        max_body_bytes: int,
        metrics: GatewayMetrics,
        allowed_hosts: Sequence[str] = ("*",),
    ) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes
        self.metrics = metrics
        self.allowed_hosts = tuple(allowed_hosts)

    async def __call__(self, scope: dict, receive: Callable[[], Awaitable[dict]], send: Callable) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        path = scope.get("path", "")
        route = path if path in ROUTES else "other"
        status = 500
        limit = self.max_body_bytes

        async def send_wrapper(message: dict) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
            await send(message)

        self.metrics.started()
        try:
            headers = dict(scope.get("headers") or [])
            host = headers.get(b"host", b"").decode("latin-1")
            if not host_allowed(host, self.allowed_hosts):
                response = _error(
                    400,
                    "bad_host",
                    f"Host {host[:100]!r} is not one this gateway serves (DGP_GATEWAY_ALLOWED_HOSTS)",
                )
                await response(scope, receive, send_wrapper)
                return
            length = headers.get(b"content-length")
            if length is not None and length.isdigit() and int(length) > limit:
                response = _error(
                    413,
                    "payload_too_large",
                    f"request body is {int(length)} bytes; the limit is {limit} bytes",
                )
                await response(scope, receive, send_wrapper)
                return
            received = 0

            async def limited_receive() -> dict:
                nonlocal received
                message = await receive()
                if message["type"] == "http.request":
                    received += len(message.get("body", b""))
                    if received > limit:
                        raise GatewayError(
                            413, "payload_too_large", f"request body exceeds the limit of {limit} bytes"
                        )
                return message

            await self.app(scope, limited_receive, send_wrapper)
        finally:
            self.metrics.finished()
            self.metrics.request(scope.get("method", ""), route, status, time.perf_counter() - start)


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


def create_app(settings: GatewaySettings, *, session: zenoh.Session | None = None) -> FastAPI:
    """The gateway application.

    Args:
        settings: limits, API key (resolved once, here: :func:`services.gateway.auth.resolve_api_key`),
            timeouts, bus endpoints.
        session: an open zenoh session to use (kept open); ``None`` opens one from ``settings``
            when the app starts (and closes it when it stops). Either way the app declares the
            liveliness token ``dgp/v1/alive/gateway/<instance_id>`` while it serves.
    """
    from services.gateway.auth import resolve_api_key

    metrics = GatewayMetrics()
    state: dict[str, Any] = {}
    inflight = 0  # predict-goals requests being computed
    api_key = resolve_api_key(
        settings.auth,
        settings.api_key.get_secret_value() if settings.api_key is not None else None,
        settings.api_key_file,
    )

    @contextlib.asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        from services.runtime.bus import open_session
        from services.runtime.liveliness import declare_alive

        own = session is None
        bus_session = open_session(settings) if own else session
        token = None
        try:
            bus = BusClient(bus_session, settings)
            state["bus"] = bus
            state["pipeline"] = Pipeline(bus, settings, metrics)
            await run_in_threadpool(codec.warm_image_decoders)
            token = declare_alive(bus_session, SERVICE, settings.instance_id)
            yield
        finally:
            if token is not None:
                with contextlib.suppress(Exception):
                    token.undeclare()
            state.clear()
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
    app.state.metrics = metrics
    app.state.settings = settings
    app.add_middleware(
        _LimitsAndMetrics,
        max_body_bytes=settings.max_body_bytes,
        metrics=metrics,
        allowed_hosts=settings.allowed_hosts,
    )
    app.openapi = lambda: _openapi_schema(app)  # type: ignore[method-assign]

    @app.exception_handler(GatewayError)
    async def _on_gateway_error(_request: Request, exc: GatewayError) -> JSONResponse:
        metrics.error(exc.code)
        return _error(exc.status, exc.code, exc.message, exc.headers)

    @app.exception_handler(RequestValidationError)
    async def _on_validation(_request: Request, exc: RequestValidationError) -> JSONResponse:
        metrics.error("invalid_argument")
        parts = [f"{_loc(tuple(e['loc']))}: {e['msg']}" for e in exc.errors()[:5]]
        return _error(422, "invalid_argument", "; ".join(parts))

    @app.exception_handler(StarletteHTTPException)
    async def _on_http(_request: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = _ERROR_CODES.get(exc.status_code, f"http_{exc.status_code}")
        return _error(exc.status_code, code, str(exc.detail), dict(exc.headers or {}))

    @app.exception_handler(Exception)
    async def _on_unexpected(_request: Request, exc: Exception) -> JSONResponse:
        log.exception("unexpected failure: %s", exc)
        metrics.error("internal")
        return _error(500, "internal", f"internal error ({type(exc).__name__}); see the gateway log")

    def require_api_key(request: Request) -> None:
        """401 unless the gateway's API key came in ``X-API-Key`` or ``Authorization: Bearer``."""
        if api_key is None:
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
        if not hmac.compare_digest(given.encode(), api_key.encode()):
            raise GatewayError(401, "unauthorized", "wrong API key", {"WWW-Authenticate": "Bearer"})

    def pipeline() -> Pipeline:
        if "pipeline" not in state:
            raise GatewayError(503, "unavailable", "the gateway is starting or stopping")
        return state["pipeline"]

    def check_limits(options: PredictGoalsOptions) -> int:
        num_goals = settings.default_num_goals if options.num_goals is None else options.num_goals
        if num_goals > settings.max_num_goals:
            raise GatewayError(
                422,
                "invalid_argument",
                f"num_goals: {num_goals} exceeds this gateway's limit of {settings.max_num_goals}",
            )
        if len(options.waypoints) > settings.max_waypoints:
            raise GatewayError(
                422,
                "invalid_argument",
                f"waypoints: {len(options.waypoints)} points exceed this gateway's limit of "
                f"{settings.max_waypoints}",
            )
        return num_goals

    async def read_multipart(request: Request) -> tuple[MultipartRequest, ImageSource]:
        try:
            form = await request.form(max_files=1, max_fields=1, max_part_size=settings.max_body_bytes)
        except StarletteHTTPException as exc:
            raise GatewayError(400, "malformed", f"multipart body cannot be parsed: {exc.detail}") from None
        try:
            unknown = sorted(set(form.keys()) - {"image", "request"})
            if unknown:
                raise GatewayError(
                    422, "invalid_argument", f"unknown form part(s) {unknown}; expected 'image' and 'request'"
                )
            upload, text = form.get("image"), form.get("request")
            if upload is None or isinstance(upload, str):
                raise GatewayError(
                    422, "invalid_argument", "image: the multipart form needs an 'image' file part"
                )
            if text is None:
                raise GatewayError(
                    422,
                    "invalid_argument",
                    "request: the multipart form needs a 'request' part with the JSON options",
                )
            if not isinstance(text, str):
                text = (await text.read()).decode("utf-8", errors="replace")
            options = _parse_options(MultipartRequest, text, "the 'request' part")
            data = await upload.read()
        finally:
            await form.close()
        meta = options.image or ImageMeta()
        return options, ImageSource(data, meta.encoding, meta.width_px, meta.height_px, field="image")

    @app.post(
        PREDICT_PATH,
        response_model=PredictGoalsResponse,
        summary="Goal hypotheses (and optionally a plan) for one camera frame and route",
        responses={
            s: {"model": ErrorResponse, "description": d}
            for s, d in {
                400: "malformed body, base64 or image file",
                401: "missing or wrong API key",
                413: "body too large",
                415: "neither JSON nor multipart",
                422: "a value breaks the contract (the message names it)",
                502: "a service failed",
                503: "a service is unavailable or overloaded",
                504: "a service did not answer in time",
            }.items()
        },
        dependencies=[Depends(require_api_key)],
    )
    async def predict_goals(request: Request) -> Response:
        nonlocal inflight
        if inflight >= settings.max_inflight_predictions:
            raise GatewayError(
                503,
                "overloaded",
                f"{settings.max_inflight_predictions} predictions are being computed; retry later",
                {"Retry-After": "1"},
            )
        inflight += 1  # one event loop: no lock needed
        try:
            return await _predict(request)
        finally:
            inflight -= 1

    async def _predict(request: Request) -> Response:
        content_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if content_type == "application/json":
            body = await request.body()
            req = _parse_options(PredictGoalsRequest, body, "the request body")
            image = ImageSource(req.image.data, req.image.encoding, req.image.width_px, req.image.height_px)
            options: PredictGoalsOptions = req
        elif content_type == "multipart/form-data":
            options, image = await read_multipart(request)
        else:
            raise GatewayError(
                415,
                "unsupported_media_type",
                f"Content-Type {content_type or '(none)'!r}: send application/json or multipart/form-data",
            )
        num_goals = check_limits(options)
        response = await run_in_threadpool(pipeline().predict, options, image, num_goals)
        # Serialized once here; returning the model would make FastAPI validate it a second time.
        return Response(response.model_dump_json(), media_type="application/json")

    @app.get("/v2/health/live", response_model=LiveResponse, summary="The process serves HTTP")
    async def live() -> LiveResponse:
        return LiveResponse()

    @app.get(
        "/v2/health/ready",
        response_model=ReadyResponse,
        summary="Every needed service has a live instance",
        responses={503: {"model": ReadyResponse, "description": "not ready"}},
    )
    async def ready() -> JSONResponse:
        try:
            services = await run_in_threadpool(pipeline().bus.live_instances)
        except GatewayError as exc:
            body = ReadyResponse(ready=False, services={}, missing=[], message=exc.message)
            return JSONResponse(body.model_dump(), status_code=503)
        except Exception as exc:  # the bus itself is unusable
            body = ReadyResponse(ready=False, services={}, missing=[], message=f"zenoh bus: {exc}")
            return JSONResponse(body.model_dump(), status_code=503)
        missing = [name for name, instances in services.items() if not instances]
        message = f"no live instance of {', '.join(missing)}" if missing else ""
        body = ReadyResponse(ready=not missing, services=services, missing=missing, message=message)
        return JSONResponse(body.model_dump(), status_code=503 if missing else 200)

    @app.get(
        "/metrics",
        summary="Prometheus metrics (needs the API key unless metrics_public)",
        response_class=Response,
        dependencies=[] if settings.metrics_public else [Depends(require_api_key)],
    )
    async def prometheus() -> Response:
        return Response(metrics.exposition(), media_type=CONTENT_TYPE_LATEST)

    return app
