"""Process drills: SIGSTOP and SIGKILL of a running service, timed through its liveliness token.

``stop``: SIGSTOP the service's process, time until its token is gone (the session lease, 0.75 s
by default), hold it stopped for ``hold_s``, SIGCONT, time until the token is back.
``kill``: SIGKILL it, time until its token is gone, then until *an* instance of the service is
alive again (its supervisor's restart plus its warm-up: the restart budget).

The process is found from the instance id of its token: the default ``<hostname>-<pid>`` on
this host (or ``pid`` given explicitly). Only processes of this machine can be signalled.
"""

from __future__ import annotations

import os
import signal
import socket
import threading
import time
from typing import Any

from clients.drill.report import DrillReport

__all__ = [
    "TokenWatch",
    "check_back",
    "check_gone",
    "find_local_instance",
    "kill_timed",
    "run_kill",
    "run_stop",
]


class TokenWatch:
    """Liveliness events of one service, timestamped (monotonic)."""

    def __init__(self, session: Any, service: str) -> None:
        from services.runtime.liveliness import watch_alive

        self.events: list[tuple[float, str, bool]] = []
        self._cv = threading.Condition()

        def on_change(_service: str, instance: str, alive: bool) -> None:
            with self._cv:
                self.events.append((time.monotonic(), instance, alive))
                self._cv.notify_all()

        self._sub = watch_alive(session, on_change, service=service)

    def wait(self, since: float, timeout_s: float, match: Any) -> float | None:
        """Seconds from ``since`` to the first event after ``since`` that ``match(instance, alive)``
        accepts; ``None`` after ``timeout_s``."""
        deadline = since + timeout_s
        with self._cv:
            while True:
                for t, instance, alive in self.events:
                    if t >= since and match(instance, alive):
                        return t - since
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cv.wait(left)

    def close(self) -> None:
        self._sub.undeclare()


def find_local_instance(session: Any, service: str, pid: int | None = None) -> tuple[str, int]:
    """``(instance id, pid)`` of a live instance of ``service`` running on this host.

    Raises:
        LookupError: none is alive, or none has a ``<hostname>-<pid>`` id of this host (give
            ``pid``), or the pid is not a running process.
    """
    from services.runtime.liveliness import alive_instances
    from services.runtime.settings import default_instance_id

    live = [inst for svc, inst in alive_instances(session, service, timeout_s=1.0) if svc == service]
    if not live:
        raise LookupError(f"no live instance of {service!r} on the bus")
    if pid is not None:
        chosen = next((i for i in live if i.endswith(f"-{pid}")), live[0])
    else:
        host = default_instance_id().rsplit("-", 1)[0]
        mine = [i for i in live if i.rsplit("-", 1)[0] == host and i.rsplit("-", 1)[-1].isdigit()]
        if not mine:
            raise LookupError(
                f"live {service} instances {live} are not <hostname>-<pid> ids of this host "
                f"({socket.gethostname()}); pass --pid"
            )
        chosen, pid = mine[0], int(mine[0].rsplit("-", 1)[1])
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        raise LookupError(f"process {pid} of {service} instance {chosen!r} does not run here") from None
    return chosen, pid


def check_gone(report: DrillReport, gone_s: float | None, within_s: float = 1.0) -> bool:
    """Record the claim "the liveliness token is gone within ``within_s``" for a token that went
    ``gone_s`` seconds after the signal (``None``: never)."""
    return report.check(
        f"the liveliness token is gone within {within_s:g} s",
        gone_s is not None and gone_s <= within_s,
        "never gone" if gone_s is None else f"gone after {gone_s:.2f} s",
    )


def run_stop(
    session: Any, service: str, *, pid: int | None = None, hold_s: float = 3.0, gone_within_s: float = 1.0
) -> DrillReport:
    """SIGSTOP / SIGCONT drill (module docstring)."""
    report = DrillReport(f"stop {service}")
    instance, pid = find_local_instance(session, service, pid)
    watch = TokenWatch(session, service)
    try:
        t0 = time.monotonic()
        os.kill(pid, signal.SIGSTOP)
        report.tried.append(f"SIGSTOP of {service} instance {instance!r} (pid {pid}), held {hold_s:.1f} s")
        gone = watch.wait(t0, max(hold_s, gone_within_s + 5.0), lambda i, a: i == instance and not a)
        remaining = hold_s - (time.monotonic() - t0)
        if remaining > 0:
            time.sleep(remaining)
    finally:
        t1 = time.monotonic()
        os.kill(pid, signal.SIGCONT)
    try:
        back = watch.wait(t1, 15.0, lambda i, a: i == instance and a)
    finally:
        watch.close()
    report.tried.append("SIGCONT")
    report.figures.update(
        {
            "token_gone_after_s": None if gone is None else round(gone, 3),
            "token_back_after_s": None if back is None else round(back, 3),
        }
    )
    check_gone(report, gone, gone_within_s)
    report.check(
        "after SIGCONT the token returns within 15 s",
        back is not None,
        "not back" if back is None else f"back after {back:.2f} s",
    )
    return report


def kill_timed(
    watch: TokenWatch, pid: int, instance: str, restart_budget_s: float
) -> tuple[float | None, float | None]:
    """SIGKILL ``pid`` (the process of ``instance``); ``(seconds until its token was gone, seconds
    until another instance of the service was alive)``, each None when it did not happen in time
    (10 s, ``restart_budget_s``). Closes ``watch``."""
    try:
        t0 = time.monotonic()
        os.kill(pid, signal.SIGKILL)
        gone = watch.wait(t0, 10.0, lambda i, a: i == instance and not a)
        back = watch.wait(t0, restart_budget_s, lambda i, a: a and i != instance)
    finally:
        watch.close()
    return gone, back


def check_back(report: DrillReport, back_s: float | None, restart_budget_s: float) -> bool:
    """Record the claim "a new instance is alive within the restart budget" for one that was alive
    ``back_s`` seconds after the kill (``None``: none came back)."""
    return report.check(
        f"a new instance is alive within the restart budget ({restart_budget_s:g} s; needs a "
        "supervisor: dgp up or compose)",
        back_s is not None,
        "none came back" if back_s is None else f"alive after {back_s:.2f} s",
    )


def run_kill(
    session: Any, service: str, *, pid: int | None = None, restart_budget_s: float = 30.0
) -> DrillReport:
    """SIGKILL drill (module docstring)."""
    report = DrillReport(f"kill {service}")
    instance, pid = find_local_instance(session, service, pid)
    report.tried.append(f"SIGKILL of {service} instance {instance!r} (pid {pid})")
    gone, back = kill_timed(TokenWatch(session, service), pid, instance, restart_budget_s)
    report.figures.update(
        {
            "token_gone_after_s": None if gone is None else round(gone, 3),
            "new_instance_alive_after_s": None if back is None else round(back, 3),
        }
    )
    check_gone(report, gone)
    check_back(report, back, restart_budget_s)
    return report
