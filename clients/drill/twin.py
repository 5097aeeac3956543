"""Twin-evaluation drill: two evaluations at once on one router must not take each other's controls.

Two ``dgp eval`` processes of ``agent`` (default ``route-mpc``) drive the same episode (hills
r0 s0) through the same services at the same time, each with its default vehicle id
(``ego-<6 random hex digits>``, :mod:`clients.harness.eval`). Before those ids were random, both
used ``ego``: each harness took the controls meant for the other car, and both episodes were
driven by a mix of two plans.

Claims: both evaluations exit 0 with one counted record each; the two records are the same
episode outcome (termination, steps, and distance to the millimetre), since one lock-stepped
episode with a deterministic planner gives one trajectory; neither missed a deadline. A
harness that took the other's controls drives a different trajectory (the two cars are at
different places whenever the services answer them at different times).
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

from clients.drill.evals import eval_args
from clients.drill.report import DrillReport

__all__ = ["run_twin_evals"]


def run_twin_evals(
    router: str,
    *,
    agent: str = "route-mpc",
    tls_dir: str | None = None,
    out: str | os.PathLike[str] | None = None,
    timeout_s: float = 600.0,
) -> DrillReport:
    """Run the drill (module docstring) on the stack at ``router``."""
    from clients.harness.metrics import EpisodeStore

    report = DrillReport(f"two evals on one router ({agent})")
    root = Path(out) if out is not None else Path(tempfile.mkdtemp(prefix="dgp-drill-twin-"))
    folders = [root / "a", root / "b"]
    procs = []
    for folder in folders:
        argv = [
            sys.executable,
            "-m",
            "clients.cli",
            "eval",
            *eval_args(router, folder, agent=agent, tls_dir=tls_dir),
        ]
        procs.append(subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True))
    report.tried.append(
        f"two dgp eval processes of {agent} on hills r0 s0 at once through {router}, default vehicle ids"
    )
    codes, errors = [], []
    for proc in procs:
        try:
            _, err = proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, err = proc.communicate()
        codes.append(proc.returncode)
        errors.append((err or "").strip().splitlines()[-1:] or [""])
    records = [EpisodeStore(folder).load_all() for folder in folders]
    one_each = all(code == 0 for code in codes) and all(len(r) == 1 for r in records)
    report.check(
        "both evaluations exit 0 with one counted record each",
        one_each,
        f"exit statuses {codes}, counted records {[len(r) for r in records]}, last stderr lines {errors}",
    )
    if not one_each:
        return report
    a, b = records[0][0], records[1][0]
    outcome = [(r.termination, r.steps, round(r.distance_m, 3)) for r in (a, b)]
    report.figures.update(
        {
            "outcomes": [{"termination": t, "steps": s, "distance_m": d} for t, s, d in outcome],
            "deadline_misses": [a.deadline_misses, b.deadline_misses],
            "out": str(root),
        }
    )
    report.check(
        "the two records are the same episode outcome (termination, steps, distance to the mm)",
        outcome[0] == outcome[1],
        f"{outcome[0]} and {outcome[1]}",
    )
    report.check(
        "neither evaluation missed a deadline",
        a.deadline_misses == 0 and b.deadline_misses == 0,
        f"deadline misses {a.deadline_misses} and {b.deadline_misses}",
    )
    return report
