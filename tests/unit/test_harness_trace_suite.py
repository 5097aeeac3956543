"""``dgp trace-suite``: the episode plan, the table's arithmetic, resume and the settings guard."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from clients.harness import trace_suite as ts
from clients.sim.suites import num_routes


def _row(
    suite: str, route: int, seed: int, reason: str, kinds=(), fail_safe: int = 0, invasions: int = 0
) -> dict:
    return {
        "suite": suite,
        "route": route,
        "seed": seed,
        "reason": reason,
        "collision_with": list(kinds),
        "fail_safe_steps": fail_safe,
        "distance_m": 100.0,
        "lane_invasions": [{"kind": "off_road"}] * invasions,
    }


def test_plan_covers_every_route_of_every_suite_seed_major() -> None:
    plan = ts.plan_episodes(["hills", "roundabouts"], [7, 8])
    per_seed = num_routes("hills") + num_routes("roundabouts")
    assert len(plan) == 2 * per_seed == len(set(plan))
    assert {seed for _, _, seed in plan[:per_seed]} == {7}  # whole seeds first
    assert ("hills", num_routes("hills") - 1, 8) in plan


def test_summary_rates_are_per_seed_means_with_population_std() -> None:
    rows = [
        _row("hills", 0, 1, "success"),
        _row("hills", 1, 1, "success", invasions=1),
        _row("hills", 0, 2, "collision", ["pedestrian"], fail_safe=3),
        _row("hills", 1, 2, "success"),
        {**_row("busy_town", 0, 1, "timeout", fail_safe=10), "held_blocked_steps": 7, "held_free_steps": 5},
        _row("busy_town", 0, 2, "collision", ["pedestrian", "vehicle"]),
        _row("busy_town", 1, 2, "off_route"),
    ]
    table = ts.summarise(rows)
    hills = table["hills"]
    assert hills["success_mean"] == pytest.approx(0.75) and hills["success_std"] == pytest.approx(0.25)
    assert hills["collisions"] == {"pedestrian": 1} and hills["fail_safe_steps"] == 3
    busy = table["busy_town"]
    assert (busy["held_blocked_steps"], busy["held_free_steps"]) == (7, 5)  # older rows count 0
    assert "| 7 / 5 |" in ts.format_table(table)
    assert busy["successes"] == 0 and busy["timeouts"] == 1 and busy["other"] == {"off_route": 1}
    assert busy["collision_episodes"] == 1 and busy["collisions"] == {"pedestrian": 1, "vehicle": 1}
    everything = table["all"]
    assert everything["episodes"] == 7 and everything["successes"] == 3
    # seed 1: 2 of 3 succeeded, seed 2: 1 of 4
    assert everything["success_mean"] == pytest.approx((2 / 3 + 1 / 4) / 2, abs=1e-4)
    # the failures add up: collisions + timeouts + other == episodes - successes
    for b in table.values():
        assert (
            b["collision_episodes"] + b["timeouts"] + sum(b["other"].values())
            == b["episodes"] - b["successes"]
        )
    # infractions/km per seed, as dgp eval counts them: one invasion, then one collision, in 200 m
    assert hills["infractions_per_km_mean"] == pytest.approx(5.0) and hills["infractions_per_km_std"] == 0.0
    assert hills["lane_invasions"] == 1 and hills["distance_km"] == pytest.approx(0.4)
    line = "| hills | 4 | 75.0 ± 25.0 % | 5.00 ± 0.00 | 1: 1 pedestrian | 1 unknown | 1 | 0 | 0 | 3 |"
    assert line in ts.format_table(table)


def test_collisions_are_told_apart_by_who_was_moving() -> None:
    def hit(ego_mps: float, other_mps: float) -> dict:
        row = _row("busy_town", 0, 1, "collision", ["vehicle"])
        row["collision"] = {"ego_speed_mps": ego_mps, "other_speed_mps": other_mps}
        return row

    rows = [hit(0.0, 2.6), hit(0.2, 0.0), hit(2.4, 0.0), hit(6.5, 7.4), _row("busy_town", 1, 1, "collision")]
    modes = ts.summarise(rows)["busy_town"]["collision_modes"]
    assert modes == {"both_moving": 1, "ego_stopped": 2, "into_standing": 1, "unknown": 1}
    assert sum(modes.values()) == 5


def test_resume_skips_stored_episodes_and_other_settings_are_refused(
    tmp_path: Path, monkeypatch, capsys
) -> None:
    out = tmp_path / "ab"
    driven: list[tuple] = []

    class InlinePool:  # the worker in this process, so that the test sees what was driven
        def __init__(self, *a, **k) -> None:
            pass

        def __enter__(self):
            return self

        def __exit__(self, *exc) -> None:
            return None

        def submit(self, fn, job):
            from concurrent.futures import Future

            driven.append(job[:3])
            suite, route, seed = job[:3]
            f: Future = Future()
            row = _row(suite, route, seed, "success" if route % 2 == 0 else "timeout")
            (Path(job[-1]) / ts.episode_path(Path(""), suite, route, seed).name).write_text(json.dumps(row))
            f.set_result(row)
            return f

    monkeypatch.setattr(ts, "ProcessPoolExecutor", InlinePool)
    argv = ["--suite", "hills", "--seeds", "1", "--seed-start", "5", "--out", str(out)]
    assert ts.main(argv) == 0
    assert len(driven) == num_routes("hills")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["hills"]["episodes"] == num_routes("hills")
    driven.clear()
    assert ts.main(argv) == 0 and driven == []  # everything stored: nothing driven again
    assert ts.main([*argv, "--seeds", "2"]) == 0 and {s for _, _, s in driven} == {6}
    capsys.readouterr()
    assert ts.main([*argv, "--planner", "front_margin_m=0"]) == 2
    assert "other settings" in capsys.readouterr().err
    driven.clear()
    assert ts.main([*argv, "--episodes", "hills:1:9", "hills:0:5"]) == 0
    assert driven == [("hills", 1, 9)]  # hills:0:5 is stored already


def test_named_episodes_are_parsed_with_clear_errors() -> None:
    assert ts.parse_episode("busy_town:7:61") == ("busy_town", 7, 61)
    for bad, text in (
        ("busy_town:7", "SUITE:ROUTE:SEED"),
        ("nowhere:0:1", "unknown suite"),
        ("hills:x:1", "integers"),
        ("hills:99:1", "route must be in"),
    ):
        with pytest.raises(ValueError, match=text):
            ts.parse_episode(bad)


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie waiting for a reaper counts as dead)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, IndexError):
        return False
    return state not in ("Z", "X")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux-only")
def test_workers_die_with_a_killed_trace_suite(tmp_path: Path) -> None:
    """A killed ``dgp trace-suite`` must not leave its workers driving episodes: the pool's
    initializer makes each worker receive SIGTERM when its parent dies."""
    script = tmp_path / "parent.py"
    pid_file = tmp_path / "worker.pid"
    script.write_text(
        "import os, sys, time\n"
        "from concurrent.futures import ProcessPoolExecutor\n"
        "from multiprocessing import get_context\n"
        "from clients.harness.trace_suite import die_with_parent\n"
        "def work(path):\n"
        "    open(path, 'w').write(str(os.getpid()))\n"
        "    time.sleep(120)\n"
        "if __name__ == '__main__':\n"
        "    with ProcessPoolExecutor(1, mp_context=get_context('spawn'), initializer=die_with_parent) as pool:\n"
        "        pool.submit(work, sys.argv[1]).result()\n"
    )
    parent = subprocess.Popen([sys.executable, str(script), str(pid_file)], cwd=Path(__file__).parents[2])
    try:
        deadline = time.monotonic() + 60.0
        while not (pid_file.exists() and pid_file.read_text()) and time.monotonic() < deadline:
            time.sleep(0.1)
        worker = int(pid_file.read_text())
        assert _alive(worker)
        parent.kill()
        parent.wait(timeout=10)
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            if not _alive(worker):
                break
            time.sleep(0.1)
        else:
            os.kill(worker, signal.SIGKILL)
            pytest.fail("the worker outlived its killed parent")
    finally:
        if parent.poll() is None:
            parent.kill()
