"""How the gateway answers failures: every error is ``{"error": {"code": ..., "message": ...}}``
(:class:`~services.gateway.schemas.ErrorResponse`) with a stable code.

:func:`install_exception_handlers` maps a :class:`~services.gateway.errors.GatewayError` to its
status, a request the schema refuses to 422 ``invalid_argument`` naming the fields, Starlette's
own HTTP errors (404, 405, ...) to their status, and anything unexpected to 500 ``internal``
(the text goes to the log, not to the client).
"""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException

from services.gateway.errors import GatewayError
from services.gateway.metrics import GatewayMetrics
from services.gateway.schemas import ErrorResponse

__all__ = ["error_response", "install_exception_handlers", "parse_json_body", "validation_message"]

log = logging.getLogger("dgp.gateway")

HTTP_ERROR_CODES = {400: "malformed", 401: "unauthorized", 404: "not_found", 405: "method_not_allowed"}
"""The ``code`` of Starlette's own HTTP errors (others: ``http_<status>``)."""


def error_response(
    status: int, code: str, message: str, headers: dict[str, str] | None = None
) -> JSONResponse:
    """The error envelope as a response."""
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


def parse_json_body(cls: type[BaseModel], text: str | bytes, what: str) -> Any:
    """``cls`` from JSON text: 400 ``malformed`` when it is not JSON, 422 ``invalid_argument``
    naming the fields when a value breaks the schema."""
    try:
        return cls.model_validate_json(text)
    except ValidationError as exc:
        errors = exc.errors(include_url=False)
        if errors and errors[0]["type"] == "json_invalid":
            detail = errors[0].get("ctx", {}).get("error", errors[0]["msg"])
            raise GatewayError(400, "malformed", f"{what} is not valid JSON: {detail}") from None
        raise GatewayError(422, "invalid_argument", validation_message(exc)) from None


def install_exception_handlers(app: FastAPI, metrics: GatewayMetrics) -> None:
    """Register the error envelope's handlers on ``app`` (module docstring); each counts the
    error's code in ``metrics``."""

    async def on_gateway_error(_request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, GatewayError)
        metrics.error(exc.code)
        return error_response(exc.status, exc.code, exc.message, exc.headers)

    async def on_validation(_request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, RequestValidationError)
        metrics.error("invalid_argument")
        parts = [f"{_loc(tuple(e['loc']))}: {e['msg']}" for e in exc.errors()[:5]]
        return error_response(422, "invalid_argument", "; ".join(parts))

    async def on_http(_request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, StarletteHTTPException)
        code = HTTP_ERROR_CODES.get(exc.status_code, f"http_{exc.status_code}")
        return error_response(exc.status_code, code, str(exc.detail), dict(exc.headers or {}))

    async def on_unexpected(_request: Request, exc: Exception) -> JSONResponse:
        log.exception("unexpected failure: %s", exc)
        metrics.error("internal")
        return error_response(500, "internal", f"internal error ({type(exc).__name__}); see the gateway log")

    app.add_exception_handler(GatewayError, on_gateway_error)
    app.add_exception_handler(RequestValidationError, on_validation)
    app.add_exception_handler(StarletteHTTPException, on_http)
    app.add_exception_handler(Exception, on_unexpected)
