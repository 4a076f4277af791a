"""Shared fixtures: a real Zenoh router on a free port and a client session to it; the test lanes.

Tests live in three lanes, by directory: ``tests/unit`` (marked ``unit``:
pure cores and in-process shells, no router, no processes; ``make test-fast``,
about a minute), ``tests/training`` (marked ``training``: no processes either,
but CPU-heavy: rendered datasets, training smoke runs, the shipped weights on
live frames) and ``tests/live`` (marked ``live``: real routers and service
processes). ``make test`` runs all three.

``router`` starts ``python -m common.router --listen tcp/127.0.0.1:<free port>``
as a child process in its own process group, waits until the port accepts
TCP, and yields the endpoint (``"tcp/127.0.0.1:PORT"``). ``client`` opens a
Zenoh session to it (client mode, multicast scouting off). Both are
module-scoped: one router per test module. At teardown the session is
closed and the router's group gets SIGTERM, then SIGKILL after a grace
period.

``spawn`` is the helper every live test uses to run a service as a child
process the same way (own process group, output to a log file, killed at
teardown by :func:`stop_process`). These are thin wrappers over
:mod:`common.supervisor`, which the launcher uses too; a child started here
also gets SIGTERM if pytest itself is killed.
"""
from __future__ import annotations

import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import pytest

from common import supervisor
from common.launch import free_port
from common.session import make_config, open_session

ROOT = Path(__file__).resolve().parents[1]
LANES = ("unit", "training", "live")
SLOWEST_FIRST = ("live", "training", "unit")  # lanes by the time per file (make test's order)
ROUTER_READY_S = 20.0  # start-up of a router on two busy cores, with margin
GRACE_S = 5.0  # SIGTERM -> SIGKILL at teardown
SLOWEST_FILES = 12  # the run's summary names the files that took longest: where a shorter suite would start


def spawn(argv: list[str], log_path: Path, env: dict[str, str] | None = None) -> subprocess.Popen:
    """Run ``python argv...`` from the repository root in its own process group.

    stdout and stderr go to ``log_path`` (a file, never a pipe that could fill up).
    """
    return supervisor.start_child([sys.executable, *argv], cwd=ROOT, env=env, log_path=log_path).popen


def stop_process(proc: subprocess.Popen, grace_s: float = GRACE_S) -> None:
    """SIGTERM the child's process group, SIGKILL it after ``grace_s``, reap the child."""
    supervisor.Child(proc, _name(proc)).stop(grace_s)


def wait_for_tcp(port: int, proc: subprocess.Popen, timeout_s: float, log_path: Path) -> None:
    """Block until 127.0.0.1:port accepts a connection; fail if ``proc`` exits first, with its log."""
    supervisor.wait_for_tcp(port, supervisor.Child(proc, _name(proc)), timeout_s, detail=lambda: _tail(log_path),
                            period_s=0.05)


def wait_alive(session, key: str, timeout_s: float, proc: subprocess.Popen | None = None,
               log_path: Path | None = None) -> None:
    """Block until a liveliness token matches ``key``; fail early if ``proc`` exits, naming its log."""
    child = supervisor.Child(proc, _name(proc)) if proc is not None else None
    supervisor.wait_alive(session, key, timeout_s, child, detail=lambda: _tail(log_path))


def _name(proc: subprocess.Popen) -> str:
    """What a child runs, for errors: the module of ``python -m MODULE``."""
    args = [str(a) for a in proc.args]
    return args[args.index("-m") + 1] if "-m" in args[:-1] else Path(args[-1]).name


def _tail(log_path: Path | None) -> str:
    return log_path.read_text(errors="replace")[-2000:] if log_path is not None and log_path.exists() else ""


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


class Lines:
    """A log sink (``sink(name, line)``) that keeps every line, for the assertions."""

    def __init__(self):
        self.lines: list[tuple[str, str]] = []
        self._lock = threading.Lock()

    def __call__(self, name: str, line: str) -> None:
        with self._lock:
            self.lines.append((name, line))

    def of(self, name: str) -> list[str]:
        with self._lock:
            return [line for n, line in self.lines if n == name]

    def wait_for(self, line: str, timeout_s: float = 15.0) -> None:
        """Block until some process said exactly ``line``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                if any(text == line for _, text in self.lines):
                    return
            time.sleep(0.02)
        raise AssertionError(f"{line!r} not seen; got {self.lines}")


def pytest_collection_modifyitems(config, items) -> None:
    """Mark every test with its lane, from the directory it lives in; order the lanes slowest first.

    With ``make test``'s two workers (``--dist loadfile --no-loadscope-reorder``) files go to whichever worker is
    free in this order: the live lane's few long files first, the unit lane's many short ones last, so neither
    worker waits alone at the end on a long file (longest first, the classic list-scheduling rule)."""
    lanes = {item: Path(item.fspath).resolve().parent.name for item in items}
    for item, lane in lanes.items():
        if lane in LANES:
            item.add_marker(getattr(pytest.mark, lane))
    rank = {lane: i for i, lane in enumerate(SLOWEST_FIRST)}
    items.sort(key=lambda item: rank.get(lanes[item], len(rank)))  # stable: a file's tests keep their order


def pytest_terminal_summary(terminalreporter) -> None:
    """The files that took longest (seconds of their tests' set-up, call and teardown) and, with xdist, each
    worker's total: a file runs whole on one worker, so these say how well the two were kept busy."""
    files, workers = Counter(), Counter()
    for reports in terminalreporter.stats.values():
        for r in reports:
            if not hasattr(r, "duration") or not hasattr(r, "when"):
                continue  # warnings and collection reports
            files[r.nodeid.split("::")[0]] += r.duration
            workers[getattr(getattr(getattr(r, "node", None), "gateway", None), "id", "main")] += r.duration
    if len(files) < 2:
        return
    terminalreporter.write_sep("=", f"slowest {min(SLOWEST_FILES, len(files))} files")
    for name, seconds in files.most_common(SLOWEST_FILES):
        terminalreporter.write_line(f"{seconds:8.1f}s {name}")
    if len(workers) > 1:
        terminalreporter.write_line("per worker: " + ", ".join(f"{w} {s:.0f}s" for w, s in sorted(workers.items())))


@pytest.fixture(autouse=True)
def no_processes_outside_live(request, monkeypatch):
    """In the unit and training lanes a test that starts a process fails at once (it belongs in tests/live);
    Zenoh peer sessions inside the test process are allowed (tests/unit/test_shells.py)."""
    if Path(request.node.fspath).resolve().parent.name not in ("unit", "training"):
        return

    def refuse(self, args, *a, **kw):
        raise AssertionError(f"a {request.node.nodeid} test started a process ({args!r}): it belongs in tests/live")
    monkeypatch.setattr(subprocess.Popen, "__init__", refuse)
