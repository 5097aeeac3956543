"""report.md: the results table, the failure-cause table (adding up), one line per failed
episode with its clip, the latency/fail-safe table, and ``--report-only``."""

from __future__ import annotations

import json
import re

from clients.harness.diagnosis import CAUSES
from clients.harness.eval import main as eval_main
from clients.harness.metrics import EpisodeRecord, EpisodeStore
from clients.harness.report import UNKNOWN, episode_line, failure_counts, main, render_report, write_report


def rec(suite="hills", route=0, seed=0, cause=None, termination=None, **kw):
    success = cause is None and termination in (None, "success")
    termination = termination or (
        "success" if success else "collision" if cause and cause.startswith("collision") else "timeout"
    )
    base = {
        "suite": suite,
        "route_index": route,
        "seed": seed,
        "agent": "dgp",
        "success": success,
        "termination": termination,
        "collisions": int(termination == "collision"),
        "lane_invasions": 0,
        "distance_m": 500.0,
        "steps": 1500 if termination == "timeout" else 400,
        "cause": cause,
        "failure_step": None if success else 400,
    }
    return EpisodeRecord(**{**base, **kw})


RECORDS = [
    rec("hills", 0),
    rec("hills", 1, cause="collision_vehicle"),
    rec("hills", 2, cause="stuck_free"),
    rec("hills", 3, cause="stuck_free"),
    rec("busy_town", 0, cause="stuck_blocked"),
    rec("busy_town", 1, cause="fail_safe", deadline_misses=300),
    rec("busy_town", 2),
    rec("busy_town", 3, cause=None, termination="timeout"),  # an old record without a diagnosis
    rec("roundabouts", 0, cause="collision_pedestrian", seed=1),
    rec("roundabouts", 1, cause="error", termination="error"),
]


def _table(md: str, title: str) -> list[list[str]]:
    """Rows of the markdown table under heading ``title`` (header first, separator dropped)."""
    section = md.split(f"## {title}", 1)[1].split("\n## ", 1)[0]
    rows = [ln for ln in section.splitlines() if ln.startswith("|")]
    cells = [[c.strip().strip("*") for c in ln.strip("|").split("|")] for ln in rows]
    return [cells[0], *cells[2:]]


def test_failure_counts_add_up_to_the_failed_episodes():
    counts = failure_counts(RECORDS)
    for suite, c in counts.items():
        failed = sum(not r.success for r in RECORDS if r.suite == suite)
        assert sum(c.values()) == failed, suite
    assert counts["busy_town"][UNKNOWN] == 1
    assert counts["hills"]["stuck_free"] == 2


def test_rendered_cause_table_adds_up():
    md = render_report("dgp", RECORDS)
    header, *rows = _table(md, "Failure causes")
    assert header[:2] == ["suite", "failed"]
    assert set(CAUSES) <= set(header[2:]) and UNKNOWN in header
    total_failed = 0
    for row in rows:
        failed, causes = int(row[1]), [int(v) for v in row[2:]]
        assert sum(causes) == failed, row
        if row[0] != "total":
            assert failed == sum(not r.success for r in RECORDS if r.suite == row[0])
            total_failed += failed
    assert rows[-1][0] == "total" and int(rows[-1][1]) == total_failed == sum(not r.success for r in RECORDS)


def test_report_sections(tmp_path):
    (tmp_path / "clips").mkdir()
    (tmp_path / "clips" / "hills__r01__s0000.gif").write_bytes(b"GIF89a")
    md = render_report("dgp", RECORDS, tmp_path)
    header, *rows = _table(md, "Results (mean ± std over seeds)")
    assert header == ["suite", "Success (%)", "Infractions/km", "Distance (m)", "episodes"]
    assert [r[0] for r in rows] == ["hills", "busy_town", "roundabouts"]
    assert rows[0][1] == "25.0 ± 0.0"
    lines = [ln for ln in md.splitlines() if ln.startswith("- `")]
    assert len(lines) == sum(not r.success for r in RECORDS)
    hit = next(ln for ln in lines if "hills__r01__s0000" in ln)
    assert "**collision_vehicle** at step 400 (20.00 s)" in hit
    assert "[clip](clips/hills__r01__s0000.gif)" in hit
    assert "clip" not in next(ln for ln in lines if "hills__r02" in ln)  # none written
    header, *rows = _table(md, "Deadline misses, fail-safe and latency")
    assert "latency p50 (ms)" in header and "latency p99 (ms)" in header
    assert rows[-1][0] == "all" and rows[-1][2] == "300"


def test_episode_line_details():
    r = rec(
        cause="collision_vehicle",
        collision={
            "kind": "vehicle",
            "index": 4,
            "x_m": 3.1,
            "y_m": -0.2,
            "rel_heading_rad": 1.5708,
            "ego_speed_mps": 6.0,
            "other_speed_mps": 2.0,
            "closing_speed_mps": 6.1,
            "side": "front",
            "others": 0,
        },
    )
    line = episode_line(r, "clips/x.gif")
    assert "vehicle 4 at the ego's front" in line and "x +3.1 m, y -0.2 m" in line
    assert "relative heading +90°" in line and "closing 6.1 m/s" in line
    stuck = rec(
        cause="stuck_blocked",
        failure_step=1000,
        stuck_intervals=[
            {"start_step": 20, "steps": 110, "blocked": False, "blocker": None, "blocked_fraction": 0.0},
            {
                "start_step": 1000,
                "steps": 500,
                "blocked": True,
                "blocker": "vehicle 9",
                "blocked_fraction": 0.9,
            },
        ],
    )
    line = episode_line(stuck)
    assert "stopped 25.0 s from step 1000, blocked by vehicle 9" in line
    assert "1 earlier stuck interval(s): stopped 5.5 s from step 20, free road ahead" in line


def _store(tmp_path):
    store = EpisodeStore(tmp_path)
    for r in RECORDS:
        store.write(r)
    return store


def test_report_only_from_an_existing_results_folder(tmp_path, capsys):
    _store(tmp_path)
    (tmp_path / "results.json").write_text(json.dumps({"agent": "dgp", "suites": {}}))
    assert eval_main(["--report-only", "--out", str(tmp_path)]) == 0
    md = (tmp_path / "report.md").read_text()
    assert "## Failure causes" in md and "Infractions/km" in md
    assert "report.md" in capsys.readouterr().out
    (tmp_path / "report.md").unlink()
    assert main([str(tmp_path)]) == 0 and (tmp_path / "report.md").exists()


def test_report_only_without_results_json_takes_the_only_agent(tmp_path):
    _store(tmp_path)
    path = write_report(tmp_path)
    assert re.search(r"agent `dgp`", path.read_text())
    assert eval_main(["--report-only", "--out", str(tmp_path / "nothing-here")]) == 1
