"""Child processes that never outlive their parent: start, stop, restart, wait.

One place for what the launcher (:mod:`common.launch`), the trials harness
(through :class:`common.launch.Stack`) and the tests (``tests/conftest.py``)
do with processes:

- :func:`start_child` runs a command in its own process group (signals reach
  whatever it spawns), output to a sink line by line or to a log file, with
  ``PYTHONUNBUFFERED=1`` over the caller's environment. Through
  ``common/pdeathsig_exec.py`` it gets SIGTERM when the thread that started it
  ends, so a ``kill -9`` of the parent leaves no orphan. That is Linux's
  parent-death signal, armed in the fresh child rather than in ``preexec_fn``
  (unsafe in a threaded parent).
- :class:`Child` stops a child with SIGTERM to its group, SIGKILL after a
  grace, and clears its group before reaping it.
- :class:`Supervisor` runs a set of :class:`ProcessSpec` from one long-lived
  monitor thread and restarts each per its :class:`RestartPolicy`.
- :func:`wait_for_tcp` and :func:`wait_alive` block until a port listens or
  a liveliness token is there, failing early when the child died.
"""
from __future__ import annotations

import errno
import logging
import os
import select
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Mapping, TextIO

log = logging.getLogger("launch.supervisor")

LOCALHOST = "127.0.0.1"
PDEATHSIG_EXEC = Path(__file__).with_name("pdeathsig_exec.py")

GRACE_S = 5.0              # SIGTERM -> SIGKILL, s
BACKOFF_S = 0.5            # first restart delay, s; doubles per recent restart
BACKOFF_MAX_S = 8.0        # longest restart delay, s
RESTART_WINDOW_S = 60.0    # window over which restarts are counted, s
MAX_RESTARTS = 5           # restarts per window before a process is left down
READY_S = 20.0             # how long the first process may take to accept TCP, s
POLL_S = 0.1               # supervision period, s
ARMED_S = 30.0             # longest wait for the wrapper to arm the parent-death signal, s

POLICIES = ("no", "on-failure", "always", "unless-stopped")

Sink = Callable[[str, str], None]


# ----------------------------------------------------------------- small helpers


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((LOCALHOST, 0))
        return s.getsockname()[1]


def port_in_use(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((LOCALHOST, port))
        except OSError:
            return True
    return False


def make_sink(log_sink: Sink | TextIO | None, prefix: str = "") -> Sink:
    """A callable(name, line) from a callable, a text file, or None (stdout).

    A stream gets ``[<prefix>name] line`` lines, one writer at a time.
    """
    if callable(log_sink):
        return log_sink
    stream = sys.stdout if log_sink is None else log_sink
    lock = threading.Lock()  # one reader thread per child; lines must not interleave

    def write(name: str, line: str) -> None:
        with lock:
            stream.write(f"[{prefix}{name}] {line}\n")
            stream.flush()

    return write


def describe_exit(returncode: int | None) -> str:
    if returncode is None:
        return "was never started"
    if returncode < 0:
        try:
            return f"killed by {signal.Signals(-returncode).name}"
        except ValueError:
            return f"killed by signal {-returncode}"
    return f"exited with code {returncode}"


@dataclass(frozen=True)
class RestartPolicy:
    """A compose ``restart:`` value.

    Nothing is ever stopped by hand except by :meth:`Supervisor.stop`, so
    ``always`` and ``unless-stopped`` behave alike.
    """

    mode: str = "no"
    max_retries: int | None = None  # on-failure:N; None = unlimited

    @classmethod
    def parse(cls, value) -> "RestartPolicy":
        """Raise ValueError (the compose reader names file and service) on a bad value."""
        # An unquoted `no` is YAML 1.1's False.
        if value is None or value is False:
            return cls()
        mode, _, retries = str(value).partition(":")
        if mode not in POLICIES or (retries and mode != "on-failure"):
            raise ValueError(f"restart {value!r}: expected one of {', '.join(POLICIES)} (or on-failure:N)")
        try:
            return cls(mode, int(retries) if retries else None)
        except ValueError:
            raise ValueError(f"restart {value!r}: N in on-failure:N must be an integer") from None

    def wants_restart(self, returncode: int, failures: int) -> bool:
        """Should a process that exited with ``returncode`` be started again?

        ``failures``: how many times it has already been restarted after a
        failure (for ``on-failure:N``).
        """
        if self.mode == "no":
            return False
        if self.mode == "on-failure":
            return returncode != 0 and (self.max_retries is None or failures < self.max_retries)
        return True


@dataclass
class ProcessSpec:
    """One process to supervise."""

    name: str
    argv: list[str]
    env: dict[str, str]  # over the caller's environment
    restart: RestartPolicy = field(default_factory=RestartPolicy)


# ----------------------------------------------------------------- one child


def child_env(env: Mapping[str, str] | None) -> dict[str, str]:
    # Output reaches the sink line by line, as in the image (ENV PYTHONUNBUFFERED=1).
    return {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}


def _check_command(command: str, cwd: str | os.PathLike | None, env: Mapping[str, str]) -> None:
    """Raise FileNotFoundError, as Popen would, if ``command`` cannot be run.

    The wrapper execs the command, so a missing one must be refused here,
    in the parent, as a spawn without the wrapper would be: a path relative
    to the child's ``cwd``, a bare name on the child's PATH.
    """
    if os.sep in command:
        path = Path(cwd or ".") / command
        found = path.is_file() and os.access(path, os.X_OK)
    else:
        found = shutil.which(command, path=env.get("PATH", os.defpath)) is not None
    if not found:
        raise FileNotFoundError(errno.ENOENT, os.strerror(errno.ENOENT), command)


def wrapped(argv: list[str], ready_fd: int = -1) -> list[str]:
    """``argv`` run through the parent-death wrapper (see the module docstring),
    which writes a byte to ``ready_fd`` (-1: none) once the signal is armed."""
    return [sys.executable, "-I", "-S", str(PDEATHSIG_EXEC), str(os.getpid()), str(ready_fd), *argv]


def _await_armed(ready_r: int) -> None:
    """Block until the wrapper armed the signal, or exited (EOF), or ARMED_S passed.

    Only then may the forking thread end: the signal follows that thread.
    """
    try:
        readable, _, _ = select.select([ready_r], [], [], ARMED_S)
        if readable:
            os.read(ready_r, 1)
        else:
            log.warning("the parent-death wrapper did not answer within %.0f s", ARMED_S)
    finally:
        os.close(ready_r)


def start_child(argv: list[str], *, name: str = "", cwd: str | os.PathLike | None = None,
                env: Mapping[str, str] | None = None, sink: Sink | None = None,
                log_path: str | os.PathLike | None = None, die_with_parent: bool = True) -> "Child":
    """Start ``argv`` in its own process group, stdin from /dev/null.

    stdout and stderr go to ``sink(name, line)`` through a reader thread, or
    to the file ``log_path`` (never a pipe that could fill up), or are
    dropped. With ``die_with_parent``, the child gets SIGTERM when the
    *thread* calling this ends: call it from a thread that lives as long as
    the child should.
    """
    full_env = child_env(env)
    _check_command(argv[0], cwd, full_env)
    ready_r, ready_w = os.pipe() if die_with_parent else (-1, -1)
    command = wrapped(argv, ready_w) if die_with_parent else list(argv)
    out = open(log_path, "wb") if log_path is not None else (subprocess.PIPE if sink else subprocess.DEVNULL)
    try:
        popen = subprocess.Popen(command, cwd=cwd, env=full_env, stdin=subprocess.DEVNULL, stdout=out,
                                 stderr=subprocess.STDOUT, pass_fds=(ready_w,) if die_with_parent else (),
                                 start_new_session=True)  # own process group: signals reach its children too
    except BaseException:
        if die_with_parent:
            os.close(ready_r)
        raise
    finally:
        if log_path is not None:
            out.close()  # the child holds its own descriptor
        if die_with_parent:
            os.close(ready_w)
    if die_with_parent:
        _await_armed(ready_r)
    child = Child(popen, name or Path(argv[0]).name)
    if sink is not None and log_path is None:
        child.reader = threading.Thread(target=_pump, args=(popen.stdout, child.name, sink),
                                        name=f"launch-{child.name}", daemon=True)
        child.reader.start()
    return child


def _pump(stream, name: str, sink: Sink) -> None:
    """Copy a child's output to the sink line by line until EOF.

    Keeps reading even if the sink fails: a child whose pipe fills up blocks.
    """
    failed = False
    with stream:
        for raw in iter(stream.readline, b""):
            try:
                sink(name, raw.decode("utf-8", "replace").rstrip("\r\n"))
            except Exception:
                if not failed:
                    log.exception("log sink failed on a line of %s; dropping its lines", name)
                    failed = True


class Child:
    """A started child (or any Popen in its own process group), stopped safely.

    The exit is seen without reaping (WNOWAIT): while the zombie exists its
    pid, which is the group id, cannot be reused, so the SIGKILL to the group
    reaches only what the child left behind, never a stranger.
    """

    def __init__(self, popen: subprocess.Popen, name: str, reader: threading.Thread | None = None):
        self.popen = popen
        self.name = name
        self.reader = reader

    @property
    def pid(self) -> int:
        return self.popen.pid

    @property
    def returncode(self) -> int | None:
        return self.popen.returncode

    def exited(self) -> bool:
        """Whether the child has exited; reaps it, after clearing its group."""
        if self.popen.returncode is not None:
            return True
        try:
            info = os.waitid(os.P_PID, self.popen.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT)
        except ChildProcessError:
            info = "reaped elsewhere"
        if info is None:
            return False
        self.signal_group(signal.SIGKILL)
        self.popen.wait()
        return True

    def running(self) -> bool:
        return not self.exited()

    def signal_group(self, sig: int) -> None:
        """Signal the child's process group, only while the child is not reaped."""
        if self.popen.returncode is not None:
            return
        try:
            os.killpg(self.popen.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass  # the group is gone already

    def kill(self) -> None:
        """SIGKILL the whole group and reap the child."""
        self.signal_group(signal.SIGKILL)
        while not self.exited():
            time.sleep(0.01)
        self.join_reader()

    def wait_or_kill(self, deadline: float) -> None:
        """Wait until ``deadline`` (monotonic) for the child to exit, then SIGKILL its group."""
        while not self.exited():
            if time.monotonic() >= deadline:
                log.warning("%s did not stop within the grace period after SIGTERM; killing it", self.name)
                break
            time.sleep(0.02)
        self.kill()

    def stop(self, grace_s: float | None = None) -> int:
        """SIGTERM the group, SIGKILL it after ``grace_s``; returns the exit code."""
        if self.running():
            self.signal_group(signal.SIGTERM)
        self.wait_or_kill(time.monotonic() + (GRACE_S if grace_s is None else grace_s))
        return self.popen.returncode

    def join_reader(self) -> None:
        if self.reader is not None:
            self.reader.join(timeout=1.0)  # a grandchild outside the group could hold the pipe


def stop_all(children: Iterable[Child], grace_s: float | None = None) -> None:
    """SIGTERM every group at once, then wait out one shared grace period."""
    children = list(children)
    for c in children:
        if c.running():
            c.signal_group(signal.SIGTERM)
    deadline = time.monotonic() + (GRACE_S if grace_s is None else grace_s)
    for c in children:
        c.wait_or_kill(deadline)


# ----------------------------------------------------------------- waiting


def _tail(detail: Callable[[], str] | None) -> str:
    text = detail() if detail is not None else ""
    return f":\n{text}" if text else ""


def wait_for_tcp(port: int, child: Child | None, timeout_s: float, detail: Callable[[], str] | None = None,
                 what: str | None = None, period_s: float = 0.1) -> None:
    """Block until 127.0.0.1:port accepts a connection; fail if ``child`` dies first.

    ``detail()`` (e.g. the tail of its log) is appended to the error of a child that died.
    """
    what = what or (child.name if child is not None else "nothing")
    deadline = time.monotonic() + timeout_s
    while True:
        if child is not None and not child.running():
            raise RuntimeError(f"{what} {describe_exit(child.returncode)} before listening on port {port}"
                               + _tail(detail))
        try:
            with socket.create_connection((LOCALHOST, port), timeout=0.5):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise TimeoutError(f"{what} did not listen on port {port} within {timeout_s:.0f} s") from None
            time.sleep(period_s)


def wait_alive(session, key: str, timeout_s: float, child: Child | None = None,
               detail: Callable[[], str] | None = None) -> None:
    """Block until a liveliness token matches ``key`` on a Zenoh ``session``;
    fail early if ``child`` exits, with ``detail()`` (its log)."""
    deadline = time.monotonic() + timeout_s
    while not any(r.ok is not None for r in session.liveliness().get(key, timeout=1.0)):
        if child is not None and not child.running():
            raise RuntimeError(f"{key}: its process {describe_exit(child.returncode)} before it was alive"
                               + _tail(detail))
        if time.monotonic() > deadline:
            raise TimeoutError(f"{key}: not alive within {timeout_s:.0f} s" + _tail(detail))


# ----------------------------------------------------------------- a supervised set


class _Supervised:
    """A spec, its current child and its restart record.

    ``state``: new, running, waiting (restart scheduled), exited (left
    down), stopped (by :meth:`Supervisor.stop`).
    """

    def __init__(self, spec: ProcessSpec):
        self.spec = spec
        self.child: Child | None = None
        self.state = "new"
        self.next_start = 0.0
        self.failures = 0
        self.restarts: deque[float] = deque()  # start times of recent automatic restarts
        self.hold_until = 0.0  # Supervisor.kill(hold_s=...): no restart before this

    def running(self) -> bool:
        return self.child is not None and self.child.running()


class Supervisor:
    """Processes started, watched and restarted by one long-lived monitor thread.

    Linux's parent-death signal fires when the *thread* that forked a child
    ends, so every child is forked by the monitor thread, which lives as long
    as the supervisor; children forked by a short-lived caller thread would
    die with it.

    Args:
        specs: the processes, in start order.
        cwd: their working directory.
        sink: callable(name, line) for their output.
        ready_port: if given, the first spec is a server: it starts alone,
            the others once it accepts TCP on this port, and it stops last.
        ready_timeout_s: how long it may take to listen.
    """

    def __init__(self, specs: Iterable[ProcessSpec], *, cwd: str | os.PathLike, sink: Sink,
                 ready_port: int | None = None, ready_timeout_s: float = READY_S):
        self._procs = {s.name: _Supervised(s) for s in specs}
        self.cwd, self.sink = Path(cwd), sink
        self.ready_port, self.ready_timeout_s = ready_port, ready_timeout_s
        self._lock = threading.RLock()  # the monitor thread and the caller both change _procs
        self._stopping = threading.Event()
        self._monitor: threading.Thread | None = None
        self._started = False

    @property
    def names(self) -> list[str]:
        return list(self._procs)

    @property
    def started(self) -> bool:
        return self._started

    # --- lifecycle

    def start(self) -> "Supervisor":
        """Start every process from the monitor thread; raise what failed, after stopping."""
        if self._started:
            raise RuntimeError("stack already started")
        self._started = True
        ready = threading.Event()
        failure: list[BaseException] = []
        self._monitor = threading.Thread(target=self._run, args=(ready, failure), name="launch-monitor", daemon=True)
        self._monitor.start()
        ready.wait()
        if failure:
            self.stop()
            raise failure[0]
        return self

    def _run(self, ready: threading.Event, failure: list) -> None:
        try:
            with self._lock:
                procs = list(self._procs.values())
                if self.ready_port is not None and procs:
                    server, procs = procs[0], procs[1:]
                    self._spawn(server)
                    wait_for_tcp(self.ready_port, server.child, self.ready_timeout_s)
                for p in procs:
                    self._spawn(p)
        except BaseException as e:  # noqa: BLE001 - handed to start(), which raises it
            failure.append(e)
            return
        finally:
            ready.set()
        self._supervise()

    def _spawn(self, p: _Supervised) -> None:
        spec = p.spec
        p.child = start_child(spec.argv, name=spec.name, cwd=self.cwd, env=spec.env, sink=self.sink)
        p.state = "running"
        log.info("started %s (pid %d): %s", spec.name, p.child.pid, " ".join(spec.argv[1:]))

    def stop(self) -> None:
        """Stop every process: the others first, then the server. Idempotent."""
        if self._stopping.is_set():
            return
        self._stopping.set()
        if self._monitor is not None:
            self._monitor.join()
        with self._lock:
            procs = list(self._procs.values())
            tiers = [procs[1:], procs[:1]] if self.ready_port is not None else [procs]
            for tier in tiers:
                stop_all(p.child for p in tier if p.child is not None)
            for p in procs:
                p.state = "stopped"

    # --- inspection and faults

    def alive(self) -> dict[str, bool]:
        with self._lock:
            return {name: p.running() for name, p in self._procs.items()}

    def pids(self) -> dict[str, int | None]:
        with self._lock:
            return {name: (p.child.pid if p.child else None) for name, p in self._procs.items()}

    def finished(self) -> bool:
        with self._lock:
            return all(p.state in ("exited", "stopped") for p in self._procs.values())

    def down(self) -> list[str]:
        """The processes left down for good: exited, and their restart policy starts them no more."""
        with self._lock:
            return [name for name, p in self._procs.items() if p.state == "exited"]

    def kill(self, name: str, hold_s: float = 0.0) -> None:
        """SIGKILL a process, as a crash would; its restart policy then applies,
        no sooner than ``hold_s`` from now."""
        with self._lock:
            p = self._process(name)
            # Before the kill: the monitor may see the exit before kill() returns, and must already see the hold.
            p.hold_until = time.monotonic() + hold_s
            if p.child is not None:
                p.child.kill()

    def restart(self, name: str) -> None:
        """Stop a process gracefully and have it started again at once (not a crash)."""
        with self._lock:
            p = self._process(name)
            if p.child is not None:
                p.child.stop()
            p.state, p.next_start = "waiting", 0.0  # the monitor thread spawns it (see the class docstring)

    def _process(self, name: str) -> _Supervised:
        if not self._started or self._stopping.is_set():
            raise RuntimeError("stack is not running")
        try:
            return self._procs[name]
        except KeyError:
            raise KeyError(f"no service {name!r}; the stack runs {self.names}") from None

    # --- supervision

    def _supervise(self) -> None:
        while not self._stopping.wait(POLL_S):
            with self._lock:
                if self._stopping.is_set():
                    return
                now = time.monotonic()
                for p in self._procs.values():
                    self._tick(p, now)

    def _tick(self, p: _Supervised, now: float) -> None:
        if p.state == "running" and not p.running():
            p.child.join_reader()  # its last lines first, then ours
            self._on_exit(p, now)
        elif p.state == "waiting" and now >= p.next_start:
            try:
                self._spawn(p)
            except OSError as e:
                log.error("cannot restart %s: %s; leaving it down", p.spec.name, e)
                p.state = "exited"

    def _on_exit(self, p: _Supervised, now: float) -> None:
        rc = p.child.returncode
        name, policy = p.spec.name, p.spec.restart
        if not policy.wants_restart(rc, p.failures):
            log.warning("%s %s; restart policy %r: leaving it down", name, describe_exit(rc), policy.mode)
            p.state = "exited"
            return
        while p.restarts and now - p.restarts[0] > RESTART_WINDOW_S:
            p.restarts.popleft()
        if len(p.restarts) >= MAX_RESTARTS:
            log.error("%s %s; restarted %d times in %.0f s already, leaving it down",
                      name, describe_exit(rc), len(p.restarts), RESTART_WINDOW_S)
            p.state = "exited"
            return
        delay = max(min(BACKOFF_MAX_S, BACKOFF_S * 2 ** len(p.restarts)), p.hold_until - now)
        p.restarts.append(now)
        p.failures += rc != 0
        p.next_start = now + delay
        p.state = "waiting"
        log.warning("%s %s; restarting in %.1f s", name, describe_exit(rc), delay)
