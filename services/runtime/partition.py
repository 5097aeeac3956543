"""Replicas of one service sharing the vehicles: rendezvous hashing over the live members.

Several instances of a service can run behind one router (``dgp up --replicas perception=2``,
or on several hosts). Every instance subscribes to every vehicle's input; those started with
the same ``DGP_<SERVICE>_REPLICA_GROUP`` each declare a liveliness token
``dgp/v1/replica/<service>/<group>/<instance>`` (after warm-up, beside the ``ALIVE`` token)
and watch the group's tokens. A vehicle belongs to the live member with the highest
``sha256("<vehicle>|<instance>")`` (rendezvous, or highest-random-weight, hashing); an
instance computes only its own vehicles' samples and ignores the others.

Why key partition and not queryable routing: the inputs are 20 Hz publications, latest-only
per vehicle, and the mpc keeps per-vehicle state (the planner's warm start, its creep timer);
partitioning keeps each vehicle on one instance for as long as the membership does not change,
needs no request/reply round trip per step, and every instance decides on its own from the
same token set, without a coordinator. When a member's token vanishes (it stopped, crashed or
lost its link: the router drops the tokens of a closed session), only the vehicles it owned
move, each to the member next in its own ranking; a member that joins takes over only the
vehicles that rank it first. A moved vehicle starts cold on its new instance (the mpc's warm
start), and during the few milliseconds in which two instances disagree about the membership a
sample can be computed twice (both outputs carry its sequence number; the receivers take the
first) or, when a member vanishes, not at all (the harness's deadline turns that step into a
fail-safe brake).

Without a replica group (the default) an instance serves every vehicle, as before.
"""

from __future__ import annotations

import hashlib
import logging
import threading
from collections.abc import Iterable

import zenoh

from services.runtime.topics import PREFIX, validate_id

__all__ = ["REPLICA_PREFIX", "VehiclePartition", "owner", "replica_key", "watch_members"]

log = logging.getLogger(__name__)

REPLICA_PREFIX = f"{PREFIX}/replica"
"""Key prefix of the replica-group membership tokens."""


def replica_key(service: str, group: str, instance: str) -> str:
    """``dgp/v1/replica/<service>/<group>/<instance>``: one member's token key."""
    return (
        f"{REPLICA_PREFIX}/{validate_id(service, 'service')}/{validate_id(group, 'replica group')}/"
        f"{validate_id(instance, 'instance')}"
    )


def _weight(vehicle: str, instance: str) -> bytes:
    return hashlib.sha256(f"{vehicle}|{instance}".encode()).digest()


def owner(vehicle: str, members: Iterable[str]) -> str | None:
    """The member that serves ``vehicle``: the one with the highest ``sha256(vehicle|member)``
    (``None`` without members)."""
    return max(members, key=lambda m: _weight(vehicle, m), default=None)


class VehiclePartition:
    """This instance's share of the vehicles, from the group's live members (thread-safe).

    Args:
        instance: this instance's id; always counted as a member (it serves only while up).
        members: the other members known at the start.
    """

    def __init__(self, instance: str, members: Iterable[str] = ()) -> None:
        self.instance = instance
        self._lock = threading.Lock()
        self._members = {instance, *members}
        self._owned: dict[str, bool] = {}

    @property
    def members(self) -> frozenset[str]:
        """The live members, this instance included."""
        with self._lock:
            return frozenset(self._members)

    def update(self, instance: str, alive: bool) -> None:
        """A member's token appeared (``alive``) or vanished; this instance never leaves."""
        with self._lock:
            before = set(self._members)
            if alive:
                self._members.add(instance)
            elif instance != self.instance:
                self._members.discard(instance)
            if self._members != before:
                self._owned.clear()
                log.info("replica group of %s: members %s", self.instance, ", ".join(sorted(self._members)))

    def owns(self, vehicle: str) -> bool:
        """Whether this instance serves ``vehicle`` now."""
        with self._lock:
            mine = self._owned.get(vehicle)
            if mine is None:
                mine = owner(vehicle, self._members) == self.instance
                if len(self._owned) < 4096:  # a cache, not a registry of every id ever seen
                    self._owned[vehicle] = mine
            return mine


def watch_members(
    session: zenoh.Session, service: str, group: str, partition: VehiclePartition
) -> zenoh.Subscriber:
    """Keep ``partition`` up to date with the group's tokens (those already there first)."""
    head = f"{REPLICA_PREFIX}/{validate_id(service, 'service')}/{validate_id(group, 'replica group')}/"

    def on_sample(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if key.startswith(head) and "/" not in key[len(head) :]:
            partition.update(key[len(head) :], sample.kind == zenoh.SampleKind.PUT)

    return session.liveliness().declare_subscriber(f"{head}*", on_sample, history=True)
