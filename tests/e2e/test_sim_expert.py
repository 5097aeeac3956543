"""Expert autopilot episodes on the built-in simulator (render off)."""

from __future__ import annotations

import pytest

from clients.sim.evaluate_expert import run_episode, summarise
from clients.sim.suites import UNSEEN_SUITES, num_routes


def test_expert_completes_a_town01_route_cleanly():
    rec = run_episode("town01", 0, 0)
    assert rec["reason"] == "success"
    assert rec["collisions"] == 0 and rec["lane_invasions"] == 0
    assert rec["steps"] < 1500 and rec["distance_m"] > 120.0


def test_expert_yields_in_a_roundabout_and_succeeds():
    rec = run_episode("roundabouts", 2, 1)
    assert rec["reason"] == "success" and rec["collisions"] == 0


@pytest.mark.slow
def test_expert_succeeds_on_every_unseen_suite():
    """Every route of the four unseen suites with one seed (the full 3-seed measurement is
    ``python -m clients.sim.evaluate_expert``): at least 95 % success overall, at most one
    failure per suite, never a collision."""
    records = {s: [run_episode(s, r, 0) for r in range(num_routes(s))] for s in UNSEEN_SUITES}
    everything = [r for recs in records.values() for r in recs]
    summary = summarise(everything)
    assert summary["success_rate"] >= 0.95, summary["failures"]
    assert summary["collisions"] == 0
    for suite, recs in records.items():
        assert sum(r["reason"] != "success" for r in recs) <= 1, (suite, summarise(recs)["failures"])
