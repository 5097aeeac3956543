"""Router drill: SIGKILL the zenoh router under a running stack and time the recovery.

The router is the one process every message passes through. The drill lists the services alive
on it, SIGKILLs the router's process (found as the process of this machine that listens on the
endpoint's TCP port, or ``pid``), and then times:

* until a router accepts connections on the endpoint again, once the port was seen closed
  (``dgp up`` restarts its router child after a 1 s back-off; compose's ``restart:`` policy
  does the same);
* until every service instance that was alive before has its liveliness token back (zenoh client
  sessions reconnect to the endpoint by themselves, so the same instances return; a service that
  was restarted instead comes back under a new instance id, which also counts);
* until a real request is answered again: an mpc ``plan`` query with a valid goal set (the
  drill's own session reconnects as well).

Claims: the router is back within ``restart_budget_s``, every service is back within it, and a
request is answered after it. The figures are the three times.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path
from typing import Any

from clients.drill.report import DrillReport

__all__ = ["listening_pid", "run_router_restart"]


def _listening_inodes(port: int) -> set[str]:
    """Socket inodes of the TCP sockets of this machine listening on ``port`` (IPv4 and IPv6)."""
    inodes: set[str] = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            local, state, inode = fields[1], fields[3], fields[9]
            if state == "0A" and int(local.rsplit(":", 1)[1], 16) == port:  # 0A: LISTEN
                inodes.add(inode)
    return inodes


def listening_pid(port: int) -> int:
    """The process id of this machine's process that listens on TCP ``port`` (Linux ``/proc``).

    Raises:
        LookupError: nothing listens there, or the socket belongs to a process this user cannot
            inspect (pass ``--pid``).
    """
    inodes = _listening_inodes(port)
    if not inodes:
        raise LookupError(f"nothing listens on TCP port {port} on this machine")
    targets = {f"socket:[{i}]" for i in inodes}
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            fds = list((proc / "fd").iterdir())
        except OSError:  # gone, or not ours to inspect
            continue
        for fd in fds:
            try:
                if os.readlink(fd) in targets:
                    return int(proc.name)
            except OSError:  # that descriptor was closed meanwhile: only it is skipped
                continue
    raise LookupError(f"the process listening on TCP port {port} is not visible to this user; pass --pid")


def _wait_until(predicate: Any, since: float, timeout_s: float, poll_s: float = 0.2) -> float | None:
    """Seconds from ``since`` until ``predicate()`` first held; None if not within ``timeout_s``."""
    while True:
        if predicate():
            return time.monotonic() - since
        if time.monotonic() - since > timeout_s:
            return None
        time.sleep(poll_s)


def _plan_answered(session: Any) -> bool:
    """Whether the mpc answers a ``plan`` query with a valid goal set now (2 s timeout)."""
    from clients.drill.samples import valid_messages
    from services.runtime.topics import RPC

    payload = valid_messages()["GoalSet"].SerializeToString()
    replies = session.get(RPC("mpc").key, payload=payload, timeout=2.0)
    return any(r.ok is not None for r in replies)


def run_router_restart(
    session: Any,
    router: str,
    *,
    pid: int | None = None,
    restart_budget_s: float = 30.0,
) -> DrillReport:
    """Run the drill (module docstring) on the stack at ``router`` through ``session``."""
    from services.runtime.liveliness import alive_instances
    from services.runtime.supervisor import tcp_address, wait_for_port

    report = DrillReport("router restart")
    before = alive_instances(session, timeout_s=1.0)
    if not before:
        raise LookupError(f"no service is alive on the router at {router}")
    if pid is None:
        address = tcp_address(router)
        if address is None:
            raise LookupError(f"the router endpoint {router!r} is not tcp/... or tls/...: pass --router-pid")
        pid = listening_pid(address[1])
    services = sorted({svc for svc, _ in before})
    t0 = time.monotonic()
    os.kill(pid, signal.SIGKILL)
    report.tried.append(f"SIGKILL of the router at {router} (pid {pid}) under {', '.join(services)}")
    # the dying process may still accept for a moment: first see the port closed, then open again
    router_down = _wait_until(lambda: not wait_for_port(router, 0.05), t0, 5.0, poll_s=0.02)
    router_back = None
    if router_down is not None:
        router_back = _wait_until(lambda: wait_for_port(router, 0.5), t0, restart_budget_s)

    def all_back() -> bool:
        now = {svc for svc, _ in alive_instances(session, timeout_s=0.5)}
        return all(svc in now for svc in services)

    services_back = _wait_until(all_back, t0, restart_budget_s, poll_s=0.3)
    after = alive_instances(session, timeout_s=1.0)
    same = sorted(set(before) & set(after))
    answered = None
    if "mpc" in services:
        answered = _wait_until(lambda: _plan_answered(session), t0, restart_budget_s + 10.0, poll_s=0.3)
    report.figures.update(
        {
            "router_down_after_s": None if router_down is None else round(router_down, 2),
            "router_back_after_s": None if router_back is None else round(router_back, 2),
            "services_back_after_s": None if services_back is None else round(services_back, 2),
            "plan_answered_after_s": None if answered is None else round(answered, 2),
            "instances_before": [f"{s}/{i}" for s, i in before],
            "instances_after": [f"{s}/{i}" for s, i in after],
            "reconnected_same_instances": len(same),
        }
    )
    report.check(
        f"a router accepts connections on the endpoint again within {restart_budget_s:g} s "
        "(needs a supervisor: dgp up or compose)",
        router_back is not None,
        "never closed within 5 s of the kill"
        if router_down is None
        else (
            "not back"
            if router_back is None
            else f"closed after {router_down:.2f} s, back after {router_back:.2f} s"
        ),
    )
    report.check(
        f"every service ({', '.join(services)}) is alive on it again within {restart_budget_s:g} s",
        services_back is not None,
        "not all back: " + ", ".join(f"{s}/{i}" for s, i in after)
        if services_back is None
        else f"all back after {services_back:.2f} s ({len(same)} of {len(before)} the same instances)",
    )
    if "mpc" in services:
        report.tried.append("an mpc plan query with a valid goal set after the restart")
        report.check(
            "the mpc answers a plan query again",
            answered is not None,
            "no answer" if answered is None else f"answered {answered:.2f} s after the kill",
        )
    return report
