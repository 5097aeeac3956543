"""``dgp serve gateway``: the HTTP face of the stack (FastAPI app served by uvicorn).

Opens a zenoh client session to the router (``DGP_GATEWAY_ZENOH_CONNECT``; exit status 1 if it
cannot), then serves :func:`services.gateway.app.create_app` on ``DGP_GATEWAY_HOST:PORT``
(``127.0.0.1:8080`` unless told otherwise) until SIGINT/SIGTERM, with the liveliness token
``dgp/v1/alive/gateway/<instance>`` declared while it serves. Metrics are served on the HTTP port
(``/metrics``); the shared ``METRICS_PORT`` setting is not used by the gateway.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from typing import TYPE_CHECKING, Any

from services.gateway.settings import SERVICE, GatewaySettings
from services.runtime.cli import configure_logging, service_parser, settings_from_args

if TYPE_CHECKING:
    import uvicorn

__all__ = ["main"]

log = logging.getLogger("dgp.gateway")


def main(argv: list[str] | None = None) -> int:
    """Run the gateway until SIGINT/SIGTERM; returns the exit status (0 after a clean stop, 1 when
    the router cannot be reached, 2 on bad settings, 3 when uvicorn cannot bind)."""
    settings = settings_from_args(SERVICE, GatewaySettings, _parser().parse_args(argv))
    if settings is None:
        return 2
    configure_logging(settings)

    import uvicorn

    from services.gateway.app import create_app
    from services.runtime.bus import BusError, open_session

    try:
        session = open_session(settings)
    except BusError as exc:
        log.error("gateway: %s", exc)
        return 1
    try:
        _log_start(settings)
        try:
            app = create_app(settings, session=session)
        except OSError as exc:  # the API key file
            log.error("gateway: %s", exc)
            return 2
        return _serve(uvicorn.Server(_uvicorn_config(app, settings)))
    finally:
        session.close()


def _parser() -> argparse.ArgumentParser:
    """The ``dgp serve gateway`` argument parser (the shared service options, the gateway's settings)."""
    parser = service_parser(
        SERVICE,
        "The HTTP gateway. POST /v1/predict-goals (JSON or multipart: camera image, route,\n"
        "speed) asks perception, goal-flow and (with plan=true) mpc over zenoh queries and returns\n"
        "goals, plan, model versions and timings. GET /v2/health/live, /v2/health/ready,\n"
        "/metrics (with the API key), /openapi.json, /docs (when DOCS=true). Binds to 127.0.0.1\n"
        "unless told otherwise. The API key is on by default: without API_KEY the gateway\n"
        "uses (or makes) the key in API_KEY_FILE, which dgp predict-goals reads too.",
        extra_env=(
            ("HOST", "bind address (default 127.0.0.1; 0.0.0.0 in containers)"),
            ("PORT", "HTTP port (default 8080)"),
            ("AUTH", "api-key (default): /v1/* and /metrics need the key; none: no key"),
            ("API_KEY", "the key clients send in X-API-Key / Authorization: Bearer"),
            (
                "API_KEY_FILE",
                "where the key is kept when API_KEY is unset; made if missing "
                "(default ~/.config/dgp/gateway-api-key)",
            ),
            ("METRICS_PUBLIC", "true: /metrics without the key (default false)"),
            ("DOCS", "true: serve the OpenAPI UI at /docs (default false)"),
            ("MAX_BODY_BYTES", "largest request body (default 2000000)"),
            ("MAX_NUM_GOALS", "largest num_goals (default 256)"),
            ("DEFAULT_NUM_GOALS", "num_goals when a request does not say (default 16)"),
            ("PERCEPTION_TIMEOUT_S", "perception query timeout [s] (default 2)"),
            ("GOAL_FLOW_TIMEOUT_S", "goal-flow query timeout [s] (default 2)"),
            ("MPC_TIMEOUT_S", "mpc query timeout [s] (default 2)"),
            ("MAX_CONCURRENCY", "requests served at once, 503 beyond (default 128)"),
        ),
    )
    parser.add_argument("--host", help="bind address (default 127.0.0.1)")
    parser.add_argument("--port", type=int, help="HTTP port (default 8080)")
    parser.add_argument("--max-body-bytes", dest="max_body_bytes", type=int, help="largest request body")
    parser.add_argument("--max-num-goals", dest="max_num_goals", type=int, help="largest num_goals")
    return parser


def _log_start(settings: GatewaySettings) -> None:
    """Log where the gateway serves, what it connects to and its limits."""
    log.info(
        "gateway starting on http://%s:%d: connect %s, instance %r, API key %s, max body %d bytes, "
        "max num_goals %d",
        settings.host,
        settings.port,
        ",".join(settings.zenoh_connect),
        settings.instance_id,
        "required" if settings.auth == "api-key" else "OFF (auth=none)",
        settings.max_body_bytes,
        settings.max_num_goals,
    )


def _uvicorn_config(app: Any, settings: GatewaySettings) -> uvicorn.Config:
    """The uvicorn configuration of ``app`` on the settings' host and port (graceful shutdown within 5 s)."""
    import uvicorn

    return uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level.lower(),
        access_log=False,
        limit_concurrency=settings.max_concurrency,
        timeout_graceful_shutdown=5,
        server_header=False,
    )


def _serve(server: uvicorn.Server) -> int:
    """Run ``server`` until SIGINT/SIGTERM; 0 after a clean stop, uvicorn's exit code (or 1) when it cannot
    bind, 1 when it never started."""
    # uvicorn takes SIGINT/SIGTERM while it serves, stops gracefully, restores the handlers it
    # found and raises the signal again: with these no-op handlers that ends in exit status 0.
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: None)
    try:
        server.run()
    except SystemExit as exc:  # uvicorn exits when it cannot bind
        return int(exc.code) if isinstance(exc.code, int) else 1
    return 0 if server.started else 1


if __name__ == "__main__":
    sys.exit(main())
