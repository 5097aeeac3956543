"""Liveliness tokens ``dgp/v1/alive/<service>/<instance>``: who is up, right now.

A service declares its token once it is ready to answer (after warm-up); the token vanishes
when the service's session closes or its process dies (the router notices the lost link).

Also a health-check command for containers::

    python -m services.runtime.liveliness mpc --connect tcp/router:7447   # exit 0 iff an mpc is alive
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable

import zenoh

from services.runtime.topics import ALIVE

__all__ = ["declare_alive", "alive_instances", "wait_alive", "watch_alive", "main"]


def declare_alive(session: zenoh.Session, service: str, instance: str) -> zenoh.LivelinessToken:
    """Declare the token ``ALIVE(service, instance)``; undeclare it (or close the session) to go away."""
    return session.liveliness().declare_token(ALIVE(service, instance))


def alive_instances(
    session: zenoh.Session, service: str | None = None, timeout_s: float = 1.0
) -> list[tuple[str, str]]:
    """``(service, instance)`` of every live token of ``service`` (``None``: all), sorted."""
    found: set[tuple[str, str]] = set()
    for reply in session.liveliness().get(ALIVE.wildcard(service), timeout=timeout_s):
        if reply.ok is not None:
            try:
                found.add(ALIVE.parse(reply.ok.key_expr))
            except ValueError:
                continue
    return sorted(found)


def wait_alive(
    session: zenoh.Session,
    service: str,
    instance: str | None = None,
    timeout_s: float = 30.0,
    poll_s: float = 0.1,
    check: Callable[[], None] | None = None,
) -> bool:
    """Wait until ``service`` (a given ``instance``, or any) has a token; ``False`` on timeout.

    ``check`` runs once per poll and may raise to end the wait early (the local stack's process
    died, say); the exception propagates."""
    deadline = time.monotonic() + timeout_s
    while True:
        live = alive_instances(session, service, timeout_s=max(poll_s, 0.5))
        if any(instance is None or inst == instance for _, inst in live):
            return True
        if check is not None:
            check()
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll_s)


def watch_alive(
    session: zenoh.Session,
    callback: Callable[[str, str, bool], None],
    service: str | None = None,
    history: bool = True,
) -> zenoh.Subscriber:
    """Call ``callback(service, instance, alive)`` on every token appearing (``True``) or
    vanishing (``False``); with ``history`` the tokens already present are reported first.
    Keep the returned subscriber; undeclare it to stop watching."""

    def on_sample(sample: zenoh.Sample) -> None:
        try:
            svc, inst = ALIVE.parse(sample.key_expr)
        except ValueError:
            return
        callback(svc, inst, sample.kind == zenoh.SampleKind.PUT)

    return session.liveliness().declare_subscriber(ALIVE.wildcard(service), on_sample, history=history)


def main(argv: list[str] | None = None) -> int:
    """Health check: exit 0 when ``service`` has a live token, 1 when not, 2 when the bus is unreachable."""
    from services.runtime.bus import BusError, zenoh_config
    from services.runtime.settings import DEFAULT_ROUTER_ENDPOINT

    parser = argparse.ArgumentParser(
        prog="python -m services.runtime.liveliness",
        description="Exit 0 if a service has a live token on the zenoh bus (container health check).",
    )
    parser.add_argument("service", help="service name, e.g. mpc")
    parser.add_argument("--instance", default=None, help="require this instance id (default: any)")
    parser.add_argument(
        "--connect",
        action="append",
        default=None,
        help=f"router endpoint (default {DEFAULT_ROUTER_ENDPOINT})",
    )
    parser.add_argument(
        "--timeout", type=float, default=2.0, help="seconds to wait for an answer (default 2)"
    )
    parser.add_argument(
        "--tls-dir",
        default=None,
        help="the secured bus: the dgp certs folder (connect with the certificate of --role)",
    )
    parser.add_argument("--role", default=None, help="certificate role with --tls-dir (default: the service)")
    args = parser.parse_args(argv)
    try:
        session = zenoh.open(
            zenoh_config(
                mode="client",
                connect=args.connect or [DEFAULT_ROUTER_ENDPOINT],
                connect_timeout_s=args.timeout,
                tls_dir=args.tls_dir,
                tls_role=args.role or args.service,
            )
        )
    except (zenoh.ZError, BusError) as exc:
        print(f"unhealthy: cannot reach the zenoh router: {exc}", file=sys.stderr)
        return 2
    try:
        live = alive_instances(session, args.service, timeout_s=args.timeout)
    finally:
        session.close()
    live = [inst for _, inst in live if args.instance is None or inst == args.instance]
    if live:
        print(f"healthy: {args.service} instances {', '.join(live)}")
        return 0
    print(f"unhealthy: no live {args.service} instance", file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main())
