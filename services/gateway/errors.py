"""The gateway's one error type and how service errors map to HTTP statuses.

Every failure becomes :class:`GatewayError` ``(status, code, message)`` and is answered as
``{"error": {"code": code, "message": message}}`` (:class:`~services.gateway.schemas.ErrorResponse`).

A service's ``dgp.v1.Error`` reply maps as follows:

======================  ======  ==================  ==========================================
``Error.Code``          status  ``code``            meaning for the client
======================  ======  ==================  ==========================================
``INVALID_ARGUMENT``    422     ``invalid_argument``  the request's values broke the model's contract
``OVERLOADED``          503     ``overloaded``      retry later (``Retry-After: 1``)
``MALFORMED``           502     ``upstream_error``  the gateway sent bytes the service cannot parse
anything else           502     ``upstream_error``  the service failed on a valid input
======================  ======  ==================  ==========================================

The message of an ``INVALID_ARGUMENT`` or ``OVERLOADED`` error is the client's business (it
names the field or the limit) and is passed on. Any other error's text is internal (an
exception's message, a path in the service), so the client gets only the service's name and
the error code, and the gateway logs the text.
"""

from __future__ import annotations

import logging

from protos.dgp.v1 import error_pb2

__all__ = ["GatewayError", "parse_service_error", "from_service_error"]

log = logging.getLogger("dgp.gateway")


class GatewayError(Exception):
    """A request that ends in an HTTP error.

    Attributes:
        status: HTTP status code.
        code: stable machine-readable code (see :class:`~services.gateway.schemas.ErrorBody`).
        message: what is wrong, naming the field or the service.
        headers: extra response headers (e.g. ``Retry-After``).
    """

    def __init__(self, status: int, code: str, message: str, headers: dict[str, str] | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message
        self.headers = headers or {}

    def __repr__(self) -> str:
        return f"GatewayError({self.status}, {self.code!r}, {self.message!r})"


def parse_service_error(payload: bytes) -> error_pb2.Error | None:
    """The ``dgp.v1.Error`` in an error reply; ``None`` when it is not one (zenoh itself answers
    ``b"Timeout"`` when a query's timeout passes)."""
    try:
        err = error_pb2.Error.FromString(payload)
    except Exception:  # protobuf raises DecodeError, or RuntimeError/ValueError on some inputs
        return None
    return err if err.service else None


def from_service_error(service: str, payload: bytes) -> GatewayError:
    """The :class:`GatewayError` for a ``dgp.v1.Error`` reply of ``service`` (see the table above)."""
    err = parse_service_error(payload)
    if err is None:
        return GatewayError(502, "upstream_error", f"{service} answered with an unreadable error reply")
    text = err.message or "no message"
    if err.code == error_pb2.Error.CODE_INVALID_ARGUMENT:
        return GatewayError(422, "invalid_argument", f"{service}: {text}")
    if err.code == error_pb2.Error.CODE_OVERLOADED:
        return GatewayError(503, "overloaded", f"{service} is overloaded: {text}", {"Retry-After": "1"})
    code = error_pb2.Error.Code.Name(err.code) if err.code in error_pb2.Error.Code.values() else str(err.code)
    log.warning("%s answered %s: %s", service, code, text[:2000])
    return GatewayError(502, "upstream_error", f"{service} failed ({code}); the gateway log has the details")
