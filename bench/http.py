"""``dgp bench http``: latency and throughput of ``POST /v1/predict-goals`` through the real stack.

Starts ``dgp up`` (router, perception, goal-flow, mpc, gateway on a free port) unless ``--url``
names a running gateway, then sends one town01 camera frame (PNG, base64 JSON) with its route
and ego state, **open loop**: request ``i`` is sent at ``t0 + i / rate`` whether or not earlier
ones have finished, and its latency is measured from that scheduled time to the end of its
response (so queueing shows up instead of slowing the sender: no coordinated omission).

Phases: a short warm-up; **fixed** at ``--rate-hz`` (20) for ``--duration-s`` -> p50/p99 and the
gateway's own per-stage medians; **ramp** through increasing rates for ``--step-s`` each until a
step's p99 reaches ``--p99-limit-ms`` (100), more than 1 % fail, or fewer than 95 % of the
offered requests per second complete -> ``max_sustained_rps``, the highest rate that passed.
The load generator runs on the same machine as the stack and competes for its CPUs.

Writes ``{"fixed": {...}, "ramp": [...], "max_sustained_rps", ...}`` (``--json PATH``).
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from bench.timing import write_report

__all__ = ["RAMP_RATES_HZ", "request_body", "run_phase", "run", "main"]

RAMP_RATES_HZ = (20, 30, 40, 50, 60, 80, 100, 130, 160, 200, 250, 320)
"""Offered rates of the ramp [requests/s]."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def request_body(num_goals: int, plan: bool) -> bytes:
    """The JSON body sent by every request: the first town01 frame (PNG), its route, ego pose,
    speed and target speed."""
    from clients.http.client import encode_png
    from clients.sim.env import SimEnv
    from services.core.camera import CAMERA_FIELDS

    obs = SimEnv("town01", 0, 0).reset()
    body = {
        "image": {"data": base64.b64encode(encode_png(obs.image)).decode("ascii"), "encoding": "png"},
        "camera": {k: getattr(obs.camera, k) for k in CAMERA_FIELDS},
        "waypoints": np.asarray(obs.route.waypoints_xy_m, dtype=float).tolist(),
        "ego": {"x_m": obs.ego.x_m, "y_m": obs.ego.y_m, "yaw_rad": obs.ego.yaw_rad},
        "speed_mps": max(0.0, float(obs.ego.speed_mps)),
        "target_speed_mps": float(obs.target_speed_mps),
        "num_goals": num_goals,
        "plan": plan,
        "vehicle_id": "bench-http",
    }
    return json.dumps(body).encode()


async def run_phase(
    client: Any, body: bytes, rate_hz: float, duration_s: float, headers: dict[str, str], keep_timings: bool
) -> dict[str, Any]:
    """Send ``rate_hz * duration_s`` requests open loop; latency and outcome of each.

    Returns ``{"rate_hz", "duration_s", "requests", "ok", "errors", "status_counts",
    "achieved_rps", "p50_ms", "p90_ms", "p99_ms", "max_ms"}`` (+ ``"gateway_timings_p50_ms"``
    with ``keep_timings``). Latency percentiles are over successful requests.
    """
    import httpx

    n = max(1, int(round(rate_hz * duration_s)))
    latencies: list[float] = []
    statuses: dict[str, int] = defaultdict(int)
    stage_ms: dict[str, list[float]] = defaultdict(list)

    async def one(scheduled: float) -> None:
        try:
            response = await client.post("/v1/predict-goals", content=body, headers=headers)
            status = str(response.status_code)
            if response.status_code == 200:
                latencies.append((time.perf_counter() - scheduled) * 1e3)
                if keep_timings:
                    for stage, ms in response.json().get("timings_ms", {}).items():
                        stage_ms[stage].append(float(ms))
        except httpx.TimeoutException:
            status = "timeout"
        except httpx.HTTPError as exc:
            status = type(exc).__name__
        statuses[status] += 1

    t0 = time.perf_counter() + 0.05
    tasks = []
    for i in range(n):
        scheduled = t0 + i / rate_hz
        delay = scheduled - time.perf_counter()
        if delay > 0:
            await asyncio.sleep(delay)
        tasks.append(asyncio.create_task(one(scheduled)))
    await asyncio.gather(*tasks)
    elapsed = time.perf_counter() - t0
    lat = np.asarray(latencies) if latencies else np.asarray([np.nan])
    out: dict[str, Any] = {
        "rate_hz": rate_hz,
        "duration_s": duration_s,
        "requests": n,
        "ok": len(latencies),
        "errors": n - len(latencies),
        "status_counts": dict(sorted(statuses.items())),
        "achieved_rps": len(latencies) / elapsed,
        "p50_ms": float(np.percentile(lat, 50)),
        "p90_ms": float(np.percentile(lat, 90)),
        "p99_ms": float(np.percentile(lat, 99)),
        "max_ms": float(np.max(lat)),
    }
    if keep_timings:
        out["gateway_timings_p50_ms"] = {k: float(np.median(v)) for k, v in sorted(stage_ms.items())}
    return out


def _passes(step: dict[str, Any], p99_limit_ms: float) -> bool:
    return (
        step["ok"] > 0
        and step["p99_ms"] < p99_limit_ms
        and step["errors"] <= 0.01 * step["requests"]
        and step["achieved_rps"] >= 0.95 * step["rate_hz"]
    )


async def _bench(url: str, body: bytes, headers: dict[str, str], args: argparse.Namespace) -> dict[str, Any]:
    import httpx

    limits = httpx.Limits(max_connections=512, max_keepalive_connections=512)
    async with httpx.AsyncClient(base_url=url, timeout=10.0, limits=limits) as client:
        await run_phase(client, body, 10.0, args.warmup_s, headers, keep_timings=False)
        fixed = await run_phase(client, body, args.rate_hz, args.duration_s, headers, keep_timings=True)
        print(
            f"fixed {args.rate_hz:g} req/s: p50 {fixed['p50_ms']:.1f} ms, p99 {fixed['p99_ms']:.1f} ms",
            flush=True,
        )
        ramp, best = [], 0.0
        for rate in RAMP_RATES_HZ:
            step = await run_phase(client, body, float(rate), args.step_s, headers, keep_timings=False)
            step["passed"] = _passes(step, args.p99_limit_ms)
            ramp.append(step)
            print(
                f"ramp {rate} req/s: p99 {step['p99_ms']:.1f} ms, achieved {step['achieved_rps']:.1f}/s, "
                f"errors {step['errors']} -> {'ok' if step['passed'] else 'over'}",
                flush=True,
            )
            if not step["passed"]:
                break
            best = float(rate)
    return {"fixed": fixed, "ramp": ramp, "max_sustained_rps": best}


class _Stack:
    """``dgp up`` with the gateway on a free port, as a child process group."""

    def __init__(self, log_path: Path) -> None:
        self.port = _free_port()
        self.endpoint = f"tcp/127.0.0.1:{_free_port()}"
        self.url = f"http://127.0.0.1:{self.port}"
        self.log_path = log_path
        self.proc: subprocess.Popen | None = None

    def __enter__(self) -> _Stack:
        env = {**os.environ, "DGP_GATEWAY_PORT": str(self.port), "DGP_GATEWAY_LOG_LEVEL": "WARNING"}
        env.pop("DGP_GATEWAY_API_KEY", None)
        cmd = [sys.executable, "-m", "clients.cli", "up", "--listen", self.endpoint]
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        with self.log_path.open("wb") as log:
            self.proc = subprocess.Popen(
                cmd, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True
            )
        return self

    def wait_ready(self, timeout_s: float) -> None:
        import httpx

        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc is not None and self.proc.poll() is not None:
                raise RuntimeError(f"dgp up exited with {self.proc.returncode}; see {self.log_path}")
            try:
                if httpx.get(f"{self.url}/v2/health/ready", timeout=2.0).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.5)
        raise RuntimeError(f"the stack was not ready after {timeout_s:.0f} s; see {self.log_path}")

    def __exit__(self, *_exc: object) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        os.killpg(self.proc.pid, signal.SIGINT)
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Build the request, start (or use) the stack, run the phases; the result dict."""
    body = request_body(args.num_goals, not args.no_plan)
    headers = {"content-type": "application/json"}
    if args.api_key:
        headers["x-api-key"] = args.api_key
    meta = {
        "num_goals": args.num_goals,
        "plan": not args.no_plan,
        "body_bytes": len(body),
        "p99_limit_ms": args.p99_limit_ms,
        "cpus": os.cpu_count(),
        "load_generator": "same machine (asyncio + httpx, open loop)",
    }
    if args.url:
        result = asyncio.run(_bench(args.url.rstrip("/"), body, headers, args))
        return {"url": args.url, "local_stack": False, **meta, **result}
    with _Stack(args.log) as stack:
        t0 = time.perf_counter()
        stack.wait_ready(args.start_timeout_s)
        print(f"stack ready in {time.perf_counter() - t0:.1f} s at {stack.url}", flush=True)
        result = asyncio.run(_bench(stack.url, body, headers, args))
    return {"url": stack.url, "local_stack": True, **meta, **result}


def main(argv: list[str] | None = None) -> int:
    """``dgp bench http``; returns the exit status."""
    p = argparse.ArgumentParser(prog="dgp bench http", description=__doc__.split("\n\n")[0].replace("``", ""))
    p.add_argument("--url", default=None, help="a running gateway (default: start a local stack)")
    p.add_argument("--api-key", default=os.environ.get("DGP_GATEWAY_API_KEY") or None)
    p.add_argument("--num-goals", type=int, default=16)
    p.add_argument("--no-plan", action="store_true", help="goals only (no mpc query)")
    p.add_argument("--rate-hz", type=float, default=20.0, help="rate of the fixed phase [req/s]")
    p.add_argument("--duration-s", type=float, default=None, help="fixed phase length (default 30, quick 8)")
    p.add_argument("--step-s", type=float, default=None, help="ramp step length (default 8, quick 3)")
    p.add_argument("--warmup-s", type=float, default=None, help="warm-up length (default 3, quick 2)")
    p.add_argument("--p99-limit-ms", type=float, default=100.0)
    p.add_argument("--quick", action="store_true", help="short phases (~20 s of load)")
    p.add_argument("--start-timeout-s", type=float, default=600.0)
    p.add_argument("--log", type=Path, default=Path("results/bench-http-stack.log"), help="stack log file")
    p.add_argument("--json", type=Path, default=None, help="write the result here")
    args = p.parse_args(argv)
    args.duration_s = args.duration_s or (8.0 if args.quick else 30.0)
    args.step_s = args.step_s or (3.0 if args.quick else 8.0)
    args.warmup_s = args.warmup_s or (2.0 if args.quick else 3.0)
    try:
        result = run(args)
    except RuntimeError as exc:
        print(f"dgp bench http: {exc}", file=sys.stderr)
        return 1
    write_report(result, args.json, echo=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
