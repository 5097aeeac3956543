"""``dgp up``: the local stack as supervised processes.

Starts a zenoh router (``dgp serve router``; skipped with ``--router ENDPOINT``, which connects
the services to an existing one), then every default service whose module exists (perception,
goal-flow, mpc, gateway; or the ``--services`` list), each as ``python -m clients.cli serve
<name>`` with ``DGP_<NAME>_ZENOH_CONNECT`` pointing at the router: the same commands compose
runs. The opt-in services (``cil``, the conditional-imitation baseline) start only when named
in ``--services``: cil publishes controls for the vehicle, as the mpc does. A child that exits
is restarted after a back-off (1 s doubling to 30 s, reset once it has run for 30 s) unless
``--no-restart``. ``--replicas perception=2`` runs two perception instances in one replica
group: they share the vehicles, and when one dies the other takes its vehicles over until it is
restarted (:mod:`services.runtime.partition`). Liveliness tokens are watched and printed, so the status
lines say when each service is *ready*, not just started. A child that was ready and has had no
liveliness token for ``--unresponsive-restart`` seconds (15 by default) while its process still
runs (stopped, frozen, or stuck where its own watchdog cannot end it) is killed and restarted
like a child that exited. ``--secure`` runs the secured bus (:mod:`services.runtime.security`):
certificates in ``--certs`` (made there when missing), the router on ``tls/localhost:7447`` with
mTLS and the access-control list, every service with its role's certificate. SIGINT/SIGTERM stop
the services (SIGTERM, then SIGKILL after ``--stop-timeout``), then the router.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from services.runtime.service_names import SERVICES
from services.runtime.settings import DEFAULT_ROUTER_ENDPOINT, env_prefix

__all__ = [
    "ALL_SERVICES",
    "OPT_IN_SERVICES",
    "default_services",
    "Child",
    "Supervisor",
    "main",
    "tcp_address",
    "wait_for_port",
]

log = logging.getLogger("dgp.up")

ALL_SERVICES = SERVICES
"""Services in start order (:data:`services.runtime.service_names.SERVICES`; consumers of a stream
after its producers do not matter: all latest-only)."""
OPT_IN_SERVICES = ("cil",)
"""Services ``dgp up`` starts only when named in ``--services``: ``cil`` publishes ``CONTROL`` for
the vehicle like ``mpc`` does, and two services must not both drive one vehicle."""

BACKOFF_INITIAL_S = 1.0
BACKOFF_MAX_S = 30.0
STABLE_AFTER_S = 30.0


def default_services() -> list[str]:
    """What ``dgp up`` starts without ``--services``: :data:`ALL_SERVICES` less
    :data:`OPT_IN_SERVICES`."""
    return [name for name in ALL_SERVICES if name not in OPT_IN_SERVICES]


def tcp_address(endpoint: str) -> tuple[str, int] | None:
    """``tcp/host:port`` or ``tls/host:port`` -> ``(host, port)``; ``None`` for other protocols."""
    if not endpoint.startswith(("tcp/", "tls/")):
        return None
    host, _, port = endpoint[4:].rpartition(":")
    host = host.strip("[]")
    if host in ("0.0.0.0", "::", ""):
        host = "127.0.0.1"
    return host, int(port)


def wait_for_port(endpoint: str, timeout_s: float = 10.0) -> bool:
    """Wait until a TCP endpoint accepts connections (non-TCP endpoints: return at once)."""
    address = tcp_address(endpoint)
    if address is None:
        return True
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with socket.create_connection(address, timeout=0.5):
                return True
        except OSError:
            time.sleep(0.1)
    return False


SECURE_ROUTER_ENDPOINT = "tls/localhost:7447"
"""Where ``dgp up --secure`` lets the router listen (TLS certificates name ``localhost``)."""


@dataclass
class Child:
    """One supervised process.

    Attributes:
        name: ``"router"`` or a service name.
        argv: command line.
        env: environment.
        proc: the running process, if any.
        restarts: how many times it was restarted.
        backoff_s: delay before the next restart [s].
        next_start: monotonic time of the next (re)start, ``None`` when running or given up.
    """

    name: str
    argv: list[str]
    env: dict[str, str]
    proc: subprocess.Popen | None = None
    started_at: float = 0.0
    restarts: int = 0
    backoff_s: float = BACKOFF_INITIAL_S
    next_start: float | None = 0.0
    ready: set[str] = field(default_factory=set)
    gone_since: float | None = None
    """Monotonic time this running child's last token vanished; ``None`` while it has one (or
    has not declared one yet since it started)."""
    label: str = ""
    """The name in status lines (``perception-1`` for a replica); empty: ``name``."""

    @property
    def shown(self) -> str:
        return self.label or self.name

    def start(self) -> None:
        # Same process group as the supervisor: Ctrl-C in a terminal reaches every child, and
        # killing the supervisor's group cleans everything up.
        self.proc = subprocess.Popen(self.argv, env=self.env)
        self.started_at = time.monotonic()
        self.next_start = None
        self.ready = set()
        self.gone_since = None

    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout_s: float) -> int | None:
        """SIGTERM, then SIGKILL after ``timeout_s``; returns the exit status."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop within %.0f s; killing it", self.name, timeout_s)
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode


class Supervisor:
    """Start, watch, restart and stop the router and services (see the module docstring)."""

    def __init__(
        self,
        services: Sequence[str],
        *,
        router: str | None = None,
        listen: str = DEFAULT_ROUTER_ENDPOINT,
        restart: bool = True,
        stop_timeout_s: float = 10.0,
        out=None,
        replicas: dict[str, int] | None = None,
        unresponsive_restart_s: float = 15.0,
        tls_dir: str | os.PathLike[str] | None = None,
        parent_pid: int | None = None,
    ) -> None:
        self.endpoint = router or listen
        self.parent_pid = parent_pid
        self.tls_dir = None if tls_dir is None else str(tls_dir)
        self.restart = restart
        self.unresponsive_restart_s = unresponsive_restart_s
        self.stop_timeout_s = stop_timeout_s
        self.out = out or sys.stdout
        self.stop_event = threading.Event()
        python = sys.executable
        base_env = dict(os.environ)
        # Several services share few cores: OpenMP threads that busy-wait between torch ops
        # starve the other processes (measured ~30x slower perception on 2 busy cores).
        base_env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
        self.router: Child | None = None
        if router is None:
            env = dict(base_env)
            env[env_prefix("router") + "ZENOH_LISTEN"] = listen
            argv = [python, "-m", "clients.cli", "serve", "router"]
            if self.tls_dir is not None:
                argv += ["--tls-dir", self.tls_dir]
            self.router = Child("router", argv, env)
        self.services: list[Child] = []
        replicas = replicas or {}
        for name in services:
            count = replicas.get(name, 1)
            for index in range(count):
                env = dict(base_env)
                prefix = env_prefix(name)
                env[prefix + "ZENOH_CONNECT"] = self.endpoint
                if self.tls_dir is not None:
                    env[prefix + "TLS_DIR"] = self.tls_dir
                if count > 1:  # one replica group: the instances share the vehicles
                    env[prefix + "REPLICA_GROUP"] = env.get(prefix + "REPLICA_GROUP", "up")
                    env[prefix + "INSTANCE_ID"] = f"{name}-{index}"
                    port = int(env.get(prefix + "METRICS_PORT", "0") or 0)
                    if port:  # every replica its own exporter port
                        env[prefix + "METRICS_PORT"] = str(port + index)
                child = Child(name, [python, "-m", "clients.cli", "serve", name], env)
                child.label = f"{name}-{index}" if count > 1 else name
                self.services.append(child)
        self._watch_session = None
        self._watcher = None

    def say(self, text: str) -> None:
        """Print one status line."""
        print(f"[dgp up] {text}", file=self.out, flush=True)

    # ----------------------------------------------------------------- lifecycle

    def _start(self, child: Child) -> None:
        child.start()
        assert child.proc is not None
        again = f" (restart {child.restarts})" if child.restarts else ""
        self.say(f"{child.shown}: started, pid {child.proc.pid}{again}")

    def _watch_liveliness(self) -> None:
        """Print when a service declares or loses its liveliness token (best effort)."""
        import zenoh

        from services.runtime.bus import BusError, zenoh_config
        from services.runtime.liveliness import watch_alive

        try:
            self._watch_session = zenoh.open(
                zenoh_config(
                    mode="client",
                    connect=[self.endpoint],
                    connect_timeout_s=5.0,
                    tls_dir=self.tls_dir,
                    tls_role="supervisor",
                )
            )
        except (BusError, zenoh.ZError) as exc:
            self.say(f"cannot watch liveliness on {self.endpoint}: {exc}")
            return
        by_name = {c.name: c for c in self.services}
        by_label = {c.shown: c for c in self.services}

        def on_change(service: str, instance: str, alive: bool) -> None:
            child = by_label.get(instance) or by_name.get(service)
            if child is not None:
                if alive:
                    child.ready.add(instance)
                    child.gone_since = None
                elif instance in child.ready:  # not a late "gone" of a process already replaced
                    child.ready.discard(instance)
                    if not child.ready:
                        child.gone_since = time.monotonic()
            self.say(f"{service}: {'ready' if alive else 'gone'} (instance {instance})")

        self._watcher = watch_alive(self._watch_session, on_change)

    def run(self) -> int:
        """Start everything and supervise until :attr:`stop_event` is set; returns the exit status."""
        try:
            if self.router is not None:
                self._start(self.router)
                if not wait_for_port(self.endpoint, 15.0) or not self.router.running():
                    self.say(f"router did not come up on {self.endpoint}")
                    return 1
            elif not wait_for_port(self.endpoint, 5.0):
                self.say(f"no router reachable at {self.endpoint}")
                return 1
            self.say(f"router: {self.endpoint}")
            self._watch_liveliness()
            for child in self.services:
                self._start(child)
            self.say(
                f"supervising {', '.join(c.shown for c in self.services) or 'no services'}; Ctrl-C stops"
            )
            while not self.stop_event.wait(0.2):
                if self.parent_pid is not None and not _alive(self.parent_pid):
                    self.say(f"parent process {self.parent_pid} is gone; stopping")
                    break
                for child in ([self.router] if self.router else []) + self.services:
                    self._check(child)
            return 0
        finally:
            self.shutdown()

    def _check(self, child: Child) -> None:
        now = time.monotonic()
        if child.running():
            gone = child.gone_since
            limit = self.unresponsive_restart_s
            if not (limit > 0 and gone is not None and now - gone > limit and child.proc is not None):
                if now - child.started_at > STABLE_AFTER_S:
                    child.backoff_s = BACKOFF_INITIAL_S
                return
            self.say(
                f"{child.shown}: no liveliness token for {now - gone:.0f} s while running "
                "(stopped or stuck); killing it"
            )
            child.gone_since = None
            child.proc.kill()
            child.proc.wait()  # exited now: restarted below like any child that exits
        if child.next_start is None and child.proc is not None:  # it just exited
            code = child.proc.returncode
            child.ready.clear()
            if not self.restart:
                self.say(f"{child.shown}: exited with status {code}; not restarting (--no-restart)")
                child.proc = None
                child.next_start = float("inf")
                return
            self.say(f"{child.shown}: exited with status {code}; restarting in {child.backoff_s:.0f} s")
            child.next_start = now + child.backoff_s
            child.backoff_s = min(child.backoff_s * 2.0, BACKOFF_MAX_S)
            child.proc = None
        if child.next_start is not None and now >= child.next_start and not self.stop_event.is_set():
            child.restarts += 1
            self._start(child)

    def shutdown(self) -> None:
        """Stop services (in reverse start order), then the router; idempotent."""
        for child in reversed(self.services):
            if child.running():
                self.say(f"{child.shown}: stopping")
            code = child.stop(self.stop_timeout_s)
            if code is not None:
                self.say(f"{child.shown}: stopped (status {code})")
            child.proc = None
        if self._watcher is not None:
            self._watcher.undeclare()
            self._watcher = None
        if self._watch_session is not None:
            self._watch_session.close()
            self._watch_session = None
        if self.router is not None and self.router.proc is not None:
            code = self.router.stop(self.stop_timeout_s)
            self.say(f"router: stopped (status {code})")
            self.router.proc = None


def _add_secure_options(parser: argparse.ArgumentParser) -> None:
    """Add ``--secure`` and ``--certs`` to ``parser``."""
    parser.add_argument(
        "--secure",
        action="store_true",
        help="the secured bus: mTLS and the access-control list (services/runtime/security.py), with "
        "the certificates in --certs (made there if missing); the router listens on "
        "tls/localhost:7447 unless --listen says otherwise",
    )
    parser.add_argument(
        "--certs",
        type=Path,
        default=None,
        metavar="DIR",
        help="certificate folder for --secure (default ~/.config/dgp/certs)",
    )


def _add_restart_options(parser: argparse.ArgumentParser) -> None:
    """Add ``--no-restart``, ``--unresponsive-restart`` [s] and ``--stop-timeout`` [s] to ``parser``."""
    parser.add_argument("--no-restart", action="store_true", help="do not restart services that exit")
    parser.add_argument(
        "--unresponsive-restart",
        type=float,
        default=15.0,
        metavar="S",
        help="kill and restart a service whose liveliness token has been gone this long while its "
        "process still runs (stopped or stuck); 0 = never (default 15)",
    )
    parser.add_argument(
        "--stop-timeout",
        type=float,
        default=10.0,
        help="seconds between SIGTERM and SIGKILL on stop (default 10)",
    )


def _alive(pid: int) -> bool:
    """Whether process ``pid`` exists (a zombie counts as gone)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as stat:
            return stat.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return True


def _parser() -> argparse.ArgumentParser:
    """The command line of ``dgp up``."""
    parser = argparse.ArgumentParser(
        prog="dgp up",
        description=__doc__.split("\n\n")[1].replace("\n", " ").replace("``", "").replace("*", ""),
    )
    parser.add_argument(
        "--services",
        default=None,
        help=(
            "comma-separated services to run (default: those that exist of "
            f"{', '.join(s for s in ALL_SERVICES if s not in OPT_IN_SERVICES)}; "
            f"{', '.join(OPT_IN_SERVICES)} only when named here)"
        ),
    )
    parser.add_argument(
        "--router",
        metavar="ENDPOINT",
        default=None,
        help="use the zenoh router at ENDPOINT instead of starting one",
    )
    parser.add_argument(
        "--listen",
        metavar="ENDPOINT",
        default=None,
        help=f"where the started router listens (default {DEFAULT_ROUTER_ENDPOINT}; with --secure "
        f"{SECURE_ROUTER_ENDPOINT})",
    )
    parser.add_argument(
        "--replicas",
        metavar="NAME=N",
        nargs="*",
        default=[],
        help="run N instances of a service that share the vehicles (replica group 'up', instance ids "
        "<name>-0 .. <name>-<N-1>), e.g. --replicas perception=2",
    )
    parser.add_argument(
        "--exit-with-parent",
        metavar="PID",
        type=int,
        default=None,
        help="stop everything when process PID is gone (dgp eval passes its own pid, so that a "
        "killed eval leaves no stack behind)",
    )
    _add_secure_options(parser)
    _add_restart_options(parser)
    return parser


def _services(parser: argparse.ArgumentParser, option: str | None) -> list[str]:
    """The services ``--services`` names (default :func:`default_services`); a parser error for unknown ones."""
    if option is None:
        return default_services()
    services = [s.strip() for s in option.split(",") if s.strip()]
    unknown = [s for s in services if s not in ALL_SERVICES]
    if unknown:
        parser.error(f"unknown service(s) {', '.join(unknown)}; choose from {', '.join(ALL_SERVICES)}")
    return services


def _replicas(
    parser: argparse.ArgumentParser, items: Sequence[str], services: Sequence[str]
) -> dict[str, int]:
    """``--replicas NAME=N ...`` as ``{name: N}``; a parser error for a bad item or the gateway."""
    replicas: dict[str, int] = {}
    for item in items:
        name, _, count = item.partition("=")
        if name not in services or not count.isdigit() or int(count) < 1:
            parser.error(f"--replicas {item!r}: expected NAME=N with N >= 1 for a service that runs here")
        if name == "gateway":
            parser.error("--replicas: the gateway listens on one HTTP port; run more behind a proxy instead")
        replicas[name] = int(count)
    return replicas


def _tls_dir(parser: argparse.ArgumentParser, args: argparse.Namespace) -> Path | None:
    """The certificate folder with ``--secure`` (certificates made there when missing), else ``None``."""
    if args.secure:
        from services.runtime.security import default_certs_dir, make_certs, missing_certs

        tls_dir = args.certs or default_certs_dir()
        if missing_certs(tls_dir):
            made = make_certs(tls_dir)
            print(f"[dgp up] made {len(made)} certificate files in {tls_dir} (dgp certs)", flush=True)
        return tls_dir
    if args.certs is not None:
        parser.error("--certs needs --secure")
    return None


def main(argv: list[str] | None = None) -> int:
    """``dgp up``: returns 0 after a clean stop, 1 if the router cannot start, 2 on bad options."""
    parser = _parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")

    services = _services(parser, args.services)
    replicas = _replicas(parser, args.replicas, services)
    tls_dir = _tls_dir(parser, args)
    listen = args.listen or (SECURE_ROUTER_ENDPOINT if args.secure else DEFAULT_ROUTER_ENDPOINT)
    supervisor = Supervisor(
        services,
        router=args.router,
        listen=listen,
        tls_dir=tls_dir,
        restart=not args.no_restart,
        stop_timeout_s=args.stop_timeout,
        replicas=replicas,
        unresponsive_restart_s=args.unresponsive_restart,
        parent_pid=args.exit_with_parent,
    )
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: supervisor.stop_event.set())
    return supervisor.run()


if __name__ == "__main__":
    sys.exit(main())
