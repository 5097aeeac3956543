"""HTTP load during an evaluation: ``concurrency`` clients post predict-goals requests with
``num_goals`` goals and a plan, back to back, while an evaluation drives one episode through the
same services.

The claim: the vehicle misses no deadline (the services compute a query only in the vehicles'
slack, when it ends before an active vehicle's next sample is due, and refuse it as overloaded
after 2 s of waiting; the gateway computes at most ``max_inflight_predictions`` requests at once
and answers the rest 503 at once; see docs/reliability.md). The HTTP side is reported, not
judged beyond "some were answered": how many were answered 200, how many 503 ``overloaded``, and
their latency.

The client threads stand for remote clients: on Linux each lowers its own scheduling priority to
nice 19, so that the load generator's JSON and socket work, on the same few cores as the stack,
does not take the CPU from the services it is meant to load.
"""

from __future__ import annotations

import contextlib
import functools
import io
import os
import statistics
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from clients.drill.evals import eval_args
from clients.drill.report import DrillReport

__all__ = ["run_load"]


def run_load(
    router: str,
    gateway_url: str,
    *,
    api_key: str | None = None,
    agent: str = "dgp",
    concurrency: int = 64,
    num_goals: int = 256,
    max_steps: int = 400,
    deadline_ms: float = 100.0,
    tls_dir: str | None = None,
) -> DrillReport:
    """Run the drill (module docstring)."""
    import httpx

    from clients.harness.eval import main as eval_main
    from clients.harness.metrics import EpisodeStore
    from services.gateway.schemas import EXAMPLE_PNG_BASE64

    report = DrillReport(f"load ({concurrency} HTTP clients, K = {num_goals}, during a {agent} eval)")
    folder = Path(tempfile.mkdtemp(prefix="dgp-drill-load-"))
    args = eval_args(
        router, folder, agent=agent, max_steps=max_steps, deadline_ms=deadline_ms, tls_dir=tls_dir
    )
    done = threading.Event()
    status: dict[str, int] = {}
    headers = {"X-API-Key": api_key} if api_key else {}
    load = _HttpLoad(
        open_client=functools.partial(httpx.Client, base_url=gateway_url, timeout=30.0, headers=headers),
        http_error=httpx.HTTPError,
        body=_predict_body(EXAMPLE_PNG_BASE64, num_goals),
        done=done,
    )

    # the load first: the episode starts only once the gateway answers, so that every step of it
    # (the agent's warm-up included) runs under the load, however short it is
    pool = load.start(concurrency)
    load.wait_first_answer(60.0)
    runner = threading.Thread(target=_evaluate, args=(eval_main, args, status, done), daemon=True)
    runner.start()
    runner.join(600.0)
    done.set()
    for t in pool:
        t.join(60.0)
    records = EpisodeStore(folder).load_all(infrastructure=True)
    record = records[0] if records else None
    _report_load(
        report,
        load,
        record,
        status.get("eval"),
        agent=agent,
        concurrency=concurrency,
        num_goals=num_goals,
        max_steps=max_steps,
        deadline_ms=deadline_ms,
    )
    return report


def _predict_body(image_base64: str, num_goals: int) -> dict[str, Any]:
    """The predict-goals JSON body every client posts: the example image, a straight 38 m route, a plan."""
    return {
        "image": {"data": image_base64},
        "waypoints": [[2.0 * k, 0.0] for k in range(20)],
        "speed_mps": 5.0,
        "num_goals": num_goals,
        "plan": True,
    }


def _evaluate(
    eval_main: Callable[[list[str]], int], args: list[str], status: dict[str, int], done: threading.Event
) -> None:
    """Run the eval with its output swallowed, its exit status in ``status["eval"]``; sets ``done`` at the end."""
    try:
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            status["eval"] = eval_main(args)
    finally:
        done.set()


@dataclass
class _HttpLoad:
    """HTTP clients posting ``body`` to predict-goals back to back until ``done``, and their tally.

    Attributes:
        open_client: makes one ``httpx.Client`` on the gateway (base URL, timeout, API key header).
        http_error: the exception a failed request raises (``httpx.HTTPError``), counted as status -1.
        codes: ``{HTTP status: count}``.
        latencies_s: the latency of each 200 answer [s].
    """

    open_client: Callable[[], Any]
    http_error: type[Exception]
    body: dict[str, Any]
    done: threading.Event
    codes: dict[int, int] = field(default_factory=dict)
    latencies_s: list[float] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def start(self, concurrency: int) -> list[threading.Thread]:
        """Start ``concurrency`` daemon client threads; returns them."""
        pool = [threading.Thread(target=self.client, daemon=True) for _ in range(concurrency)]
        for t in pool:
            t.start()
        return pool

    def client(self) -> None:
        """One client: post, count the status (and a 200's latency), wait 50 ms after anything but a 200."""
        with contextlib.suppress(AttributeError, OSError):  # Linux: this thread alone, to nice 19
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 19)
        with self.open_client() as http:
            while not self.done.is_set():
                t0 = time.perf_counter()
                try:
                    code = http.post("/v1/predict-goals", json=self.body).status_code
                except self.http_error:
                    code = -1
                with self.lock:
                    self.codes[code] = self.codes.get(code, 0) + 1
                    if code == 200:
                        self.latencies_s.append(time.perf_counter() - t0)
                if code != 200:
                    time.sleep(0.05)

    def wait_first_answer(self, timeout_s: float) -> None:
        """Wait until some request was answered (with any status), at most ``timeout_s`` seconds."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                if sum(self.codes.values()) > 0:
                    break
            time.sleep(0.05)


def _report_load(
    report: DrillReport,
    load: _HttpLoad,
    record: Any,
    eval_status: int | None,
    *,
    agent: str,
    concurrency: int,
    num_goals: int,
    max_steps: int,
    deadline_ms: float,
) -> None:
    """Fill ``report``: what was tried, the deadline claim on the episode ``record`` and the figures."""
    codes, latencies = load.codes, load.latencies_s
    report.tried.append(
        f"an eval of {agent} (hills r0 s0, {max_steps} steps, deadline {deadline_ms:g} ms) with {concurrency} "
        f"HTTP clients posting K = {num_goals} with a plan back to back"
    )
    answered = codes.get(200, 0)
    report.tried.append(
        f"HTTP: {sum(codes.values())} requests, statuses {dict(sorted(codes.items()))}"
        + (f", 200s in p50 {statistics.median(latencies) * 1000:.0f} ms" if latencies else "")
    )
    report.check(
        "the vehicle misses no deadline while the HTTP load runs",
        record is not None and record.deadline_misses == 0 and answered > 0,
        f"no record (eval exit {eval_status})"
        if record is None
        else f"{record.deadline_misses} deadline misses in {record.steps} steps ({record.termination}); "
        f"latency p50 {record.latency_p50_ms} ms, p99 {record.latency_p99_ms} ms; {answered} HTTP answers",
    )
    report.figures.update(
        {
            "http_statuses": {str(k): v for k, v in codes.items()},
            "http_p50_s": round(statistics.median(latencies), 4) if latencies else None,
            "deadline_misses": None if record is None else record.deadline_misses,
            "steps": None if record is None else record.steps,
            "agent_latency_p50_ms": None if record is None else record.latency_p50_ms,
            "agent_latency_p99_ms": None if record is None else record.latency_p99_ms,
        }
    )
