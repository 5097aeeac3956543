"""The one evaluation the drills drive: ``dgp eval`` of one episode (hills r0 s0) through a
running stack, quiet and without videos, stored in a folder of its own."""

from __future__ import annotations

import os

__all__ = ["eval_args"]


def eval_args(
    router: str,
    folder: str | os.PathLike[str],
    *,
    agent: str,
    tls_dir: str | None = None,
    max_steps: int | None = None,
    deadline_ms: float | None = None,
) -> list[str]:
    """``dgp eval`` arguments for one quiet episode (hills r0 s0) of ``agent`` on ``router``, stored
    in ``folder``; ``max_steps`` / ``deadline_ms`` override the eval's defaults when given."""
    args = ["--suite", "hills", "--routes", "0", "--seeds", "1", "--seed-start", "0", "--agent", agent]
    args += ["--router", router, "--out", str(folder), "--quiet", "--no-video"]
    if max_steps is not None:
        args += ["--max-steps", str(max_steps)]
    if deadline_ms is not None:
        args += ["--deadline-ms", str(deadline_ms)]
    if tls_dir is not None:
        args += ["--tls-dir", str(tls_dir)]
    return args
