"""Exceptions of the service shell and the ``Error`` message built from them.

A service never dies on input: the loop (:mod:`services.runtime.loop`) turns any exception
raised while decoding or computing into an ``Error`` message on ``ERROR(service)``:

* :class:`DecodeError` (malformed payload or out-of-contract values) -> ``CODE_MALFORMED`` or
  ``CODE_INVALID_ARGUMENT``;
* :class:`OverloadedError` -> ``CODE_OVERLOADED``;
* anything else -> ``CODE_INTERNAL``.
"""

from __future__ import annotations

import time

from protos.dgp.v1 import error_pb2, header_pb2

__all__ = [
    "ErrorCode",
    "ServiceError",
    "DecodeError",
    "OverloadedError",
    "error_code_of",
    "code_name",
    "make_error",
    "MAX_ERROR_MESSAGE_CHARS",
]

ErrorCode = int
"""A value of the ``dgp.v1.Error.Code`` enum (e.g. ``error_pb2.Error.CODE_MALFORMED``)."""

MAX_ERROR_MESSAGE_CHARS = 2000
"""Error texts are cut to this length so an error report stays small."""


class ServiceError(Exception):
    """Base of the errors a service reports; ``code`` is the ``Error.Code`` it maps to."""

    code: ErrorCode = error_pb2.Error.CODE_INTERNAL

    def __init__(self, message: str, *, code: ErrorCode | None = None) -> None:
        super().__init__(message)
        if code is not None:
            self.code = code


class DecodeError(ServiceError, ValueError):
    """An input that cannot be used: not parseable (``malformed=True``) or out of contract.

    The message says which field is wrong and why, e.g.
    ``"GoalSet.goals[3].s_m: not finite (nan)"``.
    """

    code = error_pb2.Error.CODE_INVALID_ARGUMENT

    def __init__(self, message: str, *, malformed: bool = False) -> None:
        super().__init__(
            message,
            code=error_pb2.Error.CODE_MALFORMED if malformed else error_pb2.Error.CODE_INVALID_ARGUMENT,
        )


class OverloadedError(ServiceError):
    """The service had no capacity for the request (e.g. its query queue was full)."""

    code = error_pb2.Error.CODE_OVERLOADED


def error_code_of(exc: BaseException) -> ErrorCode:
    """The ``Error.Code`` an exception maps to (``CODE_INTERNAL`` unless it is a :class:`ServiceError`)."""
    return exc.code if isinstance(exc, ServiceError) else error_pb2.Error.CODE_INTERNAL


def code_name(code: ErrorCode) -> str:
    """Short name of an error code: ``CODE_MALFORMED`` -> ``"malformed"``."""
    try:
        return error_pb2.Error.Code.Name(code).removeprefix("CODE_").lower()
    except ValueError:
        return f"code_{int(code)}"


def make_error(
    service: str,
    code: ErrorCode,
    message: str,
    *,
    key_expr: str = "",
    header: header_pb2.Header | None = None,
    vehicle_id: str = "",
    schema_version: int = 1,
) -> error_pb2.Error:
    """Build an ``Error`` message.

    Args:
        service: name of the reporting service.
        code: ``Error.Code`` value.
        message: human-readable description (cut to :data:`MAX_ERROR_MESSAGE_CHARS`).
        key_expr: key the offending input arrived on.
        header: header of the offending input when it could be decoded; copied.
        vehicle_id: used when ``header`` is ``None``.
        schema_version: schema version stamped when ``header`` is ``None``.
    """
    err = error_pb2.Error(
        service=service, code=code, message=message[:MAX_ERROR_MESSAGE_CHARS], key_expr=key_expr
    )
    if header is not None:
        err.header.CopyFrom(header)
    else:
        err.header.schema_version = schema_version
        err.header.vehicle_id = vehicle_id
    err.header.send_time_unix_s = time.time()
    return err
