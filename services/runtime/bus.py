"""Zenoh session factory.

* ``router`` mode listens on ``settings.zenoh_listen`` (default ``tcp/127.0.0.1:7447``) and
  connects to ``zenoh_connect`` if given (router-to-router);
* ``client`` mode connects to the explicit ``zenoh_connect`` endpoints (a router) and retries
  for ``connect_timeout_s`` before failing;
* multicast scouting is always off: nothing is discovered that was not configured.

Always close sessions (``with open_session(...) as s:`` or ``s.close()``): a process that exits
with an open zenoh session holding Python callbacks can hang in interpreter shutdown.

>>> config = zenoh_config(mode="client", connect=["tcp/127.0.0.1:7447"])
>>> json.loads(config.get_json("connect/endpoints"))
['tcp/127.0.0.1:7447']
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Sequence
from pathlib import Path

import zenoh

from services.runtime.settings import DEFAULT_ROUTER_ENDPOINT, ServiceSettings

__all__ = ["zenoh_config", "config_from_settings", "open_session", "open_router", "BusError"]

log = logging.getLogger(__name__)


class BusError(RuntimeError):
    """The zenoh session could not be configured or opened."""


def zenoh_config(
    *,
    mode: str = "client",
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    connect_timeout_s: float = 10.0,
    timestamping: bool = False,
    lease_ms: int | None = None,
    tls_dir: str | os.PathLike[str] | None = None,
    tls_role: str = "",
) -> zenoh.Config:
    """A zenoh ``Config`` with explicit endpoints and multicast scouting off.

    Args:
        mode: ``"client"``, ``"peer"`` or ``"router"``.
        connect: endpoints to connect to (required in client mode).
        listen: endpoints to listen on (router mode default: ``tcp/127.0.0.1:7447``).
        connect_timeout_s: how long to retry the connect endpoints before ``open`` fails [s];
            negative retries forever.
        timestamping: stamp every publication with a zenoh HLC timestamp (not needed by the
            pipeline, which carries its own timings).
        lease_ms: the session's lease [ms] (``None``: zenoh's 10 s): the other end of a link drops
            it after this long without a message; keep-alives go 4 times per lease.
        tls_dir: the secured bus (:mod:`services.runtime.security`): the folder of ``dgp certs``.
            A client connects with the certificate of ``tls_role``; a router listens with its
            own, checks every client's (mTLS) and enforces the access-control list. Every
            endpoint must then be ``tls/...``.
        tls_role: the client's role (its certificate's common name), required with ``tls_dir``.
    """
    if mode not in ("client", "peer", "router"):
        raise BusError(f"zenoh mode must be client, peer or router, got {mode!r}")
    if mode == "client" and not connect:
        raise BusError("client mode needs at least one connect endpoint (e.g. tcp/127.0.0.1:7447)")
    if mode == "router" and not listen:
        listen = [DEFAULT_ROUTER_ENDPOINT]
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen or mode != "router":
        config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    timeout_ms = -1 if connect_timeout_s < 0 else int(connect_timeout_s * 1000)
    config.insert_json5("connect/timeout_ms", json.dumps(timeout_ms))
    # A client without its router is useless: fail open() after the timeout. Routers and peers
    # keep retrying their connect endpoints in the background.
    config.insert_json5("connect/exit_on_failure", json.dumps(mode == "client"))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("timestamping/enabled", json.dumps(bool(timestamping)))
    if tls_dir is not None:
        _secure(config, mode, list(connect) + list(listen), Path(tls_dir), tls_role)
    if lease_ms is not None:
        if lease_ms < 1:
            raise BusError(f"lease_ms must be >= 1, got {lease_ms}")
        config.insert_json5("transport/link/tx/lease", json.dumps(int(lease_ms)))
        config.insert_json5("transport/link/tx/keep_alive", "4")
    return config


def _secure(config: zenoh.Config, mode: str, endpoints: list[str], folder: Path, role: str) -> None:
    """Add mTLS (and, for a router, the access-control list) to ``config``."""
    from services.runtime import security

    plain = [e for e in endpoints if not e.startswith("tls/")]
    if plain:
        raise BusError(f"the secured bus needs tls/ endpoints, got {plain} (e.g. tls/localhost:7447)")
    roles = ["router"] if mode == "router" else [role]
    if mode != "router" and role not in security.ROLES:
        raise BusError(f"tls role must be one of {', '.join(security.ROLES)}, got {role!r}")
    missing = security.missing_certs(folder, roles)
    if missing:
        raise BusError(f"{folder} lacks {', '.join(missing)}: make them with `dgp certs --out {folder}`")
    if mode == "router":
        config.insert_json5("transport/link/tls", json.dumps(security.tls_router_config(folder)))
        config.insert_json5("access_control", json.dumps(security.acl_config()))
    else:
        config.insert_json5("transport/link/tls", json.dumps(security.tls_client_config(folder, role)))


def config_from_settings(settings: ServiceSettings, *, connect_timeout_s: float = 10.0) -> zenoh.Config:
    """The zenoh ``Config`` described by a service's settings."""
    return zenoh_config(
        mode=settings.zenoh_mode,
        connect=settings.zenoh_connect,
        listen=settings.zenoh_listen,
        connect_timeout_s=connect_timeout_s,
        lease_ms=getattr(settings, "zenoh_lease_ms", None),
        tls_dir=getattr(settings, "tls_dir", None),
        tls_role=getattr(settings, "tls_role", ""),
    )


def open_session(settings: ServiceSettings, *, connect_timeout_s: float = 10.0) -> zenoh.Session:
    """Open the zenoh session described by ``settings``; raises :class:`BusError` on failure."""
    config = config_from_settings(settings, connect_timeout_s=connect_timeout_s)
    try:
        session = zenoh.open(config)
    except zenoh.ZError as exc:
        where = settings.zenoh_listen if settings.zenoh_mode == "router" else settings.zenoh_connect
        raise BusError(f"cannot open zenoh {settings.zenoh_mode} session on {where}: {exc}") from exc
    log.debug("zenoh %s session %s open", settings.zenoh_mode, session.zid())
    return session


def open_router(
    listen: Sequence[str] = (DEFAULT_ROUTER_ENDPOINT,),
    connect: Sequence[str] = (),
    *,
    tls_dir: str | os.PathLike[str] | None = None,
) -> zenoh.Session:
    """Open a zenoh session in router mode listening on ``listen`` (secured with ``tls_dir``)."""
    config = zenoh_config(
        mode="router", listen=listen, connect=connect, connect_timeout_s=-1, tls_dir=tls_dir
    )
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        raise BusError(f"cannot start zenoh router on {list(listen)}: {exc}") from exc
