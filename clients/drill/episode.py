"""Mid-episode drill: SIGSTOP a service while a real evaluation drives through it.

An evaluation of ``agent`` (default ``route-mpc``, which needs only the mpc) starts on the
running stack; ``stop_after_s`` into it the drill SIGSTOPs ``service`` for ``stop_for_s``
(longer than the 40 missed deadlines that end an episode as an infrastructure failure), then
SIGCONTs it and runs the same evaluation again, as a user resuming would.

Claims: the service's liveliness token is gone within 1 s; the harness answered every missed
step with its fail-safe brake and stored the episode as an ``infrastructure`` failure, not a
timeout, and not counted; the resumed evaluation drove that episode again and counted it.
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
    stop_after_s: float = 3.0,
    stop_for_s: float = 6.0,
    tls_dir: str | None = None,
    out: str | os.PathLike[str] | None = None,
    pid: int | None = None,
) -> DrillReport:
    """Run the drill (module docstring) on the stack at ``router``."""
    from clients.drill.liveness import TokenWatch, check_gone, find_local_instance
    from clients.harness.episode import INFRASTRUCTURE_STREAK_STEPS
    from clients.harness.eval import main as eval_main
    from clients.harness.metrics import EpisodeStore

    report = DrillReport(f"episode ({agent}, SIGSTOP {service})")
    instance, pid = find_local_instance(session, service, pid)
    folder = Path(out) if out is not None else Path(tempfile.mkdtemp(prefix="dgp-drill-episode-"))
    args = _eval_args(router, folder, agent=agent, tls_dir=tls_dir)
    status: dict[str, int] = {}

    watch = TokenWatch(session, service)
    runner = threading.Thread(target=_evaluate, args=(eval_main, args, status, "first"), daemon=True)
    runner.start()
    time.sleep(stop_after_s)
    gone = _stop_for(watch, pid, instance, stop_for_s)
    report.tried.append(
        f"an eval of {agent} (hills r0 s0) through {service} {instance!r}; SIGSTOP after {stop_after_s:g} s "
        f"for {stop_for_s:g} s, then SIGCONT"
    )
    runner.join(300.0)
    stored = EpisodeStore(folder).load_all(infrastructure=True)
    first = stored[0] if stored else None
    check_gone(report, gone)
    _check_first(report, first, status.get("first"), INFRASTRUCTURE_STREAK_STEPS)
    report.tried.append("the same eval again (a resume)")
    _evaluate(eval_main, args, status, "again")
    again = EpisodeStore(folder).load_all()
    _check_resumed(report, again, status.get("again"))
    report.figures.update(
        {
            "token_gone_after_s": None if gone is None else round(gone, 3),
            "first_termination": None if first is None else first.termination,
            "first_fail_safe_steps": None if first is None else first.deadline_misses,
            "resumed_termination": again[0].termination if again else None,
            "out": str(folder),
        }
    )
    return report


def _eval_args(router: str, folder: Path, *, agent: str, tls_dir: str | None) -> list[str]:
    """``dgp eval`` arguments for one quiet episode (hills r0 s0) of ``agent``, stored in ``folder``."""
    args = ["--suite", "hills", "--routes", "0", "--seeds", "1", "--seed-start", "0", "--agent", agent]
    args += ["--router", router, "--out", str(folder), "--quiet", "--no-video"]
    if tls_dir is not None:
        args += ["--tls-dir", str(tls_dir)]
    return args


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


def _check_resumed(report: DrillReport, again: list[Any], eval_status: int | None) -> None:
    """Check that the resumed eval exited 0 with the episode stored once, counted."""
    report.check(
        "the resumed eval drove the episode again and counted it",
        eval_status == 0 and len(again) == 1 and again[0].counted,
        f"exit {eval_status}, {len(again)} counted record(s)"
        + (f": {again[0].termination}, {again[0].deadline_misses} deadline misses" if again else ""),
    )
