"""One ``dgp eval --out`` folder holds one configuration: ``OUT/run.json``.

An episode's record is stored under its (suite, route, seed) only, so two configurations in
one folder would overwrite or mix each other's episodes, and a resume would count the other
configuration's episodes as done. ``run.json`` pins what makes two runs comparable:

* ``agent``, ``deadline_ms`` and ``max_steps``, from the command line, checked before anything
  runs (:func:`check_run_config`);
* ``model_versions``, the versions of the models that answered the first episode of the run
  (perception, occupancy, goal-flow, as the agent saw them on the bus), checked after every
  episode before its record is stored (:func:`check_model_versions`): services restarted with
  other models make the evaluation stop with a clear error instead of mixing results.

``--fresh`` starts the folder's configuration again (the old episodes are rerun anyway).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from clients.harness.metrics import EpisodeStore, atomic_write_json

__all__ = ["RUN_FILE", "RunConfigError", "check_run_config", "check_model_versions"]

RUN_FILE = "run.json"


class RunConfigError(RuntimeError):
    """The folder holds episodes of another configuration."""


def _read(out: Path) -> dict[str, Any] | None:
    path = out / RUN_FILE
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        raise RunConfigError(
            f"{path} is not readable ({exc}); fix or remove it, or use another --out"
        ) from None


def check_run_config(out: Path, config: dict[str, Any], *, fresh: bool = False) -> None:
    """Pin ``config`` (agent, deadline_ms, max_steps) in ``out/run.json``, or check it against the
    pinned one; ``fresh`` replaces it.

    Raises:
        RunConfigError: the folder holds another configuration (or, without ``run.json``,
            episodes of another agent).
    """
    out.mkdir(parents=True, exist_ok=True)
    stored = None if fresh else _read(out)
    if stored is None:
        if not fresh:
            others = sorted({r.agent for r in EpisodeStore(out).load_all()} - {config["agent"]})
            if others:
                raise RunConfigError(
                    f"{out} holds episodes of agent(s) {', '.join(others)}; use another --out for "
                    f"agent {config['agent']}"
                )
        atomic_write_json(out / RUN_FILE, {**config, "model_versions": {}})
        return
    differ = {k: (stored.get(k), v) for k, v in config.items() if stored.get(k) != v}
    if differ:
        what = ", ".join(f"{k} {old!r} (now {new!r})" for k, (old, new) in differ.items())
        raise RunConfigError(
            f"{out} holds episodes of another configuration: {what}; use another --out, or --fresh to "
            "drive them all again with this one"
        )


def check_model_versions(out: Path, versions: dict[str, str]) -> None:
    """Pin the first episode's model ``versions`` in ``run.json``; afterwards refuse others (a
    pinned model answered by another version, or missing). A model the pin lacks is added to it:
    harnesses before 2026-12-24 did not record the dgp agent's goal-flow version.

    Raises:
        RunConfigError: the services answered with other models than the folder's episodes.
    """
    stored = _read(out) or {}
    pinned = stored.get("model_versions") or {}
    if not pinned:
        if versions:
            atomic_write_json(out / RUN_FILE, {**stored, "model_versions": dict(versions)})
        return
    if not versions:
        return
    if any(versions.get(name) != version for name, version in pinned.items()):
        raise RunConfigError(
            f"the services now answer with models {versions}, but the episodes in {out} were driven "
            f"with {pinned}; use another --out (or --fresh to drive them all again)"
        )
    if set(versions) - set(pinned):  # a model the pin did not record (records of an older harness)
        atomic_write_json(out / RUN_FILE, {**stored, "model_versions": {**pinned, **versions}})
