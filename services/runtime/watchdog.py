"""Compute watchdog: a service whose worker stops making progress stops saying it is alive.

Why. A service's liveliness token (:mod:`services.runtime.liveliness`) belongs to its zenoh
session, which a Rust runtime keeps up by itself. A worker stuck in one compute (a deadlock, a
pathological input, a hung accelerator call) leaves the session, and so the token, up: every
health check says *alive* while no vehicle gets an answer. The watchdog ties the token to the
worker's progress instead.

Rule. Every ``period_s`` the watchdog reads how long the worker has been busy with the item in
hand (:meth:`services.runtime.loop.ServiceLoop.busy_s`; 0 while it waits for work, so an idle
service is never stalled):

* busy for more than ``stall_after_s``: **stalled**; ``on_stall(busy_s)`` runs once (the service
  withdraws its token: health checks fail, the harness and supervisor see it gone);
* the worker finishes that item (busy drops below ``stall_after_s``): **recovered**;
  ``on_recover()`` runs once (the token is declared again);
* busy for more than ``exit_after_s`` (when > 0): ``on_exit(busy_s)`` runs once; the service
  ends its process then, so that ``dgp up`` or the container runtime restarts it (a thread
  stuck in native code cannot be interrupted from Python).

A whole process that is stopped (SIGSTOP) or cut off is the router's to notice: services
open their sessions with a short lease (``ServiceSettings.zenoh_lease_ms``, 0.75 s), so its
token vanishes within a second (docs/reliability.md).

The watchdog is transport-free (it calls the three callbacks), so it is unit-testable.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

__all__ = ["WATCHDOG_EXIT_STATUS", "Watchdog"]

log = logging.getLogger(__name__)

WATCHDOG_EXIT_STATUS = 70
"""Exit status of a service ended by its watchdog (``EX_SOFTWARE``)."""


class Watchdog:
    """Watch ``busy_s()`` from a daemon thread (module docstring).

    Args:
        busy_s: how long the worker has been busy with its current item [s]; 0 when idle.
        stall_after_s: busy longer than this is a stall [s]; must be > 0.
        exit_after_s: busy longer than this calls ``on_exit`` [s]; 0 never does.
        on_stall: called with the busy time when a stall starts.
        on_recover: called when the stalled item is done.
        on_exit: called with the busy time once ``exit_after_s`` is passed.
        period_s: how often to look [s].
    """

    def __init__(
        self,
        busy_s: Callable[[], float],
        *,
        stall_after_s: float,
        exit_after_s: float = 0.0,
        on_stall: Callable[[float], None],
        on_recover: Callable[[], None],
        on_exit: Callable[[float], None] | None = None,
        period_s: float = 0.1,
    ) -> None:
        if not stall_after_s > 0.0:
            raise ValueError(f"stall_after_s must be > 0, got {stall_after_s}")
        if exit_after_s < 0.0 or (0.0 < exit_after_s < stall_after_s):
            raise ValueError(
                f"exit_after_s must be 0 (never) or at least stall_after_s ({stall_after_s}), got {exit_after_s}"
            )
        if not period_s > 0.0:
            raise ValueError(f"period_s must be > 0, got {period_s}")
        self._busy_s = busy_s
        self.stall_after_s = float(stall_after_s)
        self.exit_after_s = float(exit_after_s)
        self._on_stall = on_stall
        self._on_recover = on_recover
        self._on_exit = on_exit
        self.period_s = float(period_s)
        self.stalled = False
        """Whether the worker is stalled now."""
        self.stalls = 0
        """Stalls seen so far."""
        self._exited = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def check(self) -> None:
        """Look once and run the callbacks the rule asks for (what the thread does each period)."""
        busy = float(self._busy_s())
        if busy > self.stall_after_s:
            if not self.stalled:
                self.stalled = True
                self.stalls += 1
                self._call(self._on_stall, busy)
            if self.exit_after_s > 0.0 and busy > self.exit_after_s and not self._exited:
                self._exited = True
                if self._on_exit is not None:
                    self._call(self._on_exit, busy)
        elif self.stalled:
            self.stalled = False
            self._call(self._on_recover)

    @staticmethod
    def _call(fn: Callable[..., None], *args: float) -> None:
        try:
            fn(*args)
        except Exception:  # a failing callback must not end the watch
            log.exception("watchdog callback %r failed", fn)

    def start(self) -> Watchdog:
        """Watch from a daemon thread until :meth:`stop`; returns ``self``."""
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="watchdog", daemon=True)
            self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            self.check()

    def stop(self) -> None:
        """End the watch."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
