"""The compute watchdog: a stall withdraws, progress restores, a long stall ends the process;
and the loop reports how long its worker has been busy."""

from __future__ import annotations

import threading
import time

import pytest

from services.runtime.loop import ServiceLoop
from services.runtime.watchdog import Watchdog
from tests.unit.loop_helpers import goals_payload, hung_spec


class Events:
    def __init__(self) -> None:
        self.log: list[tuple[str, float]] = []

    def stall(self, busy: float) -> None:
        self.log.append(("stall", busy))

    def recover(self) -> None:
        self.log.append(("recover", 0.0))

    def exit(self, busy: float) -> None:
        self.log.append(("exit", busy))


def _dog(busy: list[float], events: Events, exit_after_s: float = 0.0) -> Watchdog:
    return Watchdog(
        lambda: busy[0],
        stall_after_s=1.0,
        exit_after_s=exit_after_s,
        on_stall=events.stall,
        on_recover=events.recover,
        on_exit=events.exit,
    )


def test_a_stall_withdraws_once_and_the_next_item_restores() -> None:
    busy, events = [0.0], Events()
    dog = _dog(busy, events)
    for value in (0.0, 0.5, 1.5, 2.5, 3.5):  # one item takes ever longer
        busy[0] = value
        dog.check()
    assert [kind for kind, _ in events.log] == ["stall"] and events.log[0][1] == 1.5 and dog.stalled
    busy[0] = 0.0  # done: the worker waits for work again
    dog.check()
    dog.check()
    assert [kind for kind, _ in events.log] == ["stall", "recover"] and not dog.stalled
    assert dog.stalls == 1


def test_an_idle_or_busy_but_quick_worker_is_never_stalled() -> None:
    busy, events = [0.0], Events()
    dog = _dog(busy, events)
    for value in [0.0, 0.02, 0.9, 0.0, 0.99] * 20:
        busy[0] = value
        dog.check()
    assert events.log == []


def test_past_the_exit_time_it_asks_once_to_end_the_process() -> None:
    busy, events = [0.0], Events()
    dog = _dog(busy, events, exit_after_s=5.0)
    for value in (2.0, 4.0, 6.0, 8.0):
        busy[0] = value
        dog.check()
    assert [kind for kind, _ in events.log] == ["stall", "exit"] and events.log[1][1] == 6.0


def test_a_failing_callback_does_not_end_the_watch() -> None:
    busy = [5.0]

    def broken(_busy: float) -> None:
        raise RuntimeError("token already gone")

    recovered = []
    dog = Watchdog(
        lambda: busy[0], stall_after_s=1.0, on_stall=broken, on_recover=lambda: recovered.append(1)
    )
    dog.check()
    busy[0] = 0.0
    dog.check()
    assert recovered == [1]


def test_bad_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="stall_after_s"):
        Watchdog(lambda: 0.0, stall_after_s=0.0, on_stall=print, on_recover=print)
    with pytest.raises(ValueError, match="exit_after_s"):
        Watchdog(lambda: 0.0, stall_after_s=2.0, exit_after_s=1.0, on_stall=print, on_recover=print)


def test_the_loop_reports_its_busy_time_and_the_threaded_watchdog_sees_a_hung_compute() -> None:
    release = threading.Event()
    hung = hung_spec(release)
    loop = ServiceLoop(hung, lambda *_: None)
    events = Events()
    dog = Watchdog(
        loop.busy_s, stall_after_s=0.2, on_stall=events.stall, on_recover=events.recover, period_s=0.02
    )
    assert loop.busy_s() == 0.0
    loop.start()
    dog.start()
    try:
        loop.offer("dgp/v1/ego/goals", goals_payload("ego"))
        deadline = time.monotonic() + 5.0
        while not dog.stalled and time.monotonic() < deadline:
            time.sleep(0.02)
        assert dog.stalled and loop.busy_s() > 0.2
        release.set()
        deadline = time.monotonic() + 5.0
        while dog.stalled and time.monotonic() < deadline:
            time.sleep(0.02)
        assert not dog.stalled and loop.busy_s() == 0.0
        assert [kind for kind, _ in events.log] == ["stall", "recover"]
    finally:
        dog.stop()
        loop.stop()
