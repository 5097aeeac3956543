"""``dgp eval`` end to end: episodes, results.json, resume, plots and the GIF."""

from __future__ import annotations

import json

import pytest

from clients.harness.eval import episode_plan, main


def test_episode_plan_covers_routes_and_seeds():
    plan = episode_plan(["hills", "roundabouts"], seeds=2, seed_start=5, routes=None)
    assert len(plan) == 2 * (4 + 5)
    assert ("hills", 3, 6) in plan and ("roundabouts", 4, 5) in plan
    assert all(seed in (5, 6) for _, _, seed in plan)


def test_eval_expert_writes_results_and_resumes(tmp_path, capsys):
    out = tmp_path / "ev"
    args = [
        "--suite",
        "hills",
        "--agent",
        "expert",
        "--seeds",
        "1",
        "--routes",
        "0",
        "1",
        "--max-steps",
        "120",
    ]
    assert main([*args, "--out", str(out), "--quiet"]) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["agent"] == "expert"
    hills = results["suites"]["hills"]
    assert hills["episodes"] == 2
    assert 0.0 <= hills["success_rate"] <= 1.0
    assert hills["distance_m"] > 10.0
    assert {"infractions_per_km", "distance_m", "episodes", "success_rate"} <= set(hills)
    assert (out / "summary.png").stat().st_size > 0
    assert (out / "videos" / "hills.gif").stat().st_size > 0
    # Both episodes time out after 120 steps: failed, diagnosed, a clip each, in report.md.
    clips = sorted(p.name for p in (out / "clips").glob("*.gif"))
    assert clips == ["hills__r00__s0000.gif", "hills__r01__s0000.gif"]
    report = (out / "report.md").read_text()
    assert "## Failure causes" in report and "Infractions/km" in report
    assert "[clip](clips/hills__r00__s0000.gif)" in report
    for p in (out / "episodes").glob("*.json"):
        assert json.loads(p.read_text())["cause"] == "slow"
    (out / "report.md").unlink()
    episodes = sorted((out / "episodes").glob("*.json"))
    assert len(episodes) == 2
    stamps = [p.stat().st_mtime_ns for p in episodes]
    table = capsys.readouterr().out
    assert "hills" in table and "Success" in table

    assert main([*args, "--out", str(out), "--quiet", "--no-video"]) == 0
    assert "2 already done" in capsys.readouterr().out
    assert [p.stat().st_mtime_ns for p in episodes] == stamps
    assert (out / "report.md").exists()  # rewritten after every eval, also with --no-video
    # A fresh rerun without video drops the old clips of the episodes it reruns.
    assert main([*args, "--out", str(out), "--quiet", "--no-video", "--fresh", "--routes", "1"]) == 0
    assert sorted(p.name for p in (out / "clips").glob("*.gif")) == ["hills__r00__s0000.gif"]


@pytest.mark.slow
def test_expert_drives_every_suite():
    """The acceptance bar of the simulator: the privileged expert succeeds on >= 95 % of the
    episodes of every suite (routes x 3 seeds). A suite it cannot drive is broken."""
    from clients.harness.agents import ExpertAgent
    from clients.harness.episode import run_episode
    from clients.harness.eval import CARNOVEL_LITE
    from clients.harness.metrics import summarise

    agent = ExpertAgent()
    records = [
        run_episode(s, r, seed, agent, render=False)
        for s, r, seed in episode_plan(list(CARNOVEL_LITE), 3, 0, None)
    ]
    for suite, summary in summarise(records).items():
        failed = [
            (r.route_index, r.seed, r.termination) for r in records if r.suite == suite and not r.success
        ]
        assert summary.success_rate >= 0.95, f"{suite}: {summary.success_rate:.0%} success, failed {failed}"


def test_parallel_eval_gives_the_serial_records(tmp_path):
    """Three episodes two at a time give the same records as one at a time (the expert is
    deterministic per seed; only the wall-clock fields differ)."""
    args = ["--suite", "hills", "--agent", "expert", "--seeds", "1", "--routes", "0", "1", "2"]
    args += ["--max-steps", "80", "--quiet", "--no-video"]
    assert main([*args, "--out", str(tmp_path / "serial")]) == 0
    assert main([*args, "--out", str(tmp_path / "parallel"), "--parallel", "2"]) == 0

    def records(folder):
        rows = {}
        for path in sorted((folder / "episodes").glob("*.json")):
            row = json.loads(path.read_text())
            for key in ("wall_time_s",):
                row.pop(key, None)
            rows[path.name] = row
        return rows

    serial, parallel = records(tmp_path / "serial"), records(tmp_path / "parallel")
    assert len(serial) == 3 and serial == parallel
