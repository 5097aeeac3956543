"""Spoofing: a process that is not the mpc publishes a control for a vehicle and declares a fake
liveliness token for the mpc. On the secured bus (``dgp up --secure``) neither may reach anyone,
and a process without a certificate cannot even connect; this drill reports what a subscriber
acting as the vehicle's harness saw.

On the plain bus (no ``--tls-dir``) there is no access control, so the claims fail, and the drill
says so: that is the truth about an open bus, and the reason to keep it on loopback or to run
the secured one.
"""

from __future__ import annotations

import queue
import time
from collections.abc import Callable
from typing import Any

from clients.drill.report import DrillReport

__all__ = ["run_spoof"]


def run_spoof(
    harness_session: Any,
    spoofer_session: Any,
    *,
    vehicle: str = "drill-spoof",
    seconds: float = 2.0,
    plain_connect: Callable[[], bool] | None = None,
) -> DrillReport:
    """Publish from ``spoofer_session`` (no credentials, or a certificate without the right),
    watch from ``harness_session``. ``plain_connect``, when given, tries a session without any
    certificate and says whether it opened (a claim of its own)."""
    from services.core.types import NormalisedControl
    from services.runtime import codec
    from services.runtime.liveliness import alive_instances
    from services.runtime.topics import ALIVE, CONTROL

    report = DrillReport("spoof")
    if plain_connect is not None:
        opened = plain_connect()
        report.tried.append("opened a session without a certificate")
        report.check(
            "a process without a certificate cannot open a session",
            not opened,
            "opened" if opened else "refused",
        )
    got: queue.Queue = queue.Queue()
    sub = harness_session.declare_subscriber(CONTROL.key(vehicle), lambda s: got.put(s.payload.to_bytes()))
    token = None
    try:
        header = codec.make_header(vehicle, episode_id="spoof", sequence=1)
        payload = codec.encode_control(header, NormalisedControl(1.0, 0.0, 1.0)).SerializeToString()
        deadline = time.monotonic() + seconds
        sent = 0
        while time.monotonic() < deadline:
            spoofer_session.put(CONTROL.key(vehicle), payload)
            sent += 1
            time.sleep(0.05)
        received = got.qsize()
        report.tried.append(f"published {sent} full-throttle, full-left controls for vehicle {vehicle!r}")
        report.check(
            "a control from a publisher without credentials does not reach the vehicle's harness",
            received == 0,
            f"{received} of {sent} arrived" + (" (the bus is open: no access control)" if received else ""),
        )
        token = spoofer_session.liveliness().declare_token(ALIVE("mpc", "spoofed"))
        time.sleep(0.5)
        seen = ("mpc", "spoofed") in alive_instances(harness_session, "mpc", timeout_s=1.0)
        report.tried.append("declared the liveliness token of a fake mpc instance 'spoofed'")
        report.check(
            "a fake liveliness token from a process without credentials is not seen",
            not seen,
            "seen by the health checks" if seen else "not seen",
        )
        report.figures.update({"controls_sent": sent, "controls_received": received, "fake_token_seen": seen})
    finally:
        if token is not None:
            token.undeclare()
        sub.undeclare()
    return report
