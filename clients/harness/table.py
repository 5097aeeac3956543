"""``dgp table``: several agents' evaluations side by side, in the paper's layout.

Each argument is a ``dgp eval`` output folder (its ``episodes/*.json``). Per agent and suite the
table gives the success rate and the infractions/km as mean ± population std over seeds
(:func:`clients.harness.metrics.summarise_suite`, the same numbers as each folder's
``results.json``), and over all suites the successes, the success rate per seed (mean ± std of
each seed's share of its episodes), collisions, timeouts and deadline misses. It says when the
folders do not hold the same episodes (suite, route, seed), since then the rows do not compare
like with like, and which model versions answered.

Reading is read-only: an episode file that does not parse is skipped with a warning (``dgp eval``
itself moves such files aside and drives the episode again).

Example::

    dgp eval --suite carnovel-lite --agent dgp --seeds 3 --seed-start S --out results/dgp
    dgp eval --suite carnovel-lite --agent route-mpc --seeds 3 --seed-start S --out results/route-mpc
    dgp table results/dgp results/route-mpc --out results/table.md
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from clients.harness.metrics import EpisodeRecord, summarise_suite

__all__ = ["AgentRun", "load_run", "episode_sets_note", "render_table", "main"]

log = logging.getLogger(__name__)

SUITE_ORDER = ("abnormal_turns", "busy_town", "hills", "roundabouts")
"""CARNOVEL-lite's suites in the paper's column order; other suites follow alphabetically."""

PAPER_ROWS = {
    "DGP (paper)": (82.9, 76.4, 100.0, 80.0),
    "RIP (paper)": (87.1, 62.7, 87.5, 42.0),
    "CIL (paper)": (65.7, 5.5, 60.0, 20.0),
}
"""Success % the paper reports on CARNOVEL in CARLA (abnormal turns, busy town, hills,
roundabouts): a different simulator and route set, shown for orientation only."""


@dataclass(frozen=True)
class AgentRun:
    """One evaluation folder: its agent name, folder and counted episode records."""

    agent: str
    folder: Path
    records: tuple[EpisodeRecord, ...]


def load_run(folder: Path | str) -> AgentRun:
    """The counted records (not infrastructure failures) of ``folder/episodes/*.json``.

    Raises:
        FileNotFoundError: the folder has no ``episodes`` directory.
        ValueError: no readable episode, or episodes of several agents.
    """
    folder = Path(folder)
    episodes = folder / "episodes"
    if not episodes.is_dir():
        raise FileNotFoundError(f"{folder}: no episodes/ folder (is it a `dgp eval --out` folder?)")
    records = []
    for path in sorted(episodes.glob("*.json")):
        try:
            record = EpisodeRecord.from_json(json.loads(path.read_text()))
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            log.warning("%s: skipped, not a readable episode record (%s)", path, exc)
            continue
        if record.counted:
            records.append(record)
    if not records:
        raise ValueError(f"{folder}: no readable, counted episode records")
    agents = sorted({r.agent for r in records})
    if len(agents) != 1:
        raise ValueError(f"{folder}: episodes of several agents {agents}; give one folder per agent")
    return AgentRun(agent=agents[0], folder=folder, records=tuple(records))


def _suites(runs: Sequence[AgentRun]) -> list[str]:
    present = {r.suite for run in runs for r in run.records}
    known = [s for s in SUITE_ORDER if s in present]
    return known + sorted(present - set(known))


def _seed_success(records: Sequence[EpisodeRecord]) -> tuple[float, float]:
    """Mean and population std over seeds of each seed's success share [0..1]."""
    by_seed: dict[int, list[bool]] = defaultdict(list)
    for r in records:
        by_seed[r.seed].append(r.success)
    shares = [sum(v) / len(v) for v in by_seed.values()]
    mean = sum(shares) / len(shares)
    return mean, math.sqrt(sum((s - mean) ** 2 for s in shares) / len(shares))


def episode_sets_note(runs: Sequence[AgentRun]) -> list[str]:
    """Lines saying which runs hold episodes the others lack (empty when all hold the same)."""
    sets = {run.folder: {(r.suite, r.route_index, r.seed) for r in run.records} for run in runs}
    union = set().union(*sets.values())
    lines = []
    for run in runs:
        missing = union - sets[run.folder]
        if missing:
            lines.append(
                f"- `{run.folder}` ({run.agent}) lacks {len(missing)} of the {len(union)} episodes the "
                f"others drove (e.g. {', '.join(f'{s} r{r} s{d}' for s, r, d in sorted(missing)[:3])})"
            )
    return lines


def _cell(records: Sequence[EpisodeRecord]) -> str:
    if not records:
        return "—"
    s = summarise_suite(list(records))
    return (
        f"{100 * s.success_rate:.1f} ± {100 * s.success_rate_std:.1f} % · "
        f"{s.infractions_per_km:.2f} ± {s.infractions_per_km_std:.2f}"
    )


def _versions(run: AgentRun) -> str:
    seen: dict[str, set[str]] = defaultdict(set)
    for r in run.records:
        for name, version in r.model_versions.items():
            seen[name].add(version)
    if not seen:
        return "—"
    return "; ".join(f"{name} {' / '.join(sorted(v))}" for name, v in sorted(seen.items()))


def render_table(runs: Sequence[AgentRun], *, paper: bool = False) -> str:
    """The markdown table of ``runs`` (one row each), with notes; see the module docstring."""
    if not runs:
        raise ValueError("no runs to tabulate")
    suites = _suites(runs)
    header = ["agent", *suites, "all: successes (per seed)", "collisions", "timeouts", "deadline misses"]
    lines = [
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
    ]
    for run in runs:
        by_suite = defaultdict(list)
        for r in run.records:
            by_suite[r.suite].append(r)
        mean, std = _seed_success(run.records)
        successes = sum(r.success for r in run.records)
        timeouts = sum(r.termination == "timeout" for r in run.records)
        collisions = sum(r.termination == "collision" for r in run.records)
        misses = sum(r.deadline_misses for r in run.records)
        lines.append(
            "| "
            + " | ".join(
                [
                    run.agent,
                    *(_cell(by_suite[s]) for s in suites),
                    f"{successes}/{len(run.records)} ({100 * mean:.1f} ± {100 * std:.1f} %)",
                    str(collisions),
                    str(timeouts),
                    str(misses),
                ]
            )
            + " |"
        )
    if paper and suites[: len(SUITE_ORDER)] == list(SUITE_ORDER):
        for name, values in PAPER_ROWS.items():
            cells = [f"{v:.1f} %" for v in values] + ["—"] * (len(suites) - len(SUITE_ORDER))
            lines.append("| " + " | ".join([name, *cells, "—", "—", "—", "—"]) + " |")
    seeds = sorted({r.seed for run in runs for r in run.records})
    notes = [
        "",
        "Cells: success mean ± std over seeds · infractions/km (collisions + lane invasions per km "
        f"driven) mean ± std over seeds. Seeds {', '.join(map(str, seeds))}. "
        "Episodes ending in a collision count as collisions; timeouts as timeouts.",
    ]
    if paper:
        notes.append(
            "Paper rows: CARNOVEL in CARLA as the paper reports it (success only), not this benchmark."
        )
    mismatch = episode_sets_note(runs)
    if mismatch:
        notes += [
            "",
            "**The runs did not drive the same episodes**, so the rows do not compare like with like:",
        ]
        notes += mismatch
    notes += ["", "Models that answered:"]
    notes += [f"- {run.agent} (`{run.folder}`): {_versions(run)}" for run in runs]
    return "\n".join(lines + notes) + "\n"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dgp table",
        description="Several `dgp eval` output folders side by side in the paper's layout (markdown).",
        epilog="Example: dgp table results/eval-dgp results/eval-route-mpc results/eval-cil --paper --out table.md",
    )
    parser.add_argument("folders", nargs="+", type=Path, help="`dgp eval --out` folders, one per agent")
    parser.add_argument("--out", type=Path, help="also write the table to this markdown file")
    parser.add_argument(
        "--paper", action="store_true", help="add the paper's CARNOVEL success rates as reference rows"
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    try:
        runs = [load_run(folder) for folder in args.folders]
    except (FileNotFoundError, ValueError) as exc:
        print(f"dgp table: {exc}", file=sys.stderr)
        return 2
    text = render_table(runs, paper=args.paper)
    print(text, end="")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
