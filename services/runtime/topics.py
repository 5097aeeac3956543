"""The one registry of every zenoh key expression in the system (like openpilot's ``services.py``).

Per-vehicle streams (``dgp/v1/<vehicle>/<stream>``):

============  ======================  =======  ==========  ===========
topic         message                 rate_hz  congestion  latest-only
============  ======================  =======  ==========  ===========
OBS           Observation             20       DROP        yes
EMBEDDING     SceneEmbedding          20       DROP        yes
GOALS         GoalSet                 20       DROP        yes
PLAN          Plan                    20       DROP        yes
CONTROL       Control                 20       DROP        yes
ERROR(svc)    Error                   -        BLOCK       no
============  ======================  =======  ==========  ===========

Service-level keys: ``RPC(service)`` -> ``dgp/v1/rpc/<service>`` (request/reply queryable) and
``ALIVE(service, instance)`` -> ``dgp/v1/alive/<service>/<instance>`` (liveliness token).
No other module spells a key expression by hand.

>>> CONTROL.key("ego-1")
'dgp/v1/ego-1/control'
>>> CONTROL.wildcard()
'dgp/v1/*/control'
>>> CONTROL.vehicle_of("dgp/v1/ego-1/control")
'ego-1'
>>> ERROR("mpc").key("ego-1")
'dgp/v1/ego-1/error/mpc'
>>> RPC("mpc").key
'dgp/v1/rpc/mpc'
>>> ALIVE("mpc", "host-12")
'dgp/v1/alive/mpc/host-12'
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import zenoh
from google.protobuf.message import Message

from protos.dgp.v1 import (
    control_pb2,
    embedding_pb2,
    error_pb2,
    goals_pb2,
    observation_pb2,
    plan_pb2,
)
from services.runtime.service_names import SERVICES  # their ERROR/RPC/ALIVE keys use these

__all__ = [
    "PREFIX",
    "SERVICES",
    "Topic",
    "RpcEndpoint",
    "OBS",
    "EMBEDDING",
    "GOALS",
    "PLAN",
    "CONTROL",
    "ERROR",
    "RPC",
    "ALIVE",
    "STREAMS",
    "validate_id",
]

PREFIX = "dgp/v1"
"""Root of every key expression: project and schema major version."""


_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")


def validate_id(value: str, what: str = "id") -> str:
    """Check that ``value`` is usable as one key-expression chunk (``[A-Za-z0-9_.-]``, no wildcards).

    Returns ``value``; raises ``ValueError`` otherwise.
    """
    if not isinstance(value, str) or not _ID_RE.match(value):
        raise ValueError(
            f"{what} must be a non-empty string of [A-Za-z0-9_.-] not starting with [_.-], got {value!r}"
        )
    return value


@dataclass(frozen=True, eq=False)
class Topic:
    """One per-vehicle stream.

    Attributes:
        name: short name, e.g. ``"control"``.
        template: key template with a ``{vehicle}`` placeholder, e.g. ``"dgp/v1/{vehicle}/control"``.
        message: protobuf class carried on the key.
        rate_hz: expected publication rate per vehicle [Hz]; ``None`` for event streams.
        congestion_control: zenoh congestion control; ``DROP`` for latest-only streams.
        priority: zenoh priority of the samples.
        latest_only: whether a consumer may drop all but the newest unprocessed sample.
        express: send without batching (lower latency for small, frequent messages).

    Topics compare and hash by ``template`` (so ``ERROR("mpc") == ERROR("mpc")``) and can key dicts.
    """

    name: str
    template: str
    message: type[Message]
    rate_hz: float | None
    congestion_control: zenoh.CongestionControl
    priority: zenoh.Priority
    latest_only: bool
    express: bool = True

    def __post_init__(self) -> None:
        if self.template.count("{vehicle}") != 1 or not self.template.startswith(PREFIX + "/"):
            raise ValueError(f"bad topic template {self.template!r}")

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Topic) and other.template == self.template

    def __hash__(self) -> int:
        return hash(self.template)

    def key(self, vehicle: str) -> str:
        """The key expression of this stream for one vehicle."""
        return self.template.format(vehicle=validate_id(vehicle, "vehicle id"))

    def wildcard(self, vehicle: str = "*") -> str:
        """Subscription key for ``vehicle`` (default ``"*"``: every vehicle)."""
        if vehicle == "*":
            return self.template.format(vehicle="*")
        return self.key(vehicle)

    def vehicle_of(self, key_expr: str | zenoh.KeyExpr) -> str:
        """The vehicle id in a concrete key of this stream; ``ValueError`` if the key is not one."""
        key = str(key_expr)
        head, tail = self.template.split("{vehicle}")
        if key.startswith(head) and key.endswith(tail):
            vehicle = key[len(head) : len(key) - len(tail)]
            if _ID_RE.match(vehicle):
                return vehicle
        raise ValueError(f"{key!r} is not a {self.name!r} key ({self.template})")

    def matches(self, key_expr: str | zenoh.KeyExpr) -> bool:
        """Whether ``key_expr`` is a concrete key of this stream."""
        try:
            self.vehicle_of(key_expr)
        except ValueError:
            return False
        return True

    def publisher_options(self) -> dict[str, object]:
        """Keyword arguments for ``zenoh.Session.declare_publisher`` / ``put`` with this QoS."""
        return {
            "congestion_control": self.congestion_control,
            "priority": self.priority,
            "express": self.express,
        }


def _stream(name: str, message: type[Message], priority: zenoh.Priority) -> Topic:
    return Topic(
        name=name,
        template=f"{PREFIX}/{{vehicle}}/{name}",
        message=message,
        rate_hz=20.0,
        congestion_control=zenoh.CongestionControl.DROP,
        priority=priority,
        latest_only=True,
    )


OBS = _stream("obs", observation_pb2.Observation, zenoh.Priority.INTERACTIVE_HIGH)
"""Observations from the simulator harness (camera, route, ego state)."""
EMBEDDING = _stream("embedding", embedding_pb2.SceneEmbedding, zenoh.Priority.INTERACTIVE_HIGH)
"""Scene embeddings from perception."""
GOALS = _stream("goals", goals_pb2.GoalSet, zenoh.Priority.INTERACTIVE_HIGH)
"""Goal hypotheses from goal-flow."""
PLAN = _stream("plan", plan_pb2.Plan, zenoh.Priority.DATA)
"""Candidate trajectories and the choice, from mpc (for logging and visualisation)."""
CONTROL = _stream("control", control_pb2.Control, zenoh.Priority.REAL_TIME)
"""Vehicle commands from mpc."""

STREAMS: dict[str, Topic] = {t.name: t for t in (OBS, EMBEDDING, GOALS, PLAN, CONTROL)}
"""The fixed per-vehicle streams by name."""


class _ErrorTopics:
    """``ERROR(service)``: the error stream a service reports on, per vehicle."""

    def __call__(self, service: str) -> Topic:
        validate_id(service, "service")
        return Topic(
            name=f"error/{service}",
            template=f"{PREFIX}/{{vehicle}}/error/{service}",
            message=error_pb2.Error,
            rate_hz=None,
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.DATA_LOW,
            latest_only=False,
            express=False,
        )

    def wildcard(self, vehicle: str = "*", service: str = "*") -> str:
        """Subscription key for the errors of ``service`` (default all) about ``vehicle`` (default all)."""
        v = vehicle if vehicle == "*" else validate_id(vehicle, "vehicle id")
        s = service if service == "*" else validate_id(service, "service")
        return f"{PREFIX}/{v}/error/{s}"


@dataclass(frozen=True)
class RpcEndpoint:
    """The request/reply queryable of a service.

    Attributes:
        service: service name.
        key: key expression of the queryable, ``dgp/v1/rpc/<service>``.
        request: protobuf class of the query payload (``None`` if the service has no RPC).
        reply: protobuf class of a successful reply (errors reply an ``Error``).
    """

    service: str
    key: str
    request: type[Message] | None
    reply: type[Message] | None


_RPC_TYPES: dict[str, tuple[type[Message], type[Message]]] = {
    "perception": (observation_pb2.Observation, embedding_pb2.SceneEmbedding),
    "goal-flow": (embedding_pb2.SceneEmbedding, goals_pb2.GoalSet),
    "mpc": (goals_pb2.GoalSet, control_pb2.PlannerOutput),
}


class _RpcEndpoints:
    """``RPC(service)``: the request/reply endpoint of a service."""

    def __call__(self, service: str) -> RpcEndpoint:
        validate_id(service, "service")
        request, reply = _RPC_TYPES.get(service, (None, None))
        return RpcEndpoint(service=service, key=f"{PREFIX}/rpc/{service}", request=request, reply=reply)

    def wildcard(self) -> str:
        """Key matching every service's queryable."""
        return f"{PREFIX}/rpc/*"


class _AliveKeys:
    """``ALIVE(service, instance)``: the liveliness token key of one service instance."""

    def __call__(self, service: str, instance: str) -> str:
        return f"{PREFIX}/alive/{validate_id(service, 'service')}/{validate_id(instance, 'instance')}"

    def wildcard(self, service: str | None = None) -> str:
        """Key matching the tokens of every instance of ``service`` (``None``: of every service)."""
        if service is None:
            return f"{PREFIX}/alive/*/*"
        return f"{PREFIX}/alive/{validate_id(service, 'service')}/*"

    def parse(self, key_expr: str | zenoh.KeyExpr) -> tuple[str, str]:
        """``(service, instance)`` of a token key; ``ValueError`` if it is not one."""
        parts = str(key_expr).split("/")
        head = [*PREFIX.split("/"), "alive"]
        if len(parts) == len(head) + 2 and parts[: len(head)] == head:
            service, instance = parts[-2:]
            if _ID_RE.match(service) and _ID_RE.match(instance):
                return service, instance
        raise ValueError(f"{str(key_expr)!r} is not a liveliness key ({PREFIX}/alive/<service>/<instance>)")


ERROR = _ErrorTopics()
RPC = _RpcEndpoints()
ALIVE = _AliveKeys()
