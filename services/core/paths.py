"""Where the shipped files live: the one home of the repository's ``models/`` folder.

Every default checkpoint, calibration and actuation file is ``MODELS_DIR / <name>``, an absolute
path found from this file, so a service or a benchmark started from any working directory loads
the same shipped files (a path relative to the working directory would silently serve an
untrained model outside the repository root).
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["MODELS_DIR", "REPO_ROOT"]

REPO_ROOT = Path(__file__).resolve().parents[2]
"""The repository (source tree) root: ``services/core/paths.py`` is two folders below it."""
MODELS_DIR = REPO_ROOT / "models"
"""The shipped models folder, ``<repo>/models``."""
