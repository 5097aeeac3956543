"""The gateway's ASGI middleware: the Host-header check, the body-size limit and per-request
metrics, before any route runs (:class:`LimitsAndMetrics`)."""

from __future__ import annotations

import time
from collections.abc import Awaitable, Callable, Sequence

from services.gateway.errors import GatewayError
from services.gateway.handlers import error_response
from services.gateway.metrics import GatewayMetrics
from services.gateway.routes.paths import ROUTES

__all__ = ["LimitsAndMetrics", "host_allowed"]

_ASGIApp = Callable[[dict, Callable[[], Awaitable[dict]], Callable[[dict], Awaitable[None]]], Awaitable[None]]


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


class LimitsAndMetrics:
    """Pure ASGI middleware: the Host-header check (400 ``bad_host``), the body-size limit (413,
    from ``Content-Length`` before anything is read, or as soon as a streamed body passes it) and
    per-request metrics (route template, status, time; other paths count as ``"other"``)."""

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
                response = error_response(
                    400,
                    "bad_host",
                    f"Host {host[:100]!r} is not one this gateway serves (DGP_GATEWAY_ALLOWED_HOSTS)",
                )
                await response(scope, receive, send_wrapper)
                return
            length = headers.get(b"content-length")
            if length is not None and length.isdigit() and int(length) > limit:
                response = error_response(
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
