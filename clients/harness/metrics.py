"""CARNOVEL metrics: per-episode records, per-suite aggregation, the paper-style table.

Per episode (one route, one seed): success (reached within 7.5 m of the destination before a
collision or the step limit), collisions, lane invasions, distance driven [m].

Per suite, computed for each seed over that seed's routes, then reported as mean ± std over
seeds (population std, 0 for a single seed):

* success rate = successful episodes / episodes, in [0, 1];
* infractions per km = (collisions + lane invasions) / (distance driven / 1000 m), summed over
  the seed's episodes (a seed that drove no distance counts its infractions over 1 m, so a
  stationary collision is not hidden by a division by zero);
* distance = mean distance driven per episode [m].
"""

from __future__ import annotations

import json
import logging
import math
from collections import defaultdict
from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path

from services.runtime.checkpoints import atomic_write_bytes

log = logging.getLogger(__name__)

INFRASTRUCTURE = "infrastructure"
"""The ``termination`` of an episode ended by the infrastructure, not the agent
(:mod:`clients.harness.episode`): not counted, driven again on resume."""

__all__ = [
    "INFRASTRUCTURE",
    "EpisodeRecord",
    "SuiteSummary",
    "summarise_suite",
    "summarise",
    "format_table",
    "EpisodeStore",
]


@dataclass(frozen=True)
class EpisodeRecord:
    """Outcome of one evaluation episode.

    Attributes:
        suite, route_index, seed: which episode.
        agent: agent name.
        success: reached the destination (within 7.5 m) without ending on a collision.
        termination: ``"success"``, ``"collision"``, ``"timeout"``, ``"error"`` or
            ``"infrastructure"`` (no control for 2 s: not counted, driven again on resume;
            :mod:`clients.harness.episode`).
        collisions: number of distinct collision events.
        lane_invasions: number of distinct lane-invasion events.
        distance_m: distance driven by the ego [m].
        steps: control steps simulated.
        deadline_misses: steps whose control missed its deadline (fail-safe brake applied).
        wall_time_s: wall-clock duration of the episode [s].
        latency_p50_ms, latency_p99_ms: agent response time percentiles [ms] (None if unmeasured).

    Diagnosis (:mod:`clients.harness.diagnosis`; optional, so records written before it load):
        failure_step: simulator step of the failure (collision step, start of the final stuck
            interval for a stuck timeout, last step for other timeouts); None for a success.
        cause: primary cause from :data:`clients.harness.diagnosis.CAUSES`; None for a success
            (and for records without a diagnosis).
        collision: the collision's other party and relative geometry in the ego body-centre
            frame (``kind, index, x_m, y_m, rel_heading_rad, ego_speed_mps, other_speed_mps,
            closing_speed_mps, side, others``), or None.
        lane_invasions_detail: ``{step, kind, x_m, y_m, route_s_m}`` per lane invasion.
        stuck_intervals: ``{start_step, steps, blocked, blocker, blocked_fraction}`` per interval
            below 0.5 m/s for over 5 s.
        fail_safe_streaks: ``{start_step, steps}`` per run of deadline-miss fail-safe answers.
        service_fail_safes: controls the services flagged ``fail_safe`` themselves.
        route_progress: fraction of the route covered at the end (0..1), or None.
        model_versions: the versions of the models that answered (``perception``, ``occupancy``,
            ``goal-flow``; several joined by ``|`` if they changed within the episode), as the
            agent saw them on the bus; empty for an agent without models.
    """

    suite: str
    route_index: int
    seed: int
    agent: str
    success: bool
    termination: str
    collisions: int
    lane_invasions: int
    distance_m: float
    steps: int
    deadline_misses: int = 0
    wall_time_s: float = 0.0
    latency_p50_ms: float | None = None
    latency_p99_ms: float | None = None
    failure_step: int | None = None
    cause: str | None = None
    collision: dict | None = None
    lane_invasions_detail: list[dict] = field(default_factory=list)
    stuck_intervals: list[dict] = field(default_factory=list)
    fail_safe_streaks: list[dict] = field(default_factory=list)
    service_fail_safes: int = 0
    route_progress: float | None = None
    model_versions: dict[str, str] = field(default_factory=dict)

    @property
    def counted(self) -> bool:
        """Whether the record counts in summaries and as done (not an infrastructure failure)."""
        return self.termination != INFRASTRUCTURE

    @property
    def key(self) -> str:
        """File-name-safe identifier ``<suite>__r<route>__s<seed>``."""
        return episode_key(self.suite, self.route_index, self.seed)

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict) -> EpisodeRecord:
        """A record from its JSON form; fields with defaults may be missing (older records) and
        unknown keys are ignored."""
        names = {f.name for f in fields(cls)}
        required = {f.name for f in fields(cls) if f.default is MISSING and f.default_factory is MISSING}
        missing = required - set(data)
        if missing:
            raise ValueError(f"episode record lacks fields {sorted(missing)}")
        return cls(**{k: v for k, v in data.items() if k in names})


def episode_key(suite: str, route_index: int, seed: int) -> str:
    return f"{suite}__r{route_index:02d}__s{seed:04d}"


@dataclass(frozen=True)
class SuiteSummary:
    """Mean ± std over seeds of a suite's metrics (see the module docstring)."""

    suite: str
    episodes: int
    seeds: int
    success_rate: float
    success_rate_std: float
    infractions_per_km: float
    infractions_per_km_std: float
    distance_m: float
    distance_m_std: float
    collisions: int
    lane_invasions: int
    deadline_misses: int

    def to_json(self) -> dict:
        return asdict(self)


def _mean_std(values: list[float]) -> tuple[float, float]:
    n = len(values)
    mean = sum(values) / n
    var = sum((v - mean) ** 2 for v in values) / n
    return mean, math.sqrt(var)


def infractions_per_km(infractions: int, distance_m: float) -> float:
    """The paper's infractions/km of one seed's episodes: (collisions + lane invasions) over the
    distance they drove [km], the distance floored at 1 m (a suite that never moved)."""
    return infractions / (max(distance_m, 1.0) / 1000.0)


def summarise_suite(records: list[EpisodeRecord]) -> SuiteSummary:
    """Aggregate the episodes of one suite (all records must share the suite)."""
    if not records:
        raise ValueError("no episodes to summarise")
    suites = {r.suite for r in records}
    if len(suites) != 1:
        raise ValueError(f"records mix suites {sorted(suites)}")
    by_seed: dict[int, list[EpisodeRecord]] = defaultdict(list)
    for r in records:
        by_seed[r.seed].append(r)
    success, infra, dist = [], [], []
    for seed_records in by_seed.values():
        n = len(seed_records)
        success.append(sum(r.success for r in seed_records) / n)
        infractions = sum(r.collisions + r.lane_invasions for r in seed_records)
        infra.append(infractions_per_km(infractions, sum(r.distance_m for r in seed_records)))
        dist.append(sum(r.distance_m for r in seed_records) / n)
    (s_m, s_s), (i_m, i_s), (d_m, d_s) = _mean_std(success), _mean_std(infra), _mean_std(dist)
    return SuiteSummary(
        suite=records[0].suite,
        episodes=len(records),
        seeds=len(by_seed),
        success_rate=s_m,
        success_rate_std=s_s,
        infractions_per_km=i_m,
        infractions_per_km_std=i_s,
        distance_m=d_m,
        distance_m_std=d_s,
        collisions=sum(r.collisions for r in records),
        lane_invasions=sum(r.lane_invasions for r in records),
        deadline_misses=sum(r.deadline_misses for r in records),
    )


def summarise(records: list[EpisodeRecord]) -> dict[str, SuiteSummary]:
    """Per-suite summaries, in the order suites first appear."""
    by_suite: dict[str, list[EpisodeRecord]] = {}
    for r in records:
        by_suite.setdefault(r.suite, []).append(r)
    return {suite: summarise_suite(rs) for suite, rs in by_suite.items()}


def format_table(agent: str, summaries: dict[str, SuiteSummary]) -> str:
    """The paper's layout: one row per suite, Success (%), Infractions/km and Distance (m),
    each as mean ± std over seeds."""
    header = (
        f"{'agent: ' + agent:<22} {'Success (%)':>15} {'Infractions/km':>17} {'Distance (m)':>19} {'eps':>5}"
    )
    lines = [header, "-" * len(header)]
    for suite, s in summaries.items():
        lines.append(
            f"{suite:<22} {100 * s.success_rate:>8.1f} ± {100 * s.success_rate_std:<4.1f}"
            f" {s.infractions_per_km:>9.2f} ± {s.infractions_per_km_std:<5.2f}"
            f" {s.distance_m:>10.1f} ± {s.distance_m_std:<6.1f} {s.episodes:>5d}"
        )
    return "\n".join(lines)


class EpisodeStore:
    """One JSON file per finished episode under ``<root>/episodes/``, written atomically
    (temporary file + ``os.replace``) so an interrupted evaluation resumes where it stopped.

    A file that cannot be read as a record (truncated by hand, edited, a disk error) does not
    break the summary: it is renamed to ``<name>.json.corrupt`` (kept for inspection), logged,
    and its episode counts as not done, so a resumed evaluation drives it again. So does an
    episode that ended as an infrastructure failure (``termination == "infrastructure"``): its
    record is kept until the rerun replaces it, but :meth:`has` and :meth:`load_all` skip it."""

    def __init__(self, root: Path | str) -> None:
        self.root = Path(root)
        self.episodes_dir = self.root / "episodes"
        self.episodes_dir.mkdir(parents=True, exist_ok=True)

    def path(self, suite: str, route_index: int, seed: int) -> Path:
        return self.episodes_dir / f"{episode_key(suite, route_index, seed)}.json"

    def has(self, suite: str, route_index: int, seed: int) -> bool:
        """Whether a readable record of the episode is stored."""
        path = self.path(suite, route_index, seed)
        rec = self._read(path) if path.exists() else None
        return rec is not None and rec.counted

    def write(self, record: EpisodeRecord) -> Path:
        target = self.path(record.suite, record.route_index, record.seed)
        atomic_write_json(target, record.to_json())
        return target

    def load_all(self, agent: str | None = None, *, infrastructure: bool = False) -> list[EpisodeRecord]:
        """All stored records (optionally only those of ``agent``), sorted by key; those that
        ended as infrastructure failures only with ``infrastructure=True``."""
        records = []
        for p in sorted(self.episodes_dir.glob("*.json")):
            rec = self._read(p)
            if rec is None or (agent is not None and rec.agent != agent):
                continue
            if infrastructure or rec.counted:
                records.append(rec)
        return records

    @staticmethod
    def _read(path: Path) -> EpisodeRecord | None:
        """The record in ``path``, or None (the file moved aside) when it cannot be read."""
        try:
            return EpisodeRecord.from_json(json.loads(path.read_text()))
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            aside = path.with_name(path.name + ".corrupt")
            try:
                path.replace(aside)
            except OSError:
                aside = path
            log.warning(
                "%s: not a readable episode record (%s); kept as %s, the episode counts as not done",
                path,
                exc,
                aside.name,
            )
            return None


def atomic_write_json(path: Path, data: dict) -> None:
    """Write ``data`` as JSON to ``path`` atomically (same-directory temp file, then rename)."""
    text = json.dumps(data, indent=2, sort_keys=True, allow_nan=True)
    atomic_write_bytes(path, text.encode())
