"""``dgp drill NAME``: try to break a running stack and report what held (clients/drill).

Drills:

* ``fuzz``: every wire decoder against ``--inputs`` generated inputs each (no stack needed);
* ``bombs``: a 10^8 m route and a 13000x13000 PNG on the bus (perception, goal-flow, mpc) and,
  with ``--gateway URL``, over HTTP;
* ``stop``: SIGSTOP / SIGCONT of ``--service`` (default mpc), timed through its liveliness token;
* ``kill``: SIGKILL of ``--service``, timed until a new instance is alive (needs a supervisor);
* ``spoof``: a publisher without credentials sends controls and a fake liveliness token;
* ``schema``: schemathesis requests from the gateway's OpenAPI (``--gateway URL``, ``--examples``
  per operation): no undocumented 5xx, errors in the envelope, answers as documented;
* ``episode``: SIGSTOP (or with ``--signal kill`` SIGKILL) of ``--service`` while an eval
  (``--agent``, default route-mpc) drives through it, then the resume: infrastructure failure
  recorded, (kill) a new instance within ``--restart-budget``, episode driven again;
* ``twin``: two evals of ``--agent`` (default route-mpc) at once on one router with their default
  vehicle ids: the same outcome each, no deadline missed;
* ``router``: SIGKILL of the router (the process listening on ``--router``'s port, or ``--router-pid``):
  the router, every service and an mpc plan answer back within ``--restart-budget`` (needs a
  supervisor);
* ``load``: ``--clients`` (64) HTTP clients posting K = ``--num-goals`` (256) with a plan during
  an eval of ``--agent`` (default dgp; ``--gateway URL``): the vehicle must miss no deadline;
* ``all``: fuzz, bombs, stop, spoof, episode, twin, (schema with ``--gateway``), kill, router
  (the last two restart a service and the router).

Exit status: 0 when every claim held, 1 when one did not, 2 on bad arguments or when the stack
cannot be reached.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from clients.drill.report import DrillReport

__all__ = ["build_parser", "main"]

DRILLS = ("fuzz", "bombs", "stop", "kill", "spoof", "schema", "episode", "twin", "router", "load", "all")


def build_parser() -> argparse.ArgumentParser:
    """The ``dgp drill`` argument parser."""
    p = argparse.ArgumentParser(
        prog="dgp drill",
        description=__doc__.split("\n\n")[0].split(": ", 1)[1] if __doc__ else None,
        epilog="\n\n".join(__doc__.split("\n\n")[1:]) if __doc__ else None,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("name", choices=DRILLS, help="which drill")
    p.add_argument("--router", default="tcp/127.0.0.1:7447", help="zenoh router (default tcp/127.0.0.1:7447)")
    p.add_argument("--service", default="mpc", help="service for stop/kill (default mpc)")
    p.add_argument(
        "--agent",
        default=None,
        help="the agent evaluated by the episode and twin drills (default route-mpc) and the load drill "
        "(default dgp)",
    )
    p.add_argument(
        "--signal",
        choices=("stop", "kill"),
        default="stop",
        help="episode drill: SIGSTOP (for 6 s, then SIGCONT) or SIGKILL the service mid-episode (default stop)",
    )
    p.add_argument(
        "--pid", type=int, default=None, help="its process id, when its instance id is not <host>-<pid>"
    )
    p.add_argument(
        "--router-pid",
        type=int,
        default=None,
        help="router drill: the router's process id (default: the process listening on --router's port)",
    )
    p.add_argument(
        "--hold", type=float, default=3.0, help="seconds the stop drill keeps it stopped (default 3)"
    )
    p.add_argument(
        "--restart-budget",
        type=float,
        default=30.0,
        help="kill, episode --signal kill and router drills: seconds a new instance (or router) may take",
    )
    p.add_argument("--inputs", type=int, default=5000, help="fuzz drill: inputs per decoder (default 5000)")
    p.add_argument("--seed", type=int, default=0, help="fuzz drill: hypothesis seed (default 0)")
    p.add_argument("--gateway", default=None, metavar="URL", help="the gateway (bombs: also bomb it; schema)")
    p.add_argument("--clients", type=int, default=64, help="load drill: concurrent HTTP clients (default 64)")
    p.add_argument("--num-goals", type=int, default=256, help="load drill: goals per request (default 256)")
    p.add_argument(
        "--examples", type=int, default=100, help="schema drill: requests per operation (default 100)"
    )
    p.add_argument("--api-key", default=None, help="the gateway's API key (default: its key file)")
    p.add_argument(
        "--tls-dir",
        default=None,
        metavar="DIR",
        help="the router is the secured bus: connect with the drill's certificate of this dgp certs folder",
    )
    p.add_argument("--json", type=Path, default=None, metavar="PATH", help="write the reports as JSON")
    return p


def _open(router: str, tls_dir: str | None = None, role: str = "drill"):
    import zenoh

    from services.runtime.bus import BusError, zenoh_config

    try:
        config = zenoh_config(
            mode="client", connect=[router], connect_timeout_s=5.0, tls_dir=tls_dir, tls_role=role
        )
        return zenoh.open(config)
    except (BusError, zenoh.ZError) as exc:
        raise ConnectionError(f"cannot reach the zenoh router at {router}: {exc}") from exc


def _plain_connects(router: str) -> bool:
    """Whether a session without any certificate opens on ``router`` (given as tls/...)."""
    try:
        _open(router).close()
    except ConnectionError:
        return False
    return True


def main(argv: list[str] | None = None) -> int:
    """Run the drill(s); returns the exit status (module docstring)."""
    import json

    args = build_parser().parse_args(argv)
    names = _drill_names(args)
    problem = _unmet_need(names, args.gateway)
    if problem is not None:
        print(problem, file=sys.stderr)
        return 2
    api_key = _api_key(args)
    reports = []
    sessions: list[Any] = []
    try:
        for name in names:
            report = _RUNNERS[name](args, api_key, sessions)
            print(report.render(), flush=True)
            reports.append(report)
    except (ConnectionError, LookupError, TimeoutError, RuntimeError) as exc:
        print(f"dgp drill {args.name}: {exc}", file=sys.stderr)
        return 2
    finally:
        for s in sessions:
            s.close()
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps([r.to_dict() for r in reports], indent=2) + "\n")
    return 0 if all(r.held for r in reports) else 1


def _drill_names(args: argparse.Namespace) -> list[str]:
    """The drills to run, in order: the one named, or for ``all`` every one (``schema`` only with a gateway)."""
    names = ["fuzz", "bombs", "stop", "spoof", "episode", "twin", "kill", "router"]
    if args.name != "all":
        return [args.name]
    if args.gateway:
        names.insert(-2, "schema")
    return names


def _unmet_need(names: list[str], gateway: str | None) -> str | None:
    """The message for the first drill of ``names`` that lacks its ``--gateway`` or module; None if none does."""
    for needs in ("schema", "load"):
        if needs in names and not gateway:
            return f"dgp drill {needs}: needs --gateway URL"
    for name, module in (("fuzz", "hypothesis"), ("schema", "schemathesis")):
        if name in names and importlib.util.find_spec(module) is None:
            return f"dgp drill {name}: needs {module}: pip install -e '.[drill]' (or '.[dev]')"
    return None


def _api_key(args: argparse.Namespace) -> str | None:
    """``--api-key``, else with ``--gateway`` the key in the gateway's key file, else None."""
    api_key = args.api_key
    if args.gateway and api_key is None:
        from services.runtime.api_key_file import default_api_key_path, read_api_key_file

        api_key = read_api_key_file(default_api_key_path())
    return api_key


def _harness_session(args: argparse.Namespace, sessions: list[Any]) -> Any:
    """The harness's session, opened on first use and kept as ``sessions[0]``."""
    if not sessions:
        # the harness's view: on the secured bus, with the harness certificate
        sessions.append(_open(args.router, args.tls_dir, "harness"))
    return sessions[0]


def _drill_fuzz(args: argparse.Namespace, api_key: str | None, sessions: list[Any]) -> DrillReport:
    """The fuzz drill (no stack needed)."""
    from clients.drill.fuzz import run_fuzz

    return run_fuzz(args.inputs, seed=args.seed)


def _drill_episode(args: argparse.Namespace, api_key: str | None, sessions: list[Any]) -> DrillReport:
    """The episode drill, through the harness's session."""
    from clients.drill.episode import run_episode_drill

    return run_episode_drill(
        _harness_session(args, sessions),
        args.router,
        service=args.service,
        agent=args.agent or "route-mpc",
        signal_name=args.signal,
        restart_budget_s=args.restart_budget,
        tls_dir=args.tls_dir,
        pid=args.pid,
    )


def _drill_twin(args: argparse.Namespace, api_key: str | None, sessions: list[Any]) -> DrillReport:
    """The twin-evaluation drill (two ``dgp eval`` processes on ``--router``)."""
    from clients.drill.twin import run_twin_evals

    return run_twin_evals(args.router, agent=args.agent or "route-mpc", tls_dir=args.tls_dir)


def _drill_router(args: argparse.Namespace, api_key: str | None, sessions: list[Any]) -> DrillReport:
    """The router-restart drill, through the harness's session (it reconnects by itself)."""
    from clients.drill.router import run_router_restart

    session = _harness_session(args, sessions)
    return run_router_restart(session, args.router, pid=args.router_pid, restart_budget_s=args.restart_budget)


def _drill_load(args: argparse.Namespace, api_key: str | None, sessions: list[Any]) -> DrillReport:
    """The load drill (HTTP clients on ``--gateway`` during an eval)."""
    from clients.drill.load import run_load

    return run_load(
        args.router,
        args.gateway,
        api_key=api_key,
        agent=args.agent or "dgp",
        concurrency=args.clients,
        num_goals=args.num_goals,
        tls_dir=args.tls_dir,
    )


def _drill_schema(args: argparse.Namespace, api_key: str | None, sessions: list[Any]) -> DrillReport:
    """The schema drill on ``--gateway``."""
    from clients.drill.schema import run_schema

    return run_schema(args.gateway, api_key=api_key, max_examples=args.examples, seed=args.seed)


def _drill_bombs(args: argparse.Namespace, api_key: str | None, sessions: list[Any]) -> DrillReport:
    """The bombs drill, through the harness's session (and on ``--gateway`` when given)."""
    session = _harness_session(args, sessions)
    from clients.drill.bombs import run_bombs

    return run_bombs(session, gateway_url=args.gateway, api_key=api_key)


def _drill_stop(args: argparse.Namespace, api_key: str | None, sessions: list[Any]) -> DrillReport:
    """The SIGSTOP / SIGCONT drill of ``--service``, through the harness's session."""
    session = _harness_session(args, sessions)
    from clients.drill.liveness import run_stop

    return run_stop(session, args.service, pid=args.pid, hold_s=args.hold)


def _drill_kill(args: argparse.Namespace, api_key: str | None, sessions: list[Any]) -> DrillReport:
    """The SIGKILL drill of ``--service``, through the harness's session."""
    session = _harness_session(args, sessions)
    from clients.drill.liveness import run_kill

    return run_kill(session, args.service, pid=args.pid, restart_budget_s=args.restart_budget)


def _drill_spoof(args: argparse.Namespace, api_key: str | None, sessions: list[Any]) -> DrillReport:
    """The spoof drill: a second session with the drill's certificate publishes, the harness's watches."""
    session = _harness_session(args, sessions)
    from clients.drill.spoof import run_spoof

    spoofer = _open(args.router, args.tls_dir, "drill")
    sessions.append(spoofer)
    return run_spoof(
        session,
        spoofer,
        plain_connect=(lambda: _plain_connects(args.router)) if args.tls_dir else None,
    )


_RUNNERS: dict[str, Callable[[argparse.Namespace, str | None, list[Any]], DrillReport]] = {
    "fuzz": _drill_fuzz,
    "bombs": _drill_bombs,
    "stop": _drill_stop,
    "kill": _drill_kill,
    "spoof": _drill_spoof,
    "schema": _drill_schema,
    "episode": _drill_episode,
    "twin": _drill_twin,
    "router": _drill_router,
    "load": _drill_load,
}
"""``{drill name: runner(args, api key, open sessions) -> report}`` (``all`` is expanded by :func:`_drill_names`)."""


if __name__ == "__main__":
    sys.exit(main())
