"""Gateway settings: :class:`~services.runtime.settings.ServiceSettings` plus the HTTP face's own,
read from ``DGP_GATEWAY_*`` environment variables (flags of ``dgp serve gateway`` win)::

    DGP_GATEWAY_HOST=127.0.0.1            # bind address (0.0.0.0 only in containers)
    DGP_GATEWAY_PORT=8080
    DGP_GATEWAY_AUTH=api-key              # api-key (default) | none
    DGP_GATEWAY_API_KEY=                  # the key; empty: the one in DGP_GATEWAY_API_KEY_FILE
    DGP_GATEWAY_API_KEY_FILE=             # default ~/.config/dgp/gateway-api-key (made if missing)
    DGP_GATEWAY_METRICS_PUBLIC=false      # true: /metrics without the key
    DGP_GATEWAY_DOCS=false                # true: serve the OpenAPI UI at /docs
    DGP_GATEWAY_MAX_BODY_BYTES=2000000    # larger request bodies get 413
    DGP_GATEWAY_MAX_NUM_GOALS=256         # larger num_goals gets 422
    DGP_GATEWAY_PERCEPTION_TIMEOUT_S=2.0  # per zenoh query; no answer in time gets 504
    DGP_GATEWAY_GOAL_FLOW_TIMEOUT_S=2.0
    DGP_GATEWAY_MPC_TIMEOUT_S=2.0

>>> s = load_settings("gateway", GatewaySettings, api_key="")
>>> (s.host, s.port, s.auth, s.api_key, s.docs, s.metrics_public)
('127.0.0.1', 8080, 'api-key', None, False, False)
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import NoDecode, SettingsConfigDict

from services.runtime import codec
from services.runtime.api_key_file import default_api_key_path
from services.runtime.settings import ServiceSettings, env_prefix, load_settings

__all__ = ["SERVICE", "REQUIRED_SERVICES", "GatewaySettings", "load_settings"]

SERVICE = "gateway"
"""Service name (``DGP_GATEWAY_`` prefix, liveliness token ``dgp/v1/alive/gateway/<instance>``)."""

REQUIRED_SERVICES = ("perception", "goal-flow", "mpc")
"""Services the gateway queries; ``/v2/health/ready`` is true only while each has a live instance."""


class GatewaySettings(ServiceSettings):
    """Settings of ``dgp serve gateway``.

    Attributes:
        host: address uvicorn binds to; localhost unless told otherwise.
        port: TCP port of the HTTP server.
        auth: ``"api-key"`` (default): ``/v1/*`` (and ``/metrics``) require the key in
            ``X-API-Key`` or ``Authorization: Bearer``; ``"none"``: no key
            (:mod:`services.gateway.auth`).
        api_key: the key; unset: the one in ``api_key_file``, generated there when missing.
        api_key_file: where the key is kept when ``api_key`` is unset.
        metrics_public: serve ``/metrics`` without the key (a scraper on a trusted network).
        max_body_bytes: largest accepted request body [bytes] (413 beyond).
        max_num_goals: largest ``num_goals`` a request may ask for (422 beyond).
        default_num_goals: ``num_goals`` when a request does not say.
        max_waypoints: largest number of route waypoints in a request.
        max_image_pixels: largest decoded image (width x height) [px], at most the bus's
            ``codec.MAX_IMAGE_PIXELS``.
        perception_timeout_s, goal_flow_timeout_s, mpc_timeout_s: how long one zenoh query to
            that service may take [s] before the request fails with 504.
        ready_timeout_s: how long the readiness check waits for liveliness answers [s].
        max_concurrency: connections/requests uvicorn serves at once (503 beyond).
        max_inflight_predictions: predict-goals requests computed at once; another one gets 503
            ``overloaded`` with ``Retry-After: 1`` at once, before its body is parsed (every
            prediction queries the services that drive the vehicles, so HTTP load is bounded
            here rather than in the services' queues).
        docs: serve the OpenAPI UI at ``/docs`` (off by default; ``/openapi.json``, the
            contract clients are generated from, is always served).
        allowed_hosts: host names a request's ``Host`` header may carry (without the port;
            comma-separated in the environment; ``*`` allows any). The default serves the
            loopback names only, which a web page on another name cannot send (DNS rebinding);
            add the names clients use when the gateway serves a network.
    """

    model_config = SettingsConfigDict(
        env_prefix=env_prefix("gateway")
    )  # GatewaySettings() reads DGP_GATEWAY_*

    host: str = "127.0.0.1"
    port: int = Field(default=8080, ge=0, le=65535)
    auth: Literal["api-key", "none"] = "api-key"
    api_key: SecretStr | None = None
    api_key_file: Path = Field(default_factory=default_api_key_path)
    metrics_public: bool = False
    max_body_bytes: int = Field(default=2_000_000, ge=1024)
    max_num_goals: int = Field(default=256, ge=1, le=1024)
    default_num_goals: int = Field(default=16, ge=1, le=1024)
    max_waypoints: int = Field(default=1000, ge=2, le=10_000)
    max_image_pixels: int = Field(default=codec.MAX_IMAGE_PIXELS, ge=1, le=codec.MAX_IMAGE_PIXELS)
    perception_timeout_s: float = Field(default=2.0, gt=0.0, le=60.0)
    goal_flow_timeout_s: float = Field(default=2.0, gt=0.0, le=60.0)
    mpc_timeout_s: float = Field(default=2.0, gt=0.0, le=60.0)
    ready_timeout_s: float = Field(default=1.0, gt=0.0, le=30.0)
    max_concurrency: int = Field(default=128, ge=1)
    max_inflight_predictions: int = Field(default=8, ge=1, le=1024)
    docs: bool = False
    allowed_hosts: Annotated[list[str], NoDecode] = Field(
        default_factory=lambda: ["127.0.0.1", "localhost", "[::1]"]
    )

    @field_validator("allowed_hosts", mode="before")
    @classmethod
    def _split_hosts(cls, value: Any) -> Any:
        if isinstance(value, str):
            value = [part.strip() for part in value.split(",") if part.strip()]
        if isinstance(value, list) and not value:
            raise ValueError("allowed_hosts must name at least one host (or '*')")
        return value

    @field_validator("api_key", mode="before")
    @classmethod
    def _empty_key_is_none(cls, value: Any) -> Any:
        if isinstance(value, str) and not value.strip():
            return None
        return value

    @model_validator(mode="after")
    def _default_within_limit(self) -> GatewaySettings:
        if self.default_num_goals > self.max_num_goals:
            raise ValueError(
                f"default_num_goals {self.default_num_goals} exceeds max_num_goals {self.max_num_goals}"
            )
        return self

    def timeout_of(self, service: str) -> float:
        """The query timeout [s] of ``service`` (``"perception"``, ``"goal-flow"`` or ``"mpc"``)."""
        return {
            "perception": self.perception_timeout_s,
            "goal-flow": self.goal_flow_timeout_s,
            "mpc": self.mpc_timeout_s,
        }[service]
