"""Service errors become HTTP errors: the client's own mistakes keep their message, internal
failures do not leak their text (it goes to the gateway's log)."""

from __future__ import annotations

import logging

from protos.dgp.v1 import error_pb2
from services.gateway.errors import from_service_error


def _reply(code: int, message: str) -> bytes:
    return error_pb2.Error(service="mpc", code=code, message=message).SerializeToString()


def test_invalid_argument_and_overloaded_keep_their_message() -> None:
    bad = from_service_error(
        "mpc", _reply(error_pb2.Error.CODE_INVALID_ARGUMENT, "route: 3 km, at most 2 km")
    )
    assert (bad.status, bad.code) == (422, "invalid_argument") and "at most 2 km" in bad.message
    busy = from_service_error("mpc", _reply(error_pb2.Error.CODE_OVERLOADED, "query queue full (32)"))
    assert busy.status == 503 and busy.headers == {"Retry-After": "1"} and "queue full" in busy.message


def test_an_internal_error_answers_502_without_its_text_and_logs_it(caplog) -> None:
    secret = "ZeroDivisionError in /app/services/mpc/planner.py line 42"
    with caplog.at_level(logging.WARNING, logger="dgp.gateway"):
        err = from_service_error("mpc", _reply(error_pb2.Error.CODE_INTERNAL, secret))
    assert (err.status, err.code) == (502, "upstream_error")
    assert "CODE_INTERNAL" in err.message and "planner.py" not in err.message
    assert secret in caplog.text
    unreadable = from_service_error("mpc", b"Timeout")
    assert unreadable.status == 502 and "unreadable" in unreadable.message
