"""Replica groups: rendezvous hashing of vehicles over the live members."""

from __future__ import annotations

import pytest

from services.runtime.partition import VehiclePartition, owner, replica_key
from services.runtime.supervisor import Supervisor

VEHICLES = [f"veh-{i}" for i in range(400)]


def test_every_vehicle_has_exactly_one_owner_and_the_share_is_fair() -> None:
    members = ["perception-0", "perception-1", "perception-2"]
    parts = [VehiclePartition(m, members) for m in members]
    counts = [sum(p.owns(v) for v in VEHICLES) for p in parts]
    assert sum(counts) == len(VEHICLES)  # nobody twice, nobody never
    for v in VEHICLES:
        assert sum(p.owns(v) for p in parts) == 1
    assert min(counts) > 0.25 * len(VEHICLES)  # about a third each (400 draws)


def test_a_vanished_member_hands_over_only_its_own_vehicles() -> None:
    members = ["a", "b", "c"]
    before = {v: owner(v, members) for v in VEHICLES}
    after = {v: owner(v, ["a", "c"]) for v in VEHICLES}
    moved = [v for v in VEHICLES if before[v] != after[v]]
    assert moved and all(before[v] == "b" for v in moved)  # only b's vehicles move
    assert all(after[v] in ("a", "c") for v in VEHICLES)
    # and the partition objects follow the tokens: "a" takes over some of b's vehicles
    a = VehiclePartition("a", members)
    owned_before = {v for v in VEHICLES if a.owns(v)}
    a.update("b", alive=False)
    owned_after = {v for v in VEHICLES if a.owns(v)}
    assert owned_before < owned_after and all(before[v] == "b" for v in owned_after - owned_before)
    a.update("b", alive=True)  # b is back: a gives exactly those back
    assert {v for v in VEHICLES if a.owns(v)} == owned_before
    a.update("a", alive=False)  # its own token never removes an instance from its own view
    assert "a" in a.members


def test_alone_an_instance_serves_everything_and_keys_are_checked() -> None:
    solo = VehiclePartition("only")
    assert all(solo.owns(v) for v in VEHICLES[:20])
    assert replica_key("mpc", "up", "mpc-1") == "dgp/v1/replica/mpc/up/mpc-1"
    with pytest.raises(ValueError):
        replica_key("mpc", "bad/group", "x")


def test_dgp_up_replicas_run_n_instances_in_one_group() -> None:
    sup = Supervisor(["perception", "mpc"], router="tcp/127.0.0.1:7447", replicas={"perception": 2})
    labels = [c.shown for c in sup.services]
    assert labels == ["perception-0", "perception-1", "mpc"]
    p0, p1, mpc = sup.services
    assert p0.env["DGP_PERCEPTION_REPLICA_GROUP"] == p1.env["DGP_PERCEPTION_REPLICA_GROUP"] == "up"
    assert p0.env["DGP_PERCEPTION_INSTANCE_ID"] == "perception-0"
    assert p1.env["DGP_PERCEPTION_INSTANCE_ID"] == "perception-1"
    assert "DGP_MPC_REPLICA_GROUP" not in mpc.env
