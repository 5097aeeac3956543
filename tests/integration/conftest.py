"""Fixtures that run the real thing: ``dgp serve router`` and services as OS processes.

* ``router_endpoint`` (session): a router on a free localhost port.
* ``zclient``: a zenoh client session connected to it (closed after the test).
* ``mpc_service`` (module): ``dgp serve mpc`` connected to the router, ready (liveliness
  token seen) before the tests run.
* :func:`start_process` / :func:`stop_process`: for tests that manage their own processes.

Every process writes its output to a log file; a readiness failure shows its tail.
"""

from __future__ import annotations

import contextlib
import os
import queue
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from services.runtime import bus
from services.runtime.liveliness import alive_instances, wait_alive
from services.runtime.settings import env_prefix

READY_TIMEOUT_S = float(os.environ.get("DGP_TEST_READY_TIMEOUT_S", "180"))
"""How long a service may take to warm up (a cold numba cache compiles the solver: ~15-60 s)."""


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def port_open(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return True
    except OSError:
        return False


def tail(path: Path, n: int = 40) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return "<no log>"


def start_process(args: list[str], log_path: Path, env: dict[str, str] | None = None) -> subprocess.Popen:
    """Start ``python -m clients.cli <args>`` in its own process group, output to ``log_path``."""
    full_env = {**os.environ, **(env or {}), "PYTHONUNBUFFERED": "1"}
    log = log_path.open("wb")
    try:
        return subprocess.Popen(
            [sys.executable, "-m", "clients.cli", *args],
            stdout=log,
            stderr=subprocess.STDOUT,
            env=full_env,
            start_new_session=True,
        )
    finally:
        log.close()


def stop_process(proc: subprocess.Popen, timeout_s: float = 15.0) -> int:
    """SIGTERM, then SIGKILL its whole process group after ``timeout_s``; returns the exit status."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
    with contextlib.suppress(ProcessLookupError, PermissionError):  # leftovers (e.g. a supervisor's children)
        os.killpg(proc.pid, signal.SIGKILL)
    return proc.returncode


def wait_gone(session, service: str, instance: str, timeout_s: float = 10.0, poll_s: float = 0.1) -> bool:
    """Wait until the liveliness token of ``instance`` of ``service`` has gone; ``False`` on timeout."""
    deadline = time.monotonic() + timeout_s
    while (service, instance) in alive_instances(session, service, timeout_s=0.5):
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll_s)
    return True


def publish_until(session, key: str, payload: bytes, q: queue.Queue, accept: Callable[[object], bool]):
    """Publish ``payload`` every 0.1 s (the subscription needs a moment to propagate) until a
    message satisfying ``accept`` arrives on ``q``; fail after 15 s."""
    deadline = time.monotonic() + 15.0
    while time.monotonic() < deadline:
        session.put(key, payload)
        try:
            while True:
                msg = q.get(timeout=0.1)
                if accept(msg):
                    return msg
        except queue.Empty:
            continue
    pytest.fail(f"nothing acceptable arrived after publishing on {key}")


def client_settings(endpoint: str):
    from services.runtime.settings import load_settings

    return load_settings("test-client", zenoh_connect=[endpoint], instance_id="test")


def start_router(endpoint: str, port: int, log_path: Path, *extra: str) -> subprocess.Popen:
    """``dgp serve router --listen endpoint [extra]``, returned once ``port`` accepts connections."""
    proc = start_process(["serve", "router", "--listen", endpoint, *extra], log_path)
    deadline = time.monotonic() + 20.0
    while not port_open(port):
        if proc.poll() is not None or time.monotonic() > deadline:
            stop_process(proc)
            pytest.fail(f"router did not listen on {endpoint}:\n{tail(log_path)}")
        time.sleep(0.05)
    return proc


@pytest.fixture(scope="session")
def router_endpoint(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    proc = start_router(endpoint, port, tmp_path_factory.mktemp("router") / "router.log")
    yield endpoint
    stop_process(proc)


@pytest.fixture
def zclient(router_endpoint: str) -> Iterator[object]:
    session = bus.open_session(client_settings(router_endpoint))
    try:
        yield session
    finally:
        session.close()


def start_service(
    name: str, endpoint: str, log_path: Path, instance: str, extra_env: dict[str, str] | None = None
) -> subprocess.Popen:
    """Start ``dgp serve <name>`` connected to ``endpoint`` and wait for its liveliness token."""
    prefix = env_prefix(name)
    env = {f"{prefix}ZENOH_CONNECT": endpoint, f"{prefix}INSTANCE_ID": instance, **(extra_env or {})}
    proc = start_process(["serve", name], log_path, env)
    session = bus.open_session(client_settings(endpoint))
    try:
        deadline = time.monotonic() + READY_TIMEOUT_S
        while not wait_alive(session, name, instance, timeout_s=1.0):
            if proc.poll() is not None or time.monotonic() > deadline:
                stop_process(proc)
                pytest.fail(f"{name} did not become alive (status {proc.returncode}):\n{tail(log_path)}")
    finally:
        session.close()
    return proc


@pytest.fixture(scope="module")
def mpc_service(router_endpoint: str, tmp_path_factory: pytest.TempPathFactory) -> Iterator[subprocess.Popen]:
    log_path = tmp_path_factory.mktemp("mpc") / "mpc.log"
    proc = start_service("mpc", router_endpoint, log_path, instance=f"it-{os.getpid()}")
    yield proc
    assert proc.poll() is None, f"mpc died during the tests:\n{tail(log_path)}"
    stop_process(proc)


def wait_for(predicate, timeout_s: float, what: str, log_path) -> None:
    """Poll ``predicate`` every 0.1 s; fail the test with the tail of ``log_path`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}:\n{tail(log_path)}")
        time.sleep(0.1)
