"""Build agents by name, with the bus they need.

Remote agents need a zenoh router and the services behind it. Given ``router`` they connect
there; without it :class:`LocalStack` starts ``dgp up`` (router + the needed services) on a
free local port for the duration of the evaluation and stops it afterwards.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator

from clients.harness.agents import Agent, ExpertAgent

__all__ = ["make_agent", "make_agents", "LocalStack", "REMOTE_AGENT_SERVICES"]

REMOTE_AGENT_SERVICES = {
    "route-mpc": ("mpc",),
    "cil": ("perception", "cil"),
    "dgp": ("perception", "goal-flow", "mpc"),
}
"""Services each remote agent needs alive."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LocalStack:
    """``dgp up --services ...`` as a child process on ``tcp/127.0.0.1:<free port>``.

    Use as a context manager; :attr:`endpoint` is the router's endpoint once entered.
    """

    def __init__(self, services: tuple[str, ...], start_timeout_s: float = 90.0) -> None:
        self.services = services
        self.start_timeout_s = start_timeout_s
        self.endpoint = f"tcp/127.0.0.1:{_free_port()}"
        self.process: subprocess.Popen | None = None

    def __enter__(self) -> LocalStack:
        cmd = [
            sys.executable,
            "-m",
            "clients.cli",
            "up",
            "--listen",
            self.endpoint,
            "--services",
            ",".join(self.services),
            "--exit-with-parent",
            str(os.getpid()),
        ]
        self.process = subprocess.Popen(
            cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True
        )
        return self

    def check(self) -> None:
        """Raise with the stack's stderr if it has exited."""
        if self.process is not None and self.process.poll() is not None:
            err = self.process.stderr.read().decode(errors="replace") if self.process.stderr else ""
            raise RuntimeError(f"local stack exited with code {self.process.returncode}:\n{err[-2000:]}")

    def __exit__(self, *exc) -> None:
        if self.process is None or self.process.poll() is not None:
            return
        os.killpg(self.process.pid, signal.SIGINT)
        try:
            self.process.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(self.process.pid, signal.SIGKILL)
            self.process.wait()


def _wait_services(session, services: tuple[str, ...], timeout_s: float, stack: LocalStack | None) -> None:
    """Wait until every one of ``services`` has a liveliness token, checking that the local
    ``stack`` (if any) still runs; ``RuntimeError`` naming the missing ones after ``timeout_s``."""
    from services.runtime.liveliness import alive_instances, wait_alive

    deadline = time.monotonic() + timeout_s
    check = stack.check if stack is not None else None
    for service in services:
        left_s = max(0.0, deadline - time.monotonic())
        if not wait_alive(session, service, timeout_s=left_s, poll_s=0.2, check=check):
            alive = {svc for svc, _ in alive_instances(session, None, timeout_s=0.5)}
            missing = [s for s in services if s not in alive]
            raise RuntimeError(
                f"services not alive after {timeout_s:.0f} s: {', '.join(missing or [service])}"
            )


@contextlib.contextmanager
def make_agent(
    name: str,
    *,
    router: str | None = None,
    deadline_ms: float = 100.0,
    vehicle_id: str = "ego",
    start_timeout_s: float = 90.0,
) -> Iterator[Agent]:
    """The agent called ``name`` (see :data:`clients.harness.eval.AGENTS`), ready to drive."""
    with make_agents(
        name, [vehicle_id], router=router, deadline_ms=deadline_ms, start_timeout_s=start_timeout_s
    ) as (agent,):
        yield agent


@contextlib.contextmanager
def make_agents(
    name: str,
    vehicle_ids: list[str],
    *,
    router: str | None = None,
    deadline_ms: float = 100.0,
    start_timeout_s: float = 90.0,
    tls_dir: str | None = None,
) -> Iterator[list[Agent]]:
    """One agent called ``name`` per vehicle id, sharing one bus session and stack: remote
    agents are vehicles of the same services, each with its own topics (``dgp eval --parallel``).
    ``tls_dir``: the secured bus at ``router`` (the harness connects with the ``harness``
    certificate of that ``dgp certs`` folder)."""
    if len(set(vehicle_ids)) != len(vehicle_ids) or not vehicle_ids:
        raise ValueError(f"need distinct vehicle ids, got {vehicle_ids}")
    if name == "expert":
        agents: list[Agent] = [ExpertAgent() for _ in vehicle_ids]
        try:
            yield agents
        finally:
            for agent in agents:
                agent.close()
        return
    if name not in REMOTE_AGENT_SERVICES:
        raise ValueError(f"unknown agent {name!r}; known: expert, {', '.join(REMOTE_AGENT_SERVICES)}")
    import zenoh

    from clients.harness.remote import CilAgent, PipelineAgent, RouteMpcAgent
    from services.runtime.bus import zenoh_config

    needed = REMOTE_AGENT_SERVICES[name]
    with contextlib.ExitStack() as stack:
        local = None
        if router is None:
            local = stack.enter_context(LocalStack(needed, start_timeout_s))
            router = local.endpoint
        if tls_dir is not None and local is not None:
            raise ValueError("--tls-dir needs --router: the local stack runs on the plain bus")
        session = zenoh.open(
            zenoh_config(
                mode="client",
                connect=[router],
                connect_timeout_s=start_timeout_s,
                tls_dir=tls_dir,
                tls_role="harness",
            )
        )
        stack.callback(session.close)
        _wait_services(session, needed, start_timeout_s, local)
        cls = {"route-mpc": RouteMpcAgent, "cil": CilAgent, "dgp": PipelineAgent}[name]
        agents = []
        for vehicle_id in vehicle_ids:
            agent = cls(session, vehicle_id=vehicle_id, deadline_ms=deadline_ms)
            stack.callback(agent.close)
            agents.append(agent)
        yield agents
