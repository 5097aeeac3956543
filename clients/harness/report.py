"""``report.md``: what an evaluation's episodes did and why the failed ones failed.

Written by ``dgp eval`` beside ``results.json`` after every evaluation, or from an existing
results folder without rerunning anything::

    dgp eval --report-only --out results/dgp
    python -m clients.harness.report results/dgp

Sections:

1. **Results**: the paper-layout table per suite (:func:`clients.harness.metrics.summarise`):
   Success (%), Infractions/km and Distance (m), each mean ± std over seeds, and the episodes.
2. **Failure causes**: per suite the failed episodes and their primary causes
   (:data:`clients.harness.diagnosis.CAUSES`; ``unknown`` for records written before the
   diagnosis existed); every failed episode is counted in exactly one cause column.
3. **Failed episodes**: one line each: key, cause, failure step and sim time, the collision
   geometry or the stuck details, and a link to its clip (``clips/<key>.gif``) when one exists.
4. **Deadline misses, fail-safe and latency**: per suite the harness's deadline misses
   (fail-safe brakes), the longest fail-safe streak, the services' own fail-safe controls, and
   the agent latency: p50 = median over episodes of each episode's p50, p99 = maximum over
   episodes of each episode's p99 (an upper bound of the pooled p99) [ms].
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
from collections import Counter
from pathlib import Path

from clients.harness.diagnosis import CAUSES, STEP_S
from clients.harness.metrics import EpisodeRecord, EpisodeStore, summarise

__all__ = ["UNKNOWN", "cause_of", "failure_counts", "render_report", "write_report", "main"]

UNKNOWN = "unknown"
"""Cause column of failed episodes whose record has no diagnosis (older records)."""


def cause_of(record: EpisodeRecord) -> str | None:
    """The primary cause of a failed episode (:data:`UNKNOWN` without a diagnosis), None for a success."""
    if record.success:
        return None
    return record.cause or UNKNOWN


def failure_counts(records: list[EpisodeRecord]) -> dict[str, Counter]:
    """Per suite (in order of first appearance): a :class:`~collections.Counter` of the failed
    episodes' causes; the counts of a suite add up to its failed episodes."""
    table: dict[str, Counter] = {}
    for r in records:
        counts = table.setdefault(r.suite, Counter())
        cause = cause_of(r)
        if cause is not None:
            counts[cause] += 1
    return table


def _columns(table: dict[str, Counter]) -> list[str]:
    seen = set().union(*table.values()) if table else set()
    extra = sorted(seen - set(CAUSES))
    return [*CAUSES, *extra]


def _md_table(header: list[str], rows: list[list[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return lines


def _fmt_ms(value: float | None) -> str:
    return "–" if value is None or not math.isfinite(value) else f"{value:.1f}"


def _collision_text(c: dict) -> str:
    heading = math.degrees(float(c.get("rel_heading_rad", 0.0)))
    text = (
        f"{c.get('kind', '?')} {c.get('index', '?')} at the ego's {c.get('side', '?')}, its centre at"
        f" x {c.get('x_m', 0.0):+.1f} m, y {c.get('y_m', 0.0):+.1f} m (ego body centre, x forward,"
        f" y left), relative heading {heading:+.0f}°, ego {c.get('ego_speed_mps', 0.0):.1f} m/s,"
        f" other {c.get('other_speed_mps', 0.0):.1f} m/s, closing {c.get('closing_speed_mps', 0.0):.1f} m/s"
    )
    if c.get("others"):
        text += f" (+{c['others']} more overlapping)"
    return text


def _stuck_text(interval: dict) -> str:
    seconds = interval["steps"] * STEP_S
    frac = interval.get("blocked_fraction")
    share = f", lane blocked {100 * frac:.0f} % of it" if frac is not None else ""
    if interval.get("blocked"):
        what = f"blocked by {interval.get('blocker') or 'an obstacle'}"
    else:
        what = "free road ahead"
    return f"stopped {seconds:.1f} s from step {interval['start_step']}, {what}{share}"


def episode_line(record: EpisodeRecord, clip: str | None = None) -> str:
    """The report's line for one failed episode (``clip``: relative path of its GIF, if any)."""
    cause = cause_of(record) or "success"
    if record.failure_step is not None:
        when = f" at step {record.failure_step} ({record.failure_step * STEP_S:.2f} s)"
    else:
        when = f" ({record.termination}, {record.steps} steps)"
    parts = [f"- `{record.key}` — **{cause}**{when}"]
    details = []
    if record.collision:
        details.append(_collision_text(record.collision))
    final = None
    if record.stuck_intervals and record.failure_step is not None:
        final = next((s for s in record.stuck_intervals if s["start_step"] == record.failure_step), None)
    if final is not None and record.termination == "timeout":
        details.append(_stuck_text(final))
    earlier = [s for s in record.stuck_intervals if s is not final]
    if earlier:
        details.append(
            f"{len(earlier)} earlier stuck interval(s): " + "; ".join(_stuck_text(s) for s in earlier)
        )
    if record.deadline_misses:
        longest = max((s["steps"] for s in record.fail_safe_streaks), default=0)
        details.append(f"{record.deadline_misses} deadline misses (longest streak {longest} steps)")
    if record.service_fail_safes:
        details.append(f"{record.service_fail_safes} service fail-safe controls")
    if record.lane_invasions_detail:
        kinds = Counter(d["kind"] for d in record.lane_invasions_detail)
        details.append("lane invasions: " + ", ".join(f"{n} {k}" for k, n in sorted(kinds.items())))
    elif record.lane_invasions:
        details.append(f"{record.lane_invasions} lane invasions")
    progress = (
        f", {100 * record.route_progress:.0f} % of the route" if record.route_progress is not None else ""
    )
    details.append(f"drove {record.distance_m:.0f} m{progress}")
    text = parts[0] + ": " + "; ".join(details)
    if clip:
        text += f" · [clip]({clip})"
    return text


def render_report(agent: str, records: list[EpisodeRecord], root: Path | str | None = None) -> str:
    """The markdown report of ``agent``'s ``records``; ``root`` is the results folder (clips are
    linked relative to it when ``root/clips/<key>.gif`` exists)."""
    root = Path(root) if root is not None else None
    summaries = summarise(records) if records else {}
    lines = [f"# Evaluation report — agent `{agent}`", ""]
    failed = [r for r in records if not r.success]
    lines.append(
        f"{len(records)} episodes, {len(records) - len(failed)} succeeded, {len(failed)} failed."
        " Steps are simulator steps (20 Hz, 0.05 s). See `clients/harness/diagnosis.py` for the causes."
    )
    lines += _results_section(summaries)
    counts = failure_counts(records)
    lines += _causes_section(counts)
    lines += _failed_section(failed, counts, root)
    lines += _latency_section(records, counts)
    return "\n".join(lines)


def _results_section(summaries: dict) -> list[str]:
    """The "Results" section: the paper-layout table of the per-suite ``summaries``."""
    lines = ["", "## Results (mean ± std over seeds)", ""]
    rows = [
        [
            suite,
            f"{100 * s.success_rate:.1f} ± {100 * s.success_rate_std:.1f}",
            f"{s.infractions_per_km:.2f} ± {s.infractions_per_km_std:.2f}",
            f"{s.distance_m:.1f} ± {s.distance_m_std:.1f}",
            str(s.episodes),
        ]
        for suite, s in summaries.items()
    ]
    lines += _md_table(["suite", "Success (%)", "Infractions/km", "Distance (m)", "episodes"], rows)
    return lines


def _causes_section(counts: dict[str, Counter]) -> list[str]:
    """The "Failure causes" section: failed episodes per suite and cause, and a total row."""
    columns = _columns(counts)
    lines = ["", "## Failure causes", ""]
    rows, total = [], Counter()
    for suite, c in counts.items():
        rows.append([suite, str(sum(c.values()))] + [str(c.get(k, 0)) for k in columns])
        total.update(c)
    rows.append(["**total**", f"**{sum(total.values())}**"] + [f"**{total.get(k, 0)}**" for k in columns])
    lines += _md_table(["suite", "failed", *columns], rows)
    return lines


def _failed_section(failed: list[EpisodeRecord], counts: dict[str, Counter], root: Path | None) -> list[str]:
    """The "Failed episodes" section: a line per failed episode by suite, linking its clip if it exists."""
    lines = ["", "## Failed episodes", ""]
    if not failed:
        lines.append("None.")
    for suite in counts:
        mine = [r for r in failed if r.suite == suite]
        if not mine:
            continue
        lines += [f"### {suite}", ""]
        for r in mine:
            clip = f"clips/{r.key}.gif"
            has_clip = root is not None and (root / clip).exists()
            lines.append(episode_line(r, clip if has_clip else None))
        lines.append("")
    return lines


def _latency_row(suite: str, rs: list[EpisodeRecord]) -> list[str]:
    """Latency table row of episodes ``rs``: misses, fail-safe streak and controls, p50 and p99 [ms]."""
    p50 = [r.latency_p50_ms for r in rs if r.latency_p50_ms is not None]
    p99 = [r.latency_p99_ms for r in rs if r.latency_p99_ms is not None]
    longest = max((s["steps"] for r in rs for s in r.fail_safe_streaks), default=0)
    return [
        suite,
        str(len(rs)),
        str(sum(r.deadline_misses for r in rs)),
        str(longest),
        str(sum(r.service_fail_safes for r in rs)),
        _fmt_ms(statistics.median(p50) if p50 else None),
        _fmt_ms(max(p99) if p99 else None),
    ]


def _latency_section(records: list[EpisodeRecord], counts: dict[str, Counter]) -> list[str]:
    """The "Deadline misses, fail-safe and latency" section: a row per suite of ``counts``, one for all."""
    lines = ["## Deadline misses, fail-safe and latency", ""]
    groups = {suite: [r for r in records if r.suite == suite] for suite in counts}
    groups["**all**"] = list(records)
    rows = [_latency_row(suite, rs) for suite, rs in groups.items()]
    lines += _md_table(
        [
            "suite",
            "episodes",
            "deadline misses (fail-safe brakes)",
            "longest fail-safe streak (steps)",
            "service fail-safe controls",
            "latency p50 (ms)",
            "latency p99 (ms)",
        ],
        rows,
    )
    lines += [
        "",
        "Latency p50: median over episodes of each episode's p50; p99: maximum over episodes of each"
        " episode's p99. – : not measured (in-process agent).",
        "",
    ]
    return lines


def _agent_of(root: Path, records: list[EpisodeRecord]) -> str:
    results = root / "results.json"
    if results.exists():
        return str(json.loads(results.read_text())["agent"])
    agents = sorted({r.agent for r in records})
    if len(agents) != 1:
        raise ValueError(f"{root}: episodes of agents {agents}; say which with --agent")
    return agents[0]


def write_report(
    root: Path | str, agent: str | None = None, records: list[EpisodeRecord] | None = None
) -> Path:
    """Write ``root/report.md`` (atomically) and return its path.

    Args:
        root: the results folder (``episodes/``, ``results.json``, ``clips/``).
        agent: whose episodes (default: the agent of ``results.json``, else the only one stored).
        records: the episodes (default: all of ``agent``'s in ``root/episodes``).
    """
    from services.runtime.checkpoints import atomic_write_bytes

    root = Path(root)
    if records is None:
        stored = EpisodeStore(root).load_all()
        agent = agent or _agent_of(root, stored)
        records = [r for r in stored if r.agent == agent]
    elif agent is None:
        agent = _agent_of(root, records)
    path = root / "report.md"
    atomic_write_bytes(path, render_report(agent, records, root).encode())
    return path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m clients.harness.report",
        description="Write DIR/report.md from the episodes of an existing results folder (no rerun).",
    )
    p.add_argument("dir", type=Path, help="results folder of a dgp eval (with episodes/)")
    p.add_argument("--agent", default=None, help="whose episodes (default: the agent of results.json)")
    args = p.parse_args(argv)
    if not (args.dir / "episodes").is_dir():
        p.error(f"{args.dir} has no episodes/ folder")
    path = write_report(args.dir, args.agent)
    print(f"report: {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
