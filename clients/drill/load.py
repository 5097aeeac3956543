"""HTTP load during an evaluation: ``concurrency`` clients post predict-goals requests with
``num_goals`` goals and a plan, back to back, while an evaluation drives one episode through the
same services.

The claim: the vehicle misses no deadline (the services serve streams before queries and take
a query only after at most 4 stream samples, the gateway computes at most
``max_inflight_predictions`` requests at once and answers the rest 503 at once; see
docs/reliability.md). The HTTP side is reported, not judged: how many were answered 200, how
many 503 ``overloaded``, and their latency.
"""

from __future__ import annotations

import contextlib
import io
import statistics
import tempfile
import threading
import time
from pathlib import Path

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
    args = ["--suite", "hills", "--routes", "0", "--seeds", "1", "--agent", agent, "--router", router]
    args += ["--out", str(folder), "--quiet", "--no-video", "--max-steps", str(max_steps)]
    args += ["--deadline-ms", str(deadline_ms)]
    if tls_dir is not None:
        args += ["--tls-dir", str(tls_dir)]
    done = threading.Event()
    status: dict[str, int] = {}

    def evaluate() -> None:
        try:
            with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
                status["eval"] = eval_main(args)
        finally:
            done.set()

    body = {
        "image": {"data": EXAMPLE_PNG_BASE64},
        "waypoints": [[2.0 * k, 0.0] for k in range(20)],
        "speed_mps": 5.0,
        "num_goals": num_goals,
        "plan": True,
    }
    headers = {"X-API-Key": api_key} if api_key else {}
    codes: dict[int, int] = {}
    latencies: list[float] = []
    lock = threading.Lock()

    def client() -> None:
        with httpx.Client(base_url=gateway_url, timeout=30.0, headers=headers) as http:
            while not done.is_set():
                t0 = time.perf_counter()
                try:
                    code = http.post("/v1/predict-goals", json=body).status_code
                except httpx.HTTPError:
                    code = -1
                with lock:
                    codes[code] = codes.get(code, 0) + 1
                    if code == 200:
                        latencies.append(time.perf_counter() - t0)
                if code != 200:
                    time.sleep(0.05)

    # the load first: the episode starts only once the gateway answers, so that every step of it
    # (the agent's warm-up included) runs under the load, however short it is
    pool = [threading.Thread(target=client, daemon=True) for _ in range(concurrency)]
    for t in pool:
        t.start()
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:
        with lock:
            if sum(codes.values()) > 0:
                break
        time.sleep(0.05)
    runner = threading.Thread(target=evaluate, daemon=True)
    runner.start()
    runner.join(600.0)
    done.set()
    for t in pool:
        t.join(60.0)
    records = EpisodeStore(folder).load_all(infrastructure=True)
    record = records[0] if records else None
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
        "no record (eval exit {})".format(status.get("eval"))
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
    return report
