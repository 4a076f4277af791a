"""Shared fixtures: a real Zenoh router on a free port and a client session to it.

``router`` starts ``python -m common.router --listen tcp/127.0.0.1:<free port>``
as a child process in its own process group, waits until the port accepts
TCP, and yields the endpoint (``"tcp/127.0.0.1:PORT"``). ``client`` opens a
Zenoh session to it (client mode, multicast scouting off). Both are
module-scoped: one router per test module. At teardown the session is
closed and the router's group gets SIGTERM, then SIGKILL after a grace
period.

``spawn`` is the helper every live test uses to run a service as a child
process the same way (own process group, output to a log file, killed at
teardown by :func:`stop_process`).
"""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from common.launch import free_port
from common.session import make_config, open_session

ROOT = Path(__file__).resolve().parents[1]
ROUTER_READY_S = 20.0  # start-up of a router on two busy cores, with margin
GRACE_S = 5.0  # SIGTERM -> SIGKILL at teardown


def spawn(argv: list[str], log_path: Path, env: dict[str, str] | None = None) -> subprocess.Popen:
    """Run ``python argv...`` from the repository root in its own process group.

    stdout and stderr go to ``log_path`` (a file, never a pipe that could fill up).
    """
    log = open(log_path, "wb")
    try:
        return subprocess.Popen([sys.executable, *argv], cwd=ROOT, stdin=subprocess.DEVNULL, stdout=log,
                                stderr=subprocess.STDOUT, start_new_session=True,
                                env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})})
    finally:
        log.close()  # the child holds its own descriptor


def stop_process(proc: subprocess.Popen, grace_s: float = GRACE_S) -> None:
    """SIGTERM the child's process group, SIGKILL it after ``grace_s``, reap the child."""
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
        try:
            proc.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            pass
    # The child is not reaped before this point while running, so its pid
    # (= the group id) cannot have been reused: the group is still ours.
    if proc.returncode is None:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait()


def wait_for_tcp(port: int, proc: subprocess.Popen, timeout_s: float, log_path: Path) -> None:
    """Block until 127.0.0.1:port accepts a connection; fail if ``proc`` exits first."""
    deadline = time.monotonic() + timeout_s
    while True:
        if proc.poll() is not None:
            raise RuntimeError(f"router exited with {proc.returncode} before listening on {port}:\n"
                               f"{log_path.read_text(errors='replace')[-2000:]}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise TimeoutError(f"router did not listen on port {port} within {timeout_s:.0f} s")
            time.sleep(0.05)


@pytest.fixture(scope="module")
def router(tmp_path_factory):
    """Endpoint ``tcp/127.0.0.1:PORT`` of a freshly started local router."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    log_path = tmp_path_factory.mktemp("router") / "router.log"
    proc = spawn(["-m", "common.router", "--listen", endpoint], log_path)
    try:
        wait_for_tcp(port, proc, ROUTER_READY_S, log_path)
        yield endpoint
    finally:
        stop_process(proc)


@pytest.fixture(scope="module")
def client(router):
    """A Zenoh client session connected to ``router``."""
    session = open_session(make_config("client", [router]), max_wait_s=10.0)
    try:
        yield session
    finally:
        session.close()


def wait_alive(session, key: str, timeout_s: float, proc: subprocess.Popen | None = None,
               log_path: Path | None = None) -> None:
    """Block until a liveliness token matches ``key``; fail early if ``proc`` exits, naming its log."""
    deadline = time.monotonic() + timeout_s
    while not any(r.ok is not None for r in session.liveliness().get(key, timeout=1.0)):
        if proc is not None and proc.poll() is not None:
            tail = log_path.read_text(errors="replace")[-2000:] if log_path else ""
            raise RuntimeError(f"{key}: its process exited with {proc.returncode} before it was alive\n{tail}")
        if time.monotonic() > deadline:
            raise TimeoutError(f"{key}: not alive within {timeout_s:.0f} s")
