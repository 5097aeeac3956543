"""Input bombs: a route of 10^8 m and a PNG of 13000 x 13000 px (about 21 KB compressed, 169
megapixels decoded), on the bus to each service that takes them and over HTTP to the gateway.

Claims, per bomb and target: the answer is a clear error (an ``Error`` reply with
``INVALID_ARGUMENT`` or ``MALFORMED`` on the bus, a 4xx in the error envelope over HTTP) within
``answer_within_s`` (100 ms), the target's resident memory grows by less than
``max_rss_growth_mb`` (50 MB; measured when the process runs on this host), and the pipeline
answers a normal request right after (perception -> goal-flow -> mpc on the bus).
"""

from __future__ import annotations

import struct
import time
import zlib
from typing import Any

from clients.drill.report import DrillReport

__all__ = ["png_bomb", "run_bombs"]

ROUTE_BOMB_M = 1e8
PNG_BOMB_SIDE_PX = 13_000


def png_bomb(side_px: int = PNG_BOMB_SIDE_PX) -> bytes:
    """A valid 1-bit grayscale PNG of ``side_px`` x ``side_px`` zeros (a few KB per 10^8 px)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    row = b"\x00" + b"\x00" * ((side_px + 7) // 8)
    compressor = zlib.compressobj(9)
    idat = b"".join(compressor.compress(row) for _ in range(side_px)) + compressor.flush()
    ihdr = struct.pack(">IIBBBBB", side_px, side_px, 1, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def _rss_mb(pid: int | None) -> float | None:
    if pid is None:
        return None
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def _query(session: Any, service: str, payload: bytes, timeout_s: float = 5.0) -> tuple[float, bool, bytes]:
    """``(seconds, ok, reply bytes)`` of one RPC query; ``ok`` False for an error reply."""
    import zenoh

    from services.runtime.topics import RPC

    t0 = time.perf_counter()
    for reply in session.get(
        RPC(service).key, payload=payload, timeout=timeout_s, target=zenoh.QueryTarget.BEST_MATCHING
    ):
        if reply.ok is not None:
            return time.perf_counter() - t0, True, reply.ok.payload.to_bytes()
        return time.perf_counter() - t0, False, reply.err.payload.to_bytes()
    raise TimeoutError(f"no answer from {service} within {timeout_s} s")


def _normal_chain(session: Any, observation: Any) -> tuple[bytes, bytes, bytes]:
    """A normal request through perception, goal-flow and mpc; their replies' bytes."""
    _, ok, embedding = _query(session, "perception", observation.SerializeToString())
    if not ok:
        raise RuntimeError("perception refused a valid observation")
    _, ok, goals = _query(session, "goal-flow", embedding)
    if not ok:
        raise RuntimeError("goal-flow refused perception's embedding")
    _, ok, plan = _query(session, "mpc", goals)
    if not ok:
        raise RuntimeError("mpc refused goal-flow's goals")
    return embedding, goals, plan


def _pid_of(session: Any, service: str) -> int | None:
    from clients.drill.liveness import find_local_instance

    try:
        return find_local_instance(session, service)[1]
    except LookupError:
        return None


def run_bombs(
    session: Any,
    *,
    gateway_url: str | None = None,
    api_key: str | None = None,
    answer_within_s: float = 0.1,
    max_rss_growth_mb: float = 50.0,
) -> DrillReport:
    """Send the bombs (module docstring) and check the claims."""
    from clients.drill.samples import valid_messages

    report = DrillReport("bombs")
    observation = valid_messages()["Observation"]
    embedding, goals, _plan = _normal_chain(session, observation)
    bomb_png = png_bomb()
    report.figures["png_bomb_bytes"] = len(bomb_png)
    for service, what, payload in _bus_bombs(observation, embedding, goals, bomb_png):
        _send_bus_bomb(report, session, service, what, payload, answer_within_s, max_rss_growth_mb)
    _check_normal_after_bombs(report, session, observation)
    if gateway_url:
        _http_bombs(report, session, gateway_url, api_key, bomb_png, answer_within_s, max_rss_growth_mb)
    return report


def _bomb_route(msg: Any) -> None:
    """Replace the route of ``msg`` by one straight segment of :data:`ROUTE_BOMB_M` metres."""
    del msg.route.x_m[:]
    del msg.route.y_m[:]
    msg.route.x_m.extend([0.0, ROUTE_BOMB_M])
    msg.route.y_m.extend([0.0, 0.0])


def _bus_bombs(
    observation: Any, embedding: bytes, goals: bytes, bomb_png: bytes
) -> list[tuple[str, str, bytes]]:
    """``(service, what, payload)`` of each bus bomb: the route bomb in each service's input, then the PNG
    bomb in an observation."""
    from protos.dgp.v1 import embedding_pb2, goals_pb2, sensors_pb2

    bombs: list[tuple[str, str, bytes]] = []
    for service, base, parse in (
        ("perception", observation.SerializeToString(), type(observation)),
        ("goal-flow", embedding, embedding_pb2.SceneEmbedding),
        ("mpc", goals, goals_pb2.GoalSet),
    ):
        msg = parse()
        msg.ParseFromString(base)
        _bomb_route(msg)
        bombs.append((service, f"route of {ROUTE_BOMB_M:.0e} m", msg.SerializeToString()))
    msg = type(observation)()
    msg.CopyFrom(observation)
    msg.camera.image.encoding = sensors_pb2.Image.ENCODING_PNG
    msg.camera.image.data = bomb_png
    bombs.append(
        (
            "perception",
            f"PNG of {PNG_BOMB_SIDE_PX}x{PNG_BOMB_SIDE_PX} px ({len(bomb_png)} B)",
            msg.SerializeToString(),
        )
    )
    return bombs


def _error_reply(reply: bytes) -> tuple[str, str]:
    """``(code name, message)`` of an ``Error`` reply; ``("", "<undecodable error reply>")`` if it is none."""
    from protos.dgp.v1 import error_pb2
    from services.runtime import codec

    try:
        err = codec.decode_error(reply)
        return error_pb2.Error.Code.Name(err.code), err.message
    except (codec.DecodeError, ValueError):
        return "", "<undecodable error reply>"


def _send_bus_bomb(
    report: DrillReport,
    session: Any,
    service: str,
    what: str,
    payload: bytes,
    answer_within_s: float,
    max_rss_growth_mb: float,
) -> None:
    """Query ``service`` with one bomb; check for a clear error in time and the resident memory growth [MB]."""
    pid = _pid_of(session, service)
    before = _rss_mb(pid)
    seconds, ok, reply = _query(session, service, payload)
    after = _rss_mb(pid)
    label = f"bus {service}: {what}"
    report.tried.append(f"{label}: answered in {seconds * 1000:.1f} ms")
    code = message = ""
    if not ok:
        code, message = _error_reply(reply)
    clear = (not ok) and ("INVALID_ARGUMENT" in code or "MALFORMED" in code)
    report.check(
        f"{label}: a clear error within {answer_within_s * 1000:.0f} ms",
        clear and seconds <= answer_within_s,
        f"{'accepted!' if ok else code + ': ' + message[:120]}; {seconds * 1000:.1f} ms",
    )
    if before is not None and after is not None:
        report.check(
            f"{label}: resident memory up by < {max_rss_growth_mb:g} MB",
            after - before < max_rss_growth_mb,
            f"{before:.0f} -> {after:.0f} MB",
        )
    report.figures[label] = {
        "answer_s": round(seconds, 4),
        "rss_before_mb": before,
        "rss_after_mb": after,
    }


def _check_normal_after_bombs(report: DrillReport, session: Any, observation: Any) -> None:
    """Check that a normal request still goes through perception, goal-flow and mpc after the bombs."""
    t0 = time.perf_counter()
    try:
        _normal_chain(session, observation)
        report.check(
            "a normal request through all three services is answered after the bombs",
            True,
            f"{(time.perf_counter() - t0) * 1000:.0f} ms",
        )
    except (RuntimeError, TimeoutError) as exc:
        report.check(
            "a normal request through all three services is answered after the bombs", False, str(exc)
        )


def _http_bombs(
    report: DrillReport,
    session: Any,
    url: str,
    api_key: str | None,
    bomb_png: bytes,
    answer_within_s: float,
    max_rss_growth_mb: float,
) -> None:
    import json

    import httpx

    from services.gateway.schemas import EXAMPLE_PNG_BASE64

    headers = {"X-API-Key": api_key} if api_key else {}
    waypoints = [[float(2 * i), 0.0] for i in range(20)]
    cases = [
        (
            f"route of {ROUTE_BOMB_M:.0e} m",
            {
                "json": {
                    "image": {"data": EXAMPLE_PNG_BASE64},
                    "waypoints": [[0.0, 0.0], [ROUTE_BOMB_M, 0.0]],
                    "speed_mps": 3.0,
                }
            },
        ),
        (
            f"PNG of {PNG_BOMB_SIDE_PX}x{PNG_BOMB_SIDE_PX} px",
            {
                "files": {"image": ("bomb.png", bomb_png, "image/png")},
                "data": {"request": json.dumps({"waypoints": waypoints, "speed_mps": 3.0})},
            },
        ),
    ]
    pid = _pid_of(session, "gateway")
    with httpx.Client(base_url=url, timeout=10.0, headers=headers) as client:
        for what, kwargs in cases:
            before = _rss_mb(pid)
            t0 = time.perf_counter()
            r = client.post("/v1/predict-goals", **kwargs)
            seconds = time.perf_counter() - t0
            after = _rss_mb(pid)
            label = f"HTTP gateway: {what}"
            report.tried.append(f"{label}: {r.status_code} in {seconds * 1000:.1f} ms")
            try:
                err = r.json().get("error", {})
            except ValueError:
                err = {}
            report.check(
                f"{label}: a 4xx in the error envelope within {answer_within_s * 1000:.0f} ms",
                400 <= r.status_code < 500 and bool(err.get("code")) and seconds <= answer_within_s,
                f"{r.status_code} {err.get('code')}: {str(err.get('message'))[:120]}; {seconds * 1000:.1f} ms",
            )
            if before is not None and after is not None:
                report.check(
                    f"{label}: resident memory up by < {max_rss_growth_mb:g} MB",
                    after - before < max_rss_growth_mb,
                    f"{before:.0f} -> {after:.0f} MB",
                )
            report.figures[label] = {"status": r.status_code, "answer_s": round(seconds, 4)}
