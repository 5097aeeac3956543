"""``dgp serve router``: a zenoh router in this Python process.

Listens on ``tcp/127.0.0.1:7447`` unless told otherwise (``--listen`` or ``DGP_ROUTER_ZENOH_LISTEN``,
comma-separated) and routes between every client session until SIGINT/SIGTERM. In containers the
official ``eclipse/zenoh`` image plays this role instead.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading

from services.runtime.settings import DEFAULT_ROUTER_ENDPOINT, env_prefix, load_settings

__all__ = ["main"]

log = logging.getLogger("dgp.router")


def main(argv: list[str] | None = None) -> int:
    """Run the router until SIGINT/SIGTERM; returns the exit status (1 if it cannot listen)."""
    prefix = env_prefix("router")
    parser = argparse.ArgumentParser(
        prog="dgp serve router",
        description=__doc__.split("\n\n")[0].replace("``", ""),
        epilog=(
            f"Environment: {prefix}ZENOH_LISTEN (comma-separated endpoints, default "
            f"{DEFAULT_ROUTER_ENDPOINT}), {prefix}ZENOH_CONNECT (other routers to peer with, default "
            f"none), {prefix}LOG_LEVEL."
        ),
    )
    parser.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help=f"endpoint to listen on, repeatable (default {DEFAULT_ROUTER_ENDPOINT})",
    )
    parser.add_argument(
        "--connect", action="append", metavar="ENDPOINT", help="another router to connect to, repeatable"
    )
    parser.add_argument(
        "--tls-dir",
        default=os.environ.get(f"{prefix}TLS_DIR") or None,
        metavar="DIR",
        help="the secured bus: listen with mTLS and enforce the access-control list, with the "
        f"certificates `dgp certs` made in DIR (endpoints tls/...; env {prefix}TLS_DIR)",
    )
    args = parser.parse_args(argv)

    overrides: dict[str, object] = {"zenoh_mode": "router"}
    if args.listen:
        overrides["zenoh_listen"] = args.listen
    if args.connect is not None:
        overrides["zenoh_connect"] = args.connect
    settings = load_settings("router", **overrides)
    listen = settings.zenoh_listen or [DEFAULT_ROUTER_ENDPOINT]
    # A router's connect list defaults to nothing (the ServiceSettings default is a client's router).
    connect = (
        settings.zenoh_connect if (args.connect is not None or f"{prefix}ZENOH_CONNECT" in os.environ) else []
    )
    logging.basicConfig(level=settings.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")

    from services.runtime.bus import BusError, open_router

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        session = open_router(listen, connect, tls_dir=args.tls_dir)
    except BusError as exc:
        log.error("%s", exc)
        return 1
    try:
        secured = f" (mTLS + access control, certificates in {args.tls_dir})" if args.tls_dir else ""
        log.info("zenoh router %s listening on %s%s", session.zid(), ", ".join(listen), secured)
        print(f"dgp router listening on {', '.join(listen)}{secured}", flush=True)
        while not stop.wait(0.5):
            pass
        log.info("router stopping")
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
