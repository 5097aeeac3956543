"""``dgp table``: the numbers equal the metrics module's, mismatched episode sets are named,
unreadable files are skipped without being moved, and bad folders get a clear error."""

from __future__ import annotations

import re

import pytest

from clients.cli import target_module
from clients.harness.metrics import EpisodeRecord, EpisodeStore, summarise_suite
from clients.harness.table import load_run, main, render_table


def rec(agent: str, suite: str, route: int, seed: int, success: bool, **kw) -> EpisodeRecord:
    termination = kw.pop("termination", "success" if success else "collision")
    return EpisodeRecord(
        suite=suite,
        route_index=route,
        seed=seed,
        agent=agent,
        success=success,
        termination=termination,
        collisions=int(termination == "collision"),
        lane_invasions=kw.pop("lane_invasions", 0),
        distance_m=kw.pop("distance_m", 400.0),
        steps=500,
        **kw,
    )


def fill(root, records) -> None:
    store = EpisodeStore(root)
    for r in records:
        store.write(r)


def dgp_records() -> list[EpisodeRecord]:
    out = []
    for seed in (0, 1):
        for route in range(3):
            out.append(
                rec("dgp", "busy_town", route, seed, success=(route + seed) % 3 != 0, lane_invasions=route)
            )
        out.append(rec("dgp", "hills", 0, seed, success=False, termination="timeout", deadline_misses=2))
    return out


def test_table_cells_equal_the_metrics_summaries(tmp_path) -> None:
    fill(tmp_path / "dgp", dgp_records())
    run = load_run(tmp_path / "dgp")
    text = render_table([run])
    row = next(line for line in text.splitlines() if line.startswith("| dgp |"))
    busy = summarise_suite([r for r in run.records if r.suite == "busy_town"])
    assert f"{100 * busy.success_rate:.1f} ± {100 * busy.success_rate_std:.1f} %" in row
    assert f"{busy.infractions_per_km:.2f} ± {busy.infractions_per_km_std:.2f}" in row
    # 4 successes of 8; per seed 2/4 and 2/4; 2 collisions, 2 timeouts, 4 deadline misses
    assert "| 4/8 (50.0 ± 0.0 %) | 2 | 2 | 4 |" in row
    header = text.splitlines()[0]
    assert header.index("busy_town") < header.index("hills")  # the paper's column order


def test_mismatched_episode_sets_are_named(tmp_path) -> None:
    fill(tmp_path / "dgp", dgp_records())
    fill(tmp_path / "mpc", [rec("route-mpc", "busy_town", 0, 0, success=True)])
    text = render_table([load_run(tmp_path / "dgp"), load_run(tmp_path / "mpc")], paper=True)
    assert "did not drive the same episodes" in text
    assert re.search(r"mpc` \(route-mpc\) lacks 7 of the 8 episodes", text)
    assert "dgp` (dgp) lacks" not in text
    assert "| DGP (paper) |" not in text  # the paper rows need the four CARNOVEL suites


def test_unreadable_files_are_skipped_and_left_in_place(tmp_path, capsys) -> None:
    fill(tmp_path / "dgp", dgp_records())
    bad = tmp_path / "dgp" / "episodes" / "broken.json"
    bad.write_text("{not json")
    assert main([str(tmp_path / "dgp"), "--out", str(tmp_path / "t.md")]) == 0
    assert bad.exists()
    assert (tmp_path / "t.md").read_text() == capsys.readouterr().out


@pytest.mark.parametrize("make", ["missing", "empty", "two-agents"])
def test_bad_folders_get_a_clear_error(tmp_path, capsys, make: str) -> None:
    folder = tmp_path / "run"
    if make == "empty":
        (folder / "episodes").mkdir(parents=True)
    if make == "two-agents":
        fill(folder, [rec("dgp", "hills", 0, 0, True), rec("cil", "hills", 1, 0, True)])
    assert main([str(folder)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("dgp table: ") and str(folder) in err


def test_the_cli_dispatches_table() -> None:
    assert target_module("table") == "clients.harness.table"
