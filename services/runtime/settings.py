"""Service settings from the environment (pydantic-settings).

Every service reads the same :class:`ServiceSettings` fields under its own environment
prefix ``DGP_<SERVICE>_`` (upper case, ``-`` becomes ``_``), e.g. for ``mpc``::

    DGP_MPC_ZENOH_MODE=client                 # client | peer | router
    DGP_MPC_ZENOH_CONNECT=tcp/router:7447     # comma-separated zenoh endpoints to connect to
    DGP_MPC_ZENOH_LISTEN=                     # comma-separated endpoints to listen on
    DGP_MPC_VEHICLE=*                         # vehicle id (or "*" for all) to serve
    DGP_MPC_INSTANCE_ID=mpc-1                 # liveliness instance name (default <host>-<pid>)
    DGP_MPC_METRICS_PORT=9102                 # Prometheus exporter port, 0 = off
    DGP_MPC_METRICS_HOST=127.0.0.1            # exporter bind address (0.0.0.0 in containers)
    DGP_MPC_LOG_LEVEL=INFO
    DGP_MPC_ZENOH_LEASE_MS=750                # a frozen process drops off the bus after this
    DGP_MPC_WATCHDOG_STALL_S=3                # one compute this long withdraws the liveliness token
    DGP_MPC_WATCHDOG_EXIT_S=30                # ... and this long ends the process (to be restarted)

>>> s = load_settings("goal-flow", zenoh_connect="tcp/10.0.0.2:7447,tcp/10.0.0.3:7447")
>>> s.zenoh_connect
['tcp/10.0.0.2:7447', 'tcp/10.0.0.3:7447']
"""

from __future__ import annotations

import os
import re
import socket
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from services.runtime.topics import validate_id

__all__ = [
    "DEFAULT_ROUTER_ENDPOINT",
    "ServiceSettings",
    "env_prefix",
    "load_settings",
    "default_instance_id",
]

DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"
"""Where services look for the zenoh router unless told otherwise (localhost only)."""

_ENDPOINT_RE = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/\S+$")

S = TypeVar("S", bound="ServiceSettings")


def env_prefix(service: str) -> str:
    """The environment prefix of a service: ``"goal-flow"`` -> ``"DGP_GOAL_FLOW_"``."""
    return "DGP_" + re.sub(r"[^A-Za-z0-9]", "_", service).upper() + "_"


def default_instance_id() -> str:
    """``<hostname>-<pid>``, sanitised to a valid key-expression chunk."""
    raw = f"{socket.gethostname()}-{os.getpid()}"
    return re.sub(r"[^A-Za-z0-9_.\-]", "-", raw).lstrip("-_.") or f"pid-{os.getpid()}"


def _split_endpoints(value: Any) -> Any:
    if isinstance(value, str):
        return [part.strip() for part in value.split(",") if part.strip()]
    return value


class ServiceSettings(BaseSettings):
    """Settings every service shares. Subclass to add service-specific fields.

    Attributes:
        zenoh_mode: zenoh session mode; services are ``"client"`` of a router.
        zenoh_connect: endpoints to connect to, e.g. ``["tcp/127.0.0.1:7447"]``.
        zenoh_listen: endpoints to listen on (used in router/peer mode).
        vehicle: vehicle id to serve, or ``"*"`` for every vehicle.
        instance_id: name of this instance in its liveliness token.
        replica_group: empty: serve every vehicle; else share the vehicles with the other live
            instances of this service in the same group (:mod:`services.runtime.partition`).
        metrics_port: TCP port of the Prometheus exporter; 0 disables it.
        metrics_host: address the exporter binds to (localhost unless told otherwise).
        log_level: Python logging level name.
        max_query_wait_s: a query (``RPC(name)``) that waited longer than this [s] for the worker
            is refused with ``CODE_OVERLOADED`` instead of computed (its client has given up; the
            gateway's query timeouts are 2 s by default: keep this at least as long as them).
        max_pending_vehicles: most vehicles with a waiting stream sample at once.
        queries_in_slack: compute queries (HTTP predictions through the gateway, other clients'
            RPCs) only in the vehicles' slack, when each one ends before any active vehicle's next
            sample is due (:class:`services.runtime.loop.ServiceLoop`); off: a waiting query goes
            after at most 4 stream samples, which delays the vehicles by the query's compute time.
        zenoh_lease_ms: the session's lease [ms]: the router drops a session it has not heard
            from for this long (a stopped, frozen or cut-off process), and its liveliness
            token with it. Keep-alives go 4 times per lease.
        watchdog_stall_s: a worker busy with one item for longer than this [s] withdraws the
            service's liveliness token until the item is done (:mod:`services.runtime.watchdog`);
            0 turns the watchdog off.
        watchdog_exit_s: busy longer than this [s], the service ends its process (status
            :data:`services.runtime.watchdog.WATCHDOG_EXIT_STATUS`) so that its supervisor
            restarts it; 0 never.
        tls_dir: the secured bus: the ``dgp certs`` folder (:mod:`services.runtime.security`);
            endpoints must then be ``tls/...``. Unset: plain TCP, no access control.
        tls_role: the certificate to connect with; empty: the service's name.
    """

    model_config = SettingsConfigDict(env_prefix="DGP_SERVICE_", extra="ignore", validate_default=True)

    zenoh_mode: Literal["client", "peer", "router"] = "client"
    zenoh_connect: Annotated[list[str], NoDecode] = Field(default_factory=lambda: [DEFAULT_ROUTER_ENDPOINT])
    zenoh_listen: Annotated[list[str], NoDecode] = Field(default_factory=list)
    vehicle: str = "*"
    instance_id: str = Field(default_factory=default_instance_id)
    replica_group: str = ""
    metrics_port: int = Field(default=0, ge=0, le=65535)
    metrics_host: str = "127.0.0.1"
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL"] = "INFO"
    max_query_wait_s: float = Field(default=2.0, gt=0.0, le=600.0)
    max_pending_vehicles: int = Field(default=256, ge=1, le=100_000)
    queries_in_slack: bool = True
    zenoh_lease_ms: int = Field(default=750, ge=200, le=600_000)
    watchdog_stall_s: float = Field(default=3.0, ge=0.0, le=3600.0)
    watchdog_exit_s: float = Field(default=30.0, ge=0.0, le=86_400.0)
    tls_dir: Path | None = None
    tls_role: str = ""

    @field_validator("zenoh_connect", "zenoh_listen", mode="before")
    @classmethod
    def _parse_endpoints(cls, value: Any) -> Any:
        return _split_endpoints(value)

    @field_validator("zenoh_connect", "zenoh_listen")
    @classmethod
    def _check_endpoints(cls, value: list[str]) -> list[str]:
        for endpoint in value:
            if not _ENDPOINT_RE.match(endpoint):
                raise ValueError(f"not a zenoh endpoint: {endpoint!r} (expected e.g. tcp/127.0.0.1:7447)")
        return value

    @field_validator("vehicle")
    @classmethod
    def _check_vehicle(cls, value: str) -> str:
        return value if value == "*" else validate_id(value, "vehicle")

    @field_validator("instance_id")
    @classmethod
    def _check_instance(cls, value: str) -> str:
        return validate_id(value, "instance_id")

    @field_validator("replica_group")
    @classmethod
    def _check_group(cls, value: str) -> str:
        return value if value == "" else validate_id(value, "replica_group")

    @model_validator(mode="after")
    def _check_watchdog(self) -> ServiceSettings:
        if self.watchdog_exit_s and self.watchdog_stall_s and self.watchdog_exit_s < self.watchdog_stall_s:
            raise ValueError(
                f"watchdog_exit_s ({self.watchdog_exit_s}) must be 0 or at least watchdog_stall_s "
                f"({self.watchdog_stall_s})"
            )
        return self

    @field_validator("log_level", mode="before")
    @classmethod
    def _upper_level(cls, value: Any) -> Any:
        return value.upper() if isinstance(value, str) else value


def load_settings(service: str, cls: type[S] = ServiceSettings, **overrides: Any) -> S:
    """Settings of ``service`` from ``DGP_<SERVICE>_*`` environment variables.

    Keyword ``overrides`` (e.g. from command-line flags) win over the environment; pass only the
    ones that were actually given.
    """
    settings = cls(_env_prefix=env_prefix(service), **overrides)
    if not settings.tls_role:
        settings.tls_role = service
    return settings
