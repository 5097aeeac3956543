"""The ``dgp`` command: one entry point that dispatches to the module doing the work.

Every subcommand imports its target lazily (``importlib``) and passes the remaining arguments
through, so ``dgp serve mpc --help`` shows the mpc service's own options. A target whose module
does not exist fails with ``dgp <cmd>: no such target (module ... does not exist)`` and exit
status 2.

=====================================  ====================================
command                                runs ``main(argv)`` of
=====================================  ====================================
``dgp serve router``                   ``services.runtime.router``
``dgp serve <perception|goal-flow|``   ``services.<name>.service``
``mpc|cil|gateway>``
``dgp up``                             ``services.runtime.supervisor``
``dgp bench <name>``                   ``bench.<name>``
``dgp eval``                           ``clients.harness.eval``
``dgp collect``                        ``clients.harness.collect``
``dgp trace``                          ``clients.harness.trace``
``dgp trace-suite``                    ``clients.harness.trace_suite``
``dgp table``                          ``clients.harness.table``
``dgp train <perception|perception-``  ``training.<name>``
``decoder|perception-int8|``
``occupancy|pedestrians|vehicles|``
``goal-flow|``
``actuation|cil>``
``dgp predict-goals``                  ``clients.http.cli``
``dgp drill <name>``                   ``clients.drill.cli``
``dgp certs``                          ``services.runtime.certs``
=====================================  ====================================
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import re
import sys
from collections.abc import Sequence

from services.runtime.service_names import SERVICES, service_module

__all__ = ["SERVE_TARGETS", "TRAIN_TARGETS", "target_module", "build_parser", "main"]

SERVE_TARGETS = ("router", *SERVICES)
"""What ``dgp serve`` can run: the router and :data:`services.runtime.service_names.SERVICES`."""
TRAIN_TARGETS = (
    "perception",
    "perception-decoder",
    "perception-int8",
    "occupancy",
    "pedestrians",
    "vehicles",
    "goal-flow",
    "actuation",
    "cil",
)
"""What ``dgp train`` can train."""

_PASS_THROUGH = {
    "up": ("services.runtime.supervisor", "run the local stack: router + services as supervised processes"),
    "eval": ("clients.harness.eval", "evaluate an agent on the built-in simulator's suites"),
    "collect": ("clients.harness.collect", "collect expert demonstrations for training"),
    "trace": (
        "clients.harness.trace",
        "drive one episode in one process and log the planner's view per step",
    ),
    "trace-suite": (
        "clients.harness.trace_suite",
        "drive every route of the suites in process for several seeds, in parallel, with a results table",
    ),
    "table": ("clients.harness.table", "several `dgp eval` folders side by side in the paper's layout"),
    "predict-goals": ("clients.http.cli", "ask the HTTP gateway for goal predictions"),
    "certs": ("services.runtime.certs", "make the local CA and role certificates of the secured bus"),
    "drill": (
        "clients.drill.cli",
        "try to break a running stack (fuzz, bombs, stop, kill, spoof) and report what held",
    ),
}
_NAME_RE = re.compile(r"^[a-z][a-z0-9_-]*$")


def _module_name(name: str) -> str:
    return name.replace("-", "_")


def target_module(command: str, name: str | None = None) -> str:
    """Module path that ``dgp <command> [name]`` runs, e.g. ``("serve", "goal-flow")`` ->
    ``"services.goal_flow.service"``."""
    if command == "serve":
        return "services.runtime.router" if name == "router" else service_module(name or "")
    if command == "bench":
        return f"bench.{_module_name(name or '')}"
    if command == "train":
        return f"training.{_module_name(name or '')}"
    return _PASS_THROUGH[command][0]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (used for help and for validating the command and target name)."""
    parser = argparse.ArgumentParser(
        prog="dgp",
        description="DGP stack: goal prediction and conformant planning as real-time services over zenoh.",
        epilog="Arguments after the command (and its target) go to the target; e.g. `dgp serve mpc --help`.",
    )
    sub = parser.add_subparsers(dest="command", metavar="<command>", required=True)
    serve = sub.add_parser(
        "serve",
        help="run one service (or the zenoh router) in the foreground",
        description="Run one service, or the zenoh router, until SIGINT/SIGTERM. "
        "Settings come from DGP_<SERVICE>_* environment variables (see `dgp serve <name> --help`).",
    )
    serve.add_argument("name", choices=SERVE_TARGETS, help="what to run")
    bench = sub.add_parser(
        "bench",
        help="run a benchmark (prints and writes JSON)",
        description="Run bench/<name>.py, e.g. `dgp bench mpc --quick --json results/bench-mpc.json`.",
    )
    bench.add_argument("name", help="benchmark name (a module in bench/), e.g. mpc")
    train = sub.add_parser(
        "train",
        help="train one model",
        description="Train one trainable part; see `dgp train <name> --help`.",
    )
    train.add_argument("name", choices=TRAIN_TARGETS, help="what to train")
    for command, (_module, text) in _PASS_THROUGH.items():
        sub.add_parser(
            command, help=text, description=f"{text}. Options: `dgp {command} --help`.", add_help=False
        )
    return parser


def _benchmarks() -> list[str]:
    """The benchmark names: the modules of ``bench/`` that define ``main`` (read, not imported)."""
    from pathlib import Path

    import bench

    folder = Path(next(iter(bench.__path__)))
    return sorted(
        f.stem.replace("_", "-")
        for f in folder.glob("*.py")
        if not f.stem.startswith("_") and "\ndef main(" in f.read_text(encoding="utf-8")
    )


def _unknown_target(label: str, module: str) -> int:
    known = f"; available: {', '.join(_benchmarks())}" if label.startswith("bench ") else ""
    print(f"dgp {label}: no such target (module {module} does not exist){known}", file=sys.stderr)
    return 2


def _dispatch(label: str, module_name: str, argv: list[str]) -> int:
    try:
        spec = importlib.util.find_spec(module_name)
    except ModuleNotFoundError:  # a parent package is missing
        spec = None
    if spec is None:
        return _unknown_target(label, module_name)
    module = importlib.import_module(module_name)
    entry = getattr(module, "main", None)
    if not callable(entry):
        print(f"dgp {label}: {module_name} has no main() to run", file=sys.stderr)
        return 2
    result = entry(argv)
    return int(result) if isinstance(result, int) else 0


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``dgp`` with ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    args = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    try:
        if not args or args[0].startswith("-"):
            parser.parse_args(args[:1])  # prints help / usage error and raises SystemExit
            return 2
        command = args[0]
        takes_name = command in ("serve", "bench", "train")
        head = args[:2] if takes_name else args[:1]
        ns = parser.parse_args(head)
        rest = args[len(head) :]
        name = getattr(ns, "name", None)
        if command == "bench" and not _NAME_RE.match(name or ""):
            parser.error(f"bad benchmark name {name!r}")
        label = f"{command} {name}" if takes_name else command
        return _dispatch(label, target_module(command, name), rest)
    except SystemExit as exc:  # argparse (ours or the target's) exits for --help and usage errors
        code = exc.code
        return code if isinstance(code, int) else (0 if code is None else 1)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
