"""The command line every ``dgp serve <service>`` shares: common flags, the environment help,
settings from flags over environment.

Flags are declared with ``dest`` equal to a settings field, so a service adds its own flags the
same way and :func:`settings_from_args` passes every flag that was given as an override of the
``DGP_<SERVICE>_*`` environment.

>>> parser = service_parser("mpc", "The planner.")
>>> parser.parse_args(["--connect", "tcp/127.0.0.1:7447"]).zenoh_connect
['tcp/127.0.0.1:7447']
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from typing import TypeVar

from services.runtime.settings import ServiceSettings, env_prefix, load_settings

__all__ = ["COMMON_ENV", "service_parser", "settings_from_args", "configure_logging"]

S = TypeVar("S", bound=ServiceSettings)

COMMON_ENV: tuple[tuple[str, str], ...] = (
    ("ZENOH_MODE", "client | peer | router (default client)"),
    ("ZENOH_CONNECT", "comma-separated router endpoints (default tcp/127.0.0.1:7447)"),
    ("ZENOH_LISTEN", "comma-separated endpoints to listen on (default none)"),
    ("VEHICLE", "vehicle id to serve, or * for all (default *)"),
    ("INSTANCE_ID", "liveliness instance name (default <hostname>-<pid>)"),
    ("METRICS_PORT", "Prometheus exporter port, 0 = off (default 0)"),
    ("METRICS_HOST", "exporter bind address (default 127.0.0.1)"),
    ("LOG_LEVEL", "DEBUG | INFO | WARNING | ERROR (default INFO)"),
    ("ZENOH_LEASE_MS", "session lease [ms]: a frozen process drops off the bus after it (default 750)"),
    ("WATCHDOG_STALL_S", "one compute this long withdraws the liveliness token, 0 = off (default 3)"),
    ("WATCHDOG_EXIT_S", "one compute this long ends the process for a restart, 0 = never (default 30)"),
)
"""Environment variables every service reads (after its ``DGP_<SERVICE>_`` prefix)."""


def service_parser(
    service: str, description: str, extra_env: Sequence[tuple[str, str]] = ()
) -> argparse.ArgumentParser:
    """``dgp serve <service>``'s parser with the common flags; ``extra_env`` lists the service's own
    variables ``(NAME, help)`` for the epilog (their flags are added by the caller)."""
    prefix = env_prefix(service)
    rows = [*extra_env, *COMMON_ENV]
    width = max(len(name) for name, _ in rows)
    epilog = "environment (flags win):\n" + "".join(
        f"  {prefix}{name:<{width}}  {text}\n" for name, text in rows
    )
    parser = argparse.ArgumentParser(
        prog=f"dgp serve {service}",
        description=description,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=epilog,
    )
    parser.add_argument(
        "--connect",
        dest="zenoh_connect",
        action="append",
        metavar="ENDPOINT",
        help="router endpoint, repeatable",
    )
    parser.add_argument("--vehicle", help="vehicle id to serve, or * for all")
    parser.add_argument("--instance-id", dest="instance_id", help="liveliness instance name")
    parser.add_argument(
        "--metrics-port", dest="metrics_port", type=int, help="Prometheus exporter port (0 = off)"
    )
    parser.add_argument("--log-level", dest="log_level", help="logging level")
    return parser


def settings_from_args(service: str, cls: type[S], args: argparse.Namespace) -> S | None:
    """Settings of ``service`` from its environment with every given flag as an override;
    ``None`` (after printing why) when they are invalid."""
    overrides = {key: value for key, value in vars(args).items() if value is not None}
    try:
        return load_settings(service, cls, **overrides)
    except ValueError as exc:
        print(f"dgp serve {service}: bad settings: {exc}", file=sys.stderr)
        return None


def configure_logging(settings: ServiceSettings) -> None:
    """Root logging at the service's level, one line per record."""
    logging.basicConfig(level=settings.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
