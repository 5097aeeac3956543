"""Expert autopilot episodes on the built-in simulator (render off), through the harness's one
episode runner (:func:`clients.harness.episode.run_episode`). The acceptance bar over every
suite (>= 95 % success, 3 seeds) is ``tests/e2e/test_eval_cli.py::test_expert_drives_every_suite``,
and ``dgp eval --agent expert`` measures it."""

from __future__ import annotations


def _expert_episode(suite: str, route: int, seed: int):
    from clients.harness.agents import ExpertAgent
    from clients.harness.episode import run_episode

    return run_episode(suite, route, seed, ExpertAgent(), render=False)


def test_expert_completes_a_town01_route_cleanly():
    rec = _expert_episode("town01", 0, 0)
    assert rec.success and rec.termination == "success"
    assert rec.collisions == 0 and rec.lane_invasions == 0
    assert rec.steps < 1500 and rec.distance_m > 120.0


def test_expert_yields_in_a_roundabout_and_succeeds():
    rec = _expert_episode("roundabouts", 2, 1)
    assert rec.success and rec.collisions == 0
