"""Fairness and bounds of the service loop: stream samples and queries take turns, a query its
client gave up on is not computed, and the vehicles waiting at once are bounded."""

from __future__ import annotations

import pytest

from protos.dgp.v1 import error_pb2
from services.runtime import codec
from services.runtime.topics import GOALS
from tests.unit.loop_helpers import goals_payload, make_loop


class Clock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def _query(loop, answers: list, tag: int) -> None:
    loop.offer_query(
        goals_payload(vehicle="http.q", sequence=tag),
        reply=lambda b: answers.append(("ok", codec.decode_control(b).header.sequence)),
        reply_err=lambda b: answers.append(("err", codec.decode_error(b).code)),
    )


def test_streams_go_first_but_a_waiting_query_is_served_after_streams_per_query_samples() -> None:
    loop, rec, _, seen = make_loop(streams_per_query=2)
    answers: list = []
    for q in range(3):
        _query(loop, answers, 100 + q)
    for v in range(5):
        loop.offer(GOALS.key(f"car-{v}"), goals_payload(vehicle=f"car-{v}", sequence=v))
    while loop.process_once():
        pass
    # order of computation: 2 streams, 1 query, 2 streams, 1 query, the last stream, the last query
    assert seen == [0, 1, 100, 2, 3, 101, 4, 102]
    assert [a for a in answers] == [("ok", 100), ("ok", 101), ("ok", 102)]
    assert len(rec.on("control")) == 5


def test_queries_alone_are_served_at_once() -> None:
    loop, _, _, seen = make_loop()
    answers: list = []
    _query(loop, answers, 7)
    assert loop.process_once() and seen == [7] and answers == [("ok", 7)]


def test_a_query_that_waited_past_max_query_wait_s_is_refused_not_computed() -> None:
    clock = Clock()
    loop, _, metrics, seen = make_loop(max_query_wait_s=1.0, clock=clock)
    answers: list = []
    _query(loop, answers, 1)
    clock.now += 1.5  # the worker was busy; the gateway has given up
    _query(loop, answers, 2)
    while loop.process_once():
        pass
    assert answers == [("err", error_pb2.Error.CODE_OVERLOADED), ("ok", 2)]
    assert seen == [2]
    assert metrics.value("dgp_messages_dropped_total", source="rpc") == 1


def test_the_vehicles_waiting_at_once_are_bounded_and_known_vehicles_still_get_through() -> None:
    loop, _, metrics, seen = make_loop(max_pending_vehicles=3)
    for v in range(10):
        loop.offer(GOALS.key(f"car-{v}"), goals_payload(vehicle=f"car-{v}", sequence=v))
    loop.offer(GOALS.key("car-1"), goals_payload(vehicle="car-1", sequence=11))  # replaces its older one
    assert loop.pending() == 3
    while loop.process_once():
        pass
    assert seen == [0, 11, 2]
    assert metrics.value("dgp_messages_dropped_total", source="stream") == 7 + 1


@pytest.mark.parametrize(
    "kwargs", [{"max_pending_vehicles": 0}, {"streams_per_query": 0}, {"max_query_wait_s": 0.0}]
)
def test_bad_bounds_are_refused(kwargs) -> None:
    with pytest.raises(ValueError):
        make_loop(**kwargs)
