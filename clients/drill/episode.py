"""Mid-episode drill: SIGSTOP or SIGKILL a service while a real evaluation drives through it.

An evaluation of ``agent`` (default ``route-mpc``, which needs only the mpc) starts on the
running stack; once the harness has received ``stop_after_steps`` controls on the bus (wall time
is no measure: an episode of route-mpc runs at a few hundred steps a second, and ends before
any fixed delay on a fast machine) the drill signals ``service``:

* ``signal_name="stop"``: SIGSTOP for ``stop_for_s`` (longer than the 40 missed deadlines that
  end an episode as an infrastructure failure), then SIGCONT;
* ``signal_name="kill"``: SIGKILL, and the service's supervisor (``dgp up``, compose) must start
  a new instance within ``restart_budget_s``;

then it runs the same evaluation again, as a user resuming would.

Claims: the service's liveliness token is gone within 1 s; the harness answered every missed
step with its fail-safe brake and stored the episode as an ``infrastructure`` failure, not a
timeout, and not counted; (kill) a new instance is alive within the restart budget; the resumed
evaluation drove that episode again and counted it.
"""

from __future__ import annotations

import contextlib
import io
import os
import signal
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from clients.drill.evals import eval_args
from clients.drill.report import DrillReport

if TYPE_CHECKING:
    from clients.drill.liveness import TokenWatch

__all__ = ["run_episode_drill"]


def run_episode_drill(
    session: Any,
    router: str,
    *,
    service: str = "mpc",
    agent: str = "route-mpc",
    stop_after_steps: int = 40,
    first_step_timeout_s: float = 60.0,
    stop_for_s: float = 6.0,
    signal_name: str = "stop",
    restart_budget_s: float = 30.0,
    tls_dir: str | None = None,
    out: str | os.PathLike[str] | None = None,
    pid: int | None = None,
) -> DrillReport:
    """Run the drill (module docstring) on the stack at ``router``."""
    from clients.drill.liveness import TokenWatch, check_back, check_gone, find_local_instance, kill_timed
    from clients.harness.episode import INFRASTRUCTURE_STREAK_STEPS
    from clients.harness.eval import main as eval_main
    from clients.harness.metrics import EpisodeStore

    if signal_name not in ("stop", "kill"):
        raise ValueError(f"signal_name must be 'stop' or 'kill', got {signal_name!r}")
    report = DrillReport(f"episode ({agent}, SIG{signal_name.upper()} {service})")
    instance, pid = find_local_instance(session, service, pid)
    folder = Path(out) if out is not None else Path(tempfile.mkdtemp(prefix="dgp-drill-episode-"))
    args = eval_args(router, folder, agent=agent, tls_dir=tls_dir)
    status: dict[str, int] = {}

    watch = TokenWatch(session, service)
    controls = ControlCount(session)
    runner = threading.Thread(target=_evaluate, args=(eval_main, args, status, "first"), daemon=True)
    runner.start()
    seen = controls.wait_for(stop_after_steps, first_step_timeout_s)
    controls.close()
    when = f"after {seen} controls"
    if signal_name == "stop":
        gone, back = _stop_for(watch, pid, instance, stop_for_s), None
        what = f"SIGSTOP {when} for {stop_for_s:g} s, then SIGCONT"
    else:
        gone, back = kill_timed(watch, pid, instance, restart_budget_s)
        what = f"SIGKILL {when}"
    report.tried.append(f"an eval of {agent} (hills r0 s0) through {service} {instance!r}; {what}")
    runner.join(300.0)
    stored = EpisodeStore(folder).load_all(infrastructure=True)
    first = stored[0] if stored else None
    check_gone(report, gone)
    if signal_name == "stop":
        _check_first(report, first, status.get("first"), INFRASTRUCTURE_STREAK_STEPS)
    else:
        _check_first_after_kill(report, first, status.get("first"), INFRASTRUCTURE_STREAK_STEPS)
        check_back(report, back, restart_budget_s)
    report.tried.append("the same eval again (a resume)")
    _evaluate(eval_main, args, status, "again")
    again = EpisodeStore(folder).load_all()
    _check_resumed(report, again, status.get("again"))
    report.figures.update(
        {
            "token_gone_after_s": None if gone is None else round(gone, 3),
            "new_instance_alive_after_s": None if back is None else round(back, 3),
            "first_termination": None if first is None else first.termination,
            "first_fail_safe_steps": None if first is None else first.deadline_misses,
            "resumed_termination": again[0].termination if again else None,
            "out": str(folder),
        }
    )
    return report


class ControlCount:
    """Counts the Control messages on the bus (every vehicle): the steps an evaluation has driven."""

    def __init__(self, session: Any) -> None:
        from services.runtime import topics

        self.count = 0
        self._cv = threading.Condition()
        self._sub = session.declare_subscriber(topics.CONTROL.wildcard(), self._on_control)

    def _on_control(self, _sample: Any) -> None:
        with self._cv:
            self.count += 1
            self._cv.notify_all()

    def wait_for(self, steps: int, timeout_s: float) -> int:
        """Block until ``steps`` controls were seen or ``timeout_s`` passed; the count then."""
        with self._cv:
            self._cv.wait_for(lambda: self.count >= steps, timeout=timeout_s)
            return self.count

    def close(self) -> None:
        """Undeclare the subscriber."""
        self._sub.undeclare()


def _evaluate(
    eval_main: Callable[[list[str]], int], args: list[str], status: dict[str, int], key: str
) -> None:
    """Run the eval with its output swallowed; its exit status in ``status[key]``."""
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        status[key] = eval_main(args)


def _stop_for(watch: TokenWatch, pid: int, instance: str, stop_for_s: float) -> float | None:
    """SIGSTOP ``pid`` for ``stop_for_s`` seconds, then SIGCONT; seconds until its token was gone (None: not
    within min(stop_for_s, 5 s)). Closes ``watch``."""
    t0 = time.monotonic()
    os.kill(pid, signal.SIGSTOP)
    try:
        gone = watch.wait(t0, min(stop_for_s, 5.0), lambda i, a: i == instance and not a)
        time.sleep(max(0.0, stop_for_s - (time.monotonic() - t0)))
    finally:
        os.kill(pid, signal.SIGCONT)
        watch.close()
    return gone


def _check_first(report: DrillReport, first: Any, eval_status: int | None, streak_steps: int) -> None:
    """Check that the interrupted episode ``first`` is stored as an uncounted infrastructure failure."""
    report.check(
        f"the harness braked on every missed step and ended the episode as an infrastructure failure "
        f"after {streak_steps} misses, not counted",
        first is not None
        and first.termination == "infrastructure"
        and not first.counted
        and first.deadline_misses >= streak_steps,
        "no record"
        if first is None
        else f"termination {first.termination}, {first.deadline_misses} fail-safe "
        f"steps, streaks {first.fail_safe_streaks[-1:] if first.fail_safe_streaks else []}, eval exit {eval_status}",
    )


def _check_first_after_kill(
    report: DrillReport, first: Any, eval_status: int | None, streak_steps: int
) -> None:
    """Check the episode driven through a SIGKILL and restart: the harness braked on every missed
    step, and the episode either went on once the new instance answered (fewer than
    ``streak_steps`` misses in a row: counted, the misses on its record) or ended as an uncounted
    infrastructure failure (a restart slower than ``streak_steps`` steps)."""
    if first is None:
        report.check(
            "the harness braked on every missed step until the new instance answered", False, "no record"
        )
        return
    streak = max((s["steps"] for s in first.fail_safe_streaks), default=0)
    went_on = first.counted and first.termination != "infrastructure" and 0 < streak < streak_steps
    ended = first.termination == "infrastructure" and not first.counted and streak >= streak_steps
    report.check(
        "the harness braked on every missed step; the episode went on once the new instance "
        f"answered (under {streak_steps} misses in a row), or else ended as an uncounted "
        "infrastructure failure",
        (went_on or ended) and first.deadline_misses >= streak,
        f"termination {first.termination}, counted {first.counted}, {first.deadline_misses} fail-safe steps, "
        f"longest streak {streak}, eval exit {eval_status}",
    )


def _check_resumed(report: DrillReport, again: list[Any], eval_status: int | None) -> None:
    """Check that the resumed eval exited 0 with the episode stored once, counted."""
    report.check(
        "the resumed eval drove the episode again and counted it",
        eval_status == 0 and len(again) == 1 and again[0].counted,
        f"exit {eval_status}, {len(again)} counted record(s)"
        + (f": {again[0].termination}, {again[0].deadline_misses} deadline misses" if again else ""),
    )
