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


def _stream(loop, clock, vehicle: str, sequence: int) -> None:
    loop.offer(GOALS.key(vehicle), goals_payload(vehicle=vehicle, sequence=sequence))


def test_in_slack_a_query_waits_until_it_ends_before_the_vehicles_next_sample() -> None:
    clock = Clock()
    loop, _, _, seen = make_loop(queries_in_slack=True, clock=clock)
    answers: list = []
    for k in range(3):  # a vehicle at 20 Hz: period 0.05 s
        _stream(loop, clock, "car", k)
        assert loop.process_once()
        clock.now += 0.05
    loop.query_cost_s = 0.02  # queries take 20 ms, 25 ms with the margin
    clock.now -= 0.05 - 0.01  # 10 ms after the last sample: 10 + 25 <= 50 ms, it fits
    _query(loop, answers, 100)
    assert loop.process_once() and seen[-1] == 100 and answers == [("ok", 100)]
    loop.query_cost_s = 0.02
    clock.now += 0.02  # 30 ms after the last sample: 30 + 25 > 50 ms, it would delay the vehicle
    _query(loop, answers, 101)
    assert not loop.process_once() and seen[-1] == 100
    clock.now += 0.02  # the next sample (50 ms) comes first and is computed first
    _stream(loop, clock, "car", 3)
    assert loop.process_once() and seen[-1] == 3
    assert loop.process_once() and seen[-1] == 101  # right after it there is slack again
    assert answers[-1] == ("ok", 101)


def test_in_slack_a_query_that_never_fits_is_refused_after_max_query_wait_s() -> None:
    clock = Clock()
    loop, _, metrics, seen = make_loop(queries_in_slack=True, max_query_wait_s=1.0, clock=clock)
    answers: list = []
    loop.query_cost_s = 0.5  # longer than the vehicle's whole period
    _query(loop, answers, 100)
    for k in range(30):  # 1.5 s of a 20 Hz vehicle
        _stream(loop, clock, "car", k)
        while loop.process_once():
            pass
        clock.now += 0.05
    assert 100 not in seen and answers == [("err", error_pb2.Error.CODE_OVERLOADED)]
    assert metrics.value("dgp_messages_dropped_total", source="rpc") == 1


def test_in_slack_queries_run_at_once_when_no_vehicle_is_active() -> None:
    clock = Clock()
    loop, _, _, seen = make_loop(queries_in_slack=True, clock=clock)
    answers: list = []
    _stream(loop, clock, "car", 0)
    assert loop.process_once()
    loop.query_cost_s = 10.0
    clock.now += 1.5  # the vehicle has been silent for longer than ACTIVE_VEHICLE_S
    _query(loop, answers, 100)
    assert loop.process_once() and seen[-1] == 100 and answers == [("ok", 100)]


def test_the_worker_thread_sleeps_while_a_query_waits_for_slack() -> None:
    import threading
    import time

    loop, _, _, seen = make_loop(queries_in_slack=True)
    calls = 0
    original = loop._slack_wait_s

    def counting() -> float:
        nonlocal calls
        calls += 1
        return original()

    loop._slack_wait_s = counting
    loop.query_cost_s = 10.0  # never fits while the vehicle streams
    answers: list = []
    loop.start()
    try:
        stop = threading.Event()

        def vehicle() -> None:
            k = 0
            while not stop.is_set():
                loop.offer(GOALS.key("car"), goals_payload(vehicle="car", sequence=k))
                k += 1
                time.sleep(0.05)

        feeder = threading.Thread(target=vehicle, daemon=True)
        feeder.start()
        time.sleep(0.2)
        _query(loop, answers, 100)
        time.sleep(0.5)
        stop.set()
        feeder.join()
        assert answers == [] and 100 not in seen  # still waiting: the vehicle never left slack
        assert calls < 40  # it slept between samples instead of spinning (0.5 s at 20 Hz: ~10 wake-ups)
    finally:
        loop.stop()
