"""Run the stack of ``compose.yaml`` as local processes, without Docker.

    python -m common.launch [compose.yaml] [--port N] [--only a,b]
                            [--env KEY=VAL ...] [--namespace NS]

``compose.yaml`` stays the single place where services are wired; this reads
it and runs the same thing on one machine:

- the router service (the one whose image is ``eclipse/zenoh``) becomes
  ``python -m common.router --listen tcp/127.0.0.1:PORT --config FILE``, with
  FILE the JSON5 config compose mounts into it and PORT its published port
  (``--port`` overrides). It starts first; the others start once it accepts
  TCP connections.
- every other service runs its ``command`` (``python`` becomes this
  interpreter) in the compose file's directory, with this process's
  environment plus the service's ``environment:``, then ``--env`` overrides
  (for every service), then ``--namespace`` as ``AAV_NAMESPACE``. The only
  rewrite: an endpoint naming the router's host and port
  (``tcp/router:7447``) becomes ``tcp/127.0.0.1:PORT``.
- each output line (stdout and stderr) goes to the sink prefixed with the
  service's name: ``[fusion] ...``.
- a service that exits is restarted per its ``restart:`` policy (``no``,
  ``on-failure[:N]``, ``always``, ``unless-stopped``) after a backoff of
  :data:`BACKOFF_S` doubling to :data:`BACKOFF_MAX_S`, at most
  :data:`MAX_RESTARTS` times per :data:`RESTART_WINDOW_S`; then it is left
  down with an error line.
- Ctrl-C or SIGTERM stops everything: SIGTERM to each child's process group,
  SIGKILL after :data:`GRACE_S`. Each child has its own process group, so
  whatever it spawned goes too.

As a library (tests, the trials harness), with a free port so that several
stacks run at once::

    with Stack("compose.yaml", port=free_port(), only=["fusion"],
               namespace="trial/7") as stack:
        connect_to(stack.endpoint)      # "tcp/127.0.0.1:PORT"
        stack.kill("fusion")            # a crash: the restart policy applies
"""
from __future__ import annotations

import argparse
import atexit
import logging
import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Mapping, TextIO

import yaml

from common.keys import DEFAULT_NAMESPACE, validate_namespace

log = logging.getLogger("launch")

ROUTER_IMAGE = "eclipse/zenoh"
DEFAULT_ROUTER_PORT = 7447
LOCALHOST = "127.0.0.1"

GRACE_S = 5.0              # SIGTERM -> SIGKILL, s
BACKOFF_S = 0.5            # first restart delay, s; doubles per recent restart
BACKOFF_MAX_S = 8.0        # longest restart delay, s
RESTART_WINDOW_S = 60.0    # window over which restarts are counted, s
MAX_RESTARTS = 5           # restarts per window before a service is left down
ROUTER_READY_S = 20.0      # how long the router may take to accept TCP, s
POLL_S = 0.1               # supervision period, s

POLICIES = ("no", "on-failure", "always", "unless-stopped")
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")
PYTHONS = ("python", "python3")

Sink = Callable[[str, str], None]


class ComposeError(ValueError):
    """compose.yaml says something this launcher cannot run."""


# ----------------------------------------------------------------- compose


@dataclass(frozen=True)
class RestartPolicy:
    """A compose ``restart:`` value.

    Under this launcher nothing is ever stopped by hand except by
    :meth:`Stack.stop`, so ``always`` and ``unless-stopped`` behave alike.
    """

    mode: str = "no"
    max_retries: int | None = None  # on-failure:N; None = unlimited

    @classmethod
    def parse(cls, value) -> "RestartPolicy":
        # An unquoted `no` is YAML 1.1's False.
        if value is None or value is False:
            return cls()
        mode, _, retries = str(value).partition(":")
        if mode not in POLICIES or (retries and mode != "on-failure"):
            raise ComposeError(f"restart {value!r}: expected one of {', '.join(POLICIES)} (or on-failure:N)")
        try:
            return cls(mode, int(retries) if retries else None)
        except ValueError:
            raise ComposeError(f"restart {value!r}: N in on-failure:N must be an integer") from None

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
class ServiceSpec:
    """One process to run: what compose says, turned into a local command."""

    name: str
    argv: list[str]
    env: dict[str, str]  # what compose and the overrides set; os.environ lies under it
    restart: RestartPolicy
    router: bool = False


def load_compose(path: str | os.PathLike) -> dict:
    """Read a compose file; raise ComposeError unless it has a services map."""
    with open(path, encoding="utf-8") as f:
        doc = yaml.safe_load(f)
    if not isinstance(doc, dict) or not isinstance(doc.get("services"), dict) or not doc["services"]:
        raise ComposeError(f"{path}: no 'services:' mapping")
    return doc


def is_router(service: Mapping) -> bool:
    """A service is the router if it runs the official Zenoh image."""
    image = str(service.get("image", "")).split("@")[0].rsplit(":", 1)[0]
    return image == ROUTER_IMAGE or image.endswith("/" + ROUTER_IMAGE)


def find_router(services: Mapping[str, Mapping]) -> str:
    names = [name for name, svc in services.items() if is_router(svc)]
    if len(names) != 1:
        raise ComposeError(f"expected exactly one service with image {ROUTER_IMAGE}, found {names or 'none'}")
    return names[0]


def router_ports(service: Mapping) -> tuple[int, int]:
    """(published, target) of the router's first port mapping; 7447 by default.

    Accepts the short syntax ``"7447"``, ``"7447:7447"``, ``"7447:7447/tcp"``,
    ``"127.0.0.1:7447:7447"`` and the long one (``target``/``published``).
    """
    ports = service.get("ports") or []
    if not ports:
        return DEFAULT_ROUTER_PORT, DEFAULT_ROUTER_PORT
    first = ports[0]
    if isinstance(first, Mapping):
        target = int(first["target"])
        return int(first.get("published", target)), target
    parts = str(first).split("/")[0].split(":")
    try:
        target = int(parts[-1])
        published = int(parts[-2]) if len(parts) > 1 else target
    except ValueError:
        raise ComposeError(f"router port {first!r}: expected e.g. \"7447:7447\"") from None
    return published, target


def compose_env(service: Mapping) -> dict[str, str]:
    """The ``environment:`` of a service as str -> str (map or list form).

    A name with no value means "take it from the host" in compose; here the
    inherited environment already does that, so it is left out.
    """
    raw = service.get("environment") or {}
    if isinstance(raw, list):
        pairs = (item.partition("=") for item in map(str, raw))
        raw = {k: (v if sep else None) for k, sep, v in pairs}
    return {str(k): _env_value(v) for k, v in raw.items() if v is not None}


def _env_value(v) -> str:
    if isinstance(v, bool):  # compose would reject these; YAML made them from yes/no/true
        return "true" if v else "false"
    return str(v)


def rewrite_router_endpoint(value: str, router: str, target_port: int, port: int) -> str:
    """``tcp/router:7447`` -> ``tcp/127.0.0.1:PORT``; nothing else changes."""
    pattern = rf"(?<=/){re.escape(router)}:{target_port}(?![0-9])"
    return re.sub(pattern, f"{LOCALHOST}:{port}", value)


def command_argv(command) -> list[str]:
    """A compose ``command`` as argv, with ``python`` as this interpreter."""
    if not command:
        raise ComposeError("service has no command")
    argv = shlex.split(command) if isinstance(command, str) else [str(a) for a in command]
    if argv[0] in PYTHONS:
        argv[0] = sys.executable  # the venv that runs the launcher has the deps
    return argv


def router_config_file(service: Mapping, base_dir: Path) -> Path | None:
    """The host path of the JSON5 config compose mounts into the router.

    The file is the volume mounted where the router's ``-c``/``--config``
    points; failing that, the first mounted ``*.json5``.
    """
    command = service.get("command") or []
    argv = shlex.split(command) if isinstance(command, str) else [str(a) for a in command]
    wanted = next((argv[i + 1] for i, a in enumerate(argv[:-1]) if a in ("-c", "--config")), None)
    mounts = [_volume(v) for v in service.get("volumes") or []]
    source = next((src for src, dst in mounts if wanted and dst == wanted), None)
    if source is None:
        source = next((src for src, _ in mounts if src.endswith(".json5")), None)
    if source is None:
        return None
    path = (base_dir / source).resolve()
    if not path.is_file():
        raise ComposeError(f"router config {source!r} ({path}) does not exist")
    return path


def _volume(v) -> tuple[str, str]:
    if isinstance(v, Mapping):
        return str(v.get("source", "")), str(v.get("target", ""))
    parts = str(v).split(":")
    return parts[0], (parts[1] if len(parts) > 1 else "")


def build_specs(compose: Mapping, base_dir: Path, *, port: int | None = None,
                env: Mapping[str, str] | None = None, only: Iterable[str] | None = None,
                namespace: str | None = None,
                service_env: Mapping[str, Mapping[str, str]] | None = None) -> tuple[list[ServiceSpec], int]:
    """Turn a compose document into local process specs, the router first.

    ``env`` overrides every service's environment, ``service_env[name]`` one
    service's (applied last). Returns (specs, router port).
    """
    services: Mapping[str, Mapping] = compose["services"]
    router = find_router(services)
    published, target = router_ports(services[router])
    port = published if port is None else int(port)
    chosen = _select(services, router, only)
    overrides = {str(k): str(v) for k, v in (env or {}).items()}
    if namespace is not None:
        overrides["AAV_NAMESPACE"] = validate_namespace(namespace)

    specs = [_router_spec(router, services[router], base_dir, port)]
    for name in chosen:
        svc = services[name]
        own = {str(k): str(v) for k, v in ((service_env or {}).get(name) or {}).items()}
        merged = {**compose_env(svc), **overrides, **own}
        merged = {k: rewrite_router_endpoint(v, router, target, port) for k, v in merged.items()}
        specs.append(ServiceSpec(name, command_argv(svc.get("command")), merged,
                                 RestartPolicy.parse(svc.get("restart"))))
    return specs, port


def _select(services: Mapping, router: str, only: Iterable[str] | None) -> list[str]:
    """The non-router services to run, in compose order."""
    others = [n for n in services if n != router]
    if only is None:
        return others
    items = only.split(",") if isinstance(only, str) else only
    wanted = {n.strip() for n in items if n.strip()}
    unknown = wanted - set(services)
    if unknown:
        raise ComposeError(f"--only: unknown service(s) {sorted(unknown)}; compose has {list(services)}")
    return [n for n in others if n in wanted]


def _router_spec(name: str, svc: Mapping, base_dir: Path, port: int) -> ServiceSpec:
    argv = [sys.executable, "-m", "common.router", "--listen", f"tcp/{LOCALHOST}:{port}"]
    config = router_config_file(svc, base_dir)
    if config is not None:
        argv += ["--config", str(config)]
    return ServiceSpec(name, argv, compose_env(svc), RestartPolicy.parse(svc.get("restart")), router=True)


# ----------------------------------------------------------------- processes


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


def make_sink(log_sink: Sink | TextIO | None) -> Sink:
    """A callable(name, line) from a callable, a text file, or None (stdout)."""
    if callable(log_sink):
        return log_sink
    stream = sys.stdout if log_sink is None else log_sink
    lock = threading.Lock()  # one reader thread per child; lines must not interleave

    def write(name: str, line: str) -> None:
        with lock:
            stream.write(f"[{name}] {line}\n")
            stream.flush()

    return write


def describe_exit(returncode: int) -> str:
    if returncode < 0:
        try:
            return f"killed by {signal.Signals(-returncode).name}"
        except ValueError:
            return f"killed by signal {-returncode}"
    return f"exited with code {returncode}"


def _die_with_parent() -> None:
    """In the child, before exec: ask Linux for SIGTERM when the launcher dies,
    so even a ``kill -9`` of the launcher (or of a harness using it) leaves no
    orphaned services behind. Elsewhere this is a no-op."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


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


class _Process:
    """One supervised child: its Popen, its reader thread, its restart record.

    ``state``: new, running, waiting (restart scheduled), exited (left
    down), stopped (by :meth:`Stack.stop`).
    """

    def __init__(self, spec: ServiceSpec, cwd: Path, sink: Sink):
        self.spec = spec
        self.cwd = cwd
        self.sink = sink
        self.popen: subprocess.Popen | None = None
        self.reader: threading.Thread | None = None
        self.state = "new"
        self.next_start = 0.0
        self.failures = 0
        self.restarts: deque[float] = deque()  # start times of recent automatic restarts
        self.hold_until = 0.0  # monotonic time before which it is not restarted (Stack.kill's hold_s)

    def environment(self) -> dict[str, str]:
        # Output reaches the sink line by line, as in the image (ENV PYTHONUNBUFFERED=1).
        return {**os.environ, "PYTHONUNBUFFERED": "1", **self.spec.env}

    def spawn(self) -> None:
        self.popen = subprocess.Popen(
            self.spec.argv, cwd=self.cwd, env=self.environment(),
            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            start_new_session=True,  # own process group: signals reach its children too
            preexec_fn=_die_with_parent)
        self.reader = threading.Thread(target=_pump, args=(self.popen.stdout, self.spec.name, self.sink),
                                       name=f"launch-{self.spec.name}", daemon=True)
        self.reader.start()
        self.state = "running"
        log.info("started %s (pid %d): %s", self.spec.name, self.popen.pid, " ".join(self.spec.argv[1:]))

    def running(self) -> bool:
        return not self.exited()

    def exited(self) -> bool:
        """Whether the child has exited; reaps it, after clearing its group.

        The exit is seen without reaping (WNOWAIT): while the zombie exists
        its pid, which is the group id, cannot be reused, so the SIGKILL to
        the group reaches only what the child left behind, never a stranger.
        """
        if self.popen is None or self.popen.returncode is not None:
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

    def signal_group(self, sig: int) -> None:
        """Signal the child's process group, only while the child is not reaped."""
        if self.popen is None or self.popen.returncode is not None:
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
        self._join_reader()

    def wait_or_kill(self, deadline: float) -> None:
        """Wait until ``deadline`` for the child to exit, then SIGKILL its group."""
        while not self.exited():
            if time.monotonic() >= deadline:
                log.warning("%s did not stop within the grace period after SIGTERM; killing it", self.spec.name)
                break
            time.sleep(0.02)
        self.kill()

    def terminate(self, grace_s: float | None = None) -> None:
        if self.running():
            self.signal_group(signal.SIGTERM)
        self.wait_or_kill(time.monotonic() + (GRACE_S if grace_s is None else grace_s))

    def _join_reader(self) -> None:
        if self.reader is not None:
            self.reader.join(timeout=1.0)  # a grandchild outside the group could hold the pipe


class Stack:
    """The services of a compose file, run as supervised local processes.

    Args:
        compose_path: the compose file; services run in its directory.
        port: the router's local port; None = its published port in compose.
        env: environment overrides for every service (e.g. FUSION_MODE=near).
        only: names of the services to run (the router always runs).
        namespace: AAV_NAMESPACE for every service.
        log_sink: callable(name, line), or a text stream or a file path that
            gets ``[name] line`` lines; default sys.stdout.
        router: True runs compose's router; False joins one that already
            listens on 127.0.0.1:``port`` (several vehicles, one router).
        service_env: per-service environment overrides, ``{name: {KEY: VAL}}``.
    """

    def __init__(self, compose_path: str | os.PathLike = "compose.yaml", *, port: int | None = None,
                 env: Mapping[str, str] | None = None, only: Iterable[str] | None = None,
                 namespace: str | None = None, log_sink: Sink | TextIO | str | os.PathLike | None = None,
                 router: bool = True, service_env: Mapping[str, Mapping[str, str]] | None = None):
        self.compose_path = Path(compose_path).resolve()
        compose = load_compose(self.compose_path)
        if not router and port is None:
            raise ValueError("Stack(router=False) needs the port of the running router")
        unknown = set(service_env or {}) - set(compose["services"])
        if unknown:
            raise ComposeError(f"service_env: unknown service(s) {sorted(unknown)}")
        self.specs, self.port = build_specs(compose, self.compose_path.parent, port=port, env=env,
                                            only=only, namespace=namespace, service_env=service_env)
        self.owns_router = router
        if not router:
            self.specs = [s for s in self.specs if not s.router]
        # A path is opened here and closed by stop(); streams and callables are the caller's.
        self._log_file = open(log_sink, "a", encoding="utf-8") if isinstance(log_sink, (str, os.PathLike)) else None
        sink = make_sink(self._log_file or log_sink)
        self._procs = {s.name: _Process(s, self.compose_path.parent, sink) for s in self.specs}
        self._lock = threading.RLock()  # the monitor thread and the caller both change _procs
        self._stopping = threading.Event()
        self._monitor: threading.Thread | None = None
        self._started = False

    # --- what the stack is

    @property
    def endpoint(self) -> str:
        """The endpoint clients connect to, ``tcp/127.0.0.1:PORT``."""
        return f"tcp/{LOCALHOST}:{self.port}"

    @property
    def router(self) -> str | None:
        """The router's service name; None when the stack joins a router it does not run."""
        return self.specs[0].name if self.owns_router else None

    @property
    def names(self) -> list[str]:
        """Every process of the stack, the router first (when it runs one)."""
        return [s.name for s in self.specs]

    @property
    def services(self) -> list[str]:
        """The processes other than the router."""
        return [s.name for s in self.specs if not s.router]

    @property
    def namespace(self) -> str:
        """The AAV_NAMESPACE the services run under."""
        for spec in self.specs:
            if not spec.router and "AAV_NAMESPACE" in spec.env:
                return spec.env["AAV_NAMESPACE"]
        return os.environ.get("AAV_NAMESPACE", DEFAULT_NAMESPACE)

    # --- lifecycle

    def start(self) -> "Stack":
        """Start the router, wait until it accepts TCP, then start the rest."""
        if self._started:
            raise RuntimeError("stack already started")
        if self.owns_router and port_in_use(self.port):
            raise RuntimeError(f"port {self.port} is already in use; pass another port (--port)")
        if not self.owns_router and not port_in_use(self.port):
            raise RuntimeError(f"no router listens on port {self.port} (Stack(router=False) joins a running one)")
        self._started = True
        atexit.register(self.stop)  # no orphans even if the caller forgets stop()
        # Every child is spawned by the monitor thread, which lives as long as the
        # stack: Linux's parent-death signal fires when the *thread* that forked a
        # child ends, so children forked by a short-lived caller thread would die with it.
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
                if self.owns_router:
                    router = self._procs[self.router]
                    router.spawn()
                    wait_for_tcp(self.port, router, ROUTER_READY_S)
                for name in self.services:
                    self._procs[name].spawn()
        except BaseException as e:  # noqa: BLE001 - handed to start(), which raises it
            failure.append(e)
            return
        finally:
            ready.set()
        self._supervise()

    def stop(self) -> None:
        """Stop every process: services first, then the router. Idempotent."""
        if self._stopping.is_set():
            return
        self._stopping.set()
        atexit.unregister(self.stop)
        if self._monitor is not None:
            self._monitor.join()
        with self._lock:
            _terminate_all([self._procs[n] for n in self.services])
            if self.owns_router:
                _terminate_all([self._procs[self.router]])
            for p in self._procs.values():
                p.state = "stopped"
        if self._log_file is not None:
            self._log_file.close()
        log.info("stack stopped")

    def __enter__(self) -> "Stack":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # --- inspection and faults

    def alive(self) -> dict[str, bool]:
        """Whether each process (router included) is running right now."""
        with self._lock:
            return {name: p.running() for name, p in self._procs.items()}

    def pids(self) -> dict[str, int | None]:
        """The pid (= process group id) of each process's current run."""
        with self._lock:
            return {name: (p.popen.pid if p.popen else None) for name, p in self._procs.items()}

    def finished(self) -> bool:
        """True when nothing runs and nothing will be restarted."""
        with self._lock:
            return all(p.state in ("exited", "stopped") for p in self._procs.values())

    def kill(self, name: str, hold_s: float = 0.0) -> None:
        """SIGKILL a process, as a crash would; its restart policy then applies,
        no sooner than ``hold_s`` from now (a longer outage, for fault tests)."""
        with self._lock:
            p = self._process(name)
            p.kill()
            p.hold_until = time.monotonic() + hold_s

    def restart(self, name: str) -> None:
        """Stop a process gracefully and have it started again at once (not a crash)."""
        with self._lock:
            p = self._process(name)
            p.terminate()
            p.state, p.next_start = "waiting", 0.0  # the monitor thread spawns it (see start())

    def _process(self, name: str) -> _Process:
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

    def _tick(self, p: _Process, now: float) -> None:
        if p.state == "running" and p.exited():
            p._join_reader()  # its last lines first, then ours
            self._on_exit(p, now)
        elif p.state == "waiting" and now >= p.next_start:
            try:
                p.spawn()
            except OSError as e:
                log.error("cannot restart %s: %s; leaving it down", p.spec.name, e)
                p.state = "exited"

    def _on_exit(self, p: _Process, now: float) -> None:
        rc = p.popen.returncode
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


def _terminate_all(procs: list[_Process], grace_s: float | None = None) -> None:
    """SIGTERM every group at once, then wait out one shared grace period."""
    grace_s = GRACE_S if grace_s is None else grace_s
    for p in procs:
        if p.running():
            p.signal_group(signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    for p in procs:
        p.wait_or_kill(deadline)


def wait_for_tcp(port: int, proc: _Process, timeout_s: float) -> None:
    """Block until 127.0.0.1:port accepts a connection; fail if ``proc`` dies."""
    deadline = time.monotonic() + timeout_s
    while True:
        if not proc.running():
            rc = proc.popen.returncode if proc.popen else None
            raise RuntimeError(f"{proc.spec.name} {describe_exit(rc)} before listening on port {port}")
        try:
            with socket.create_connection((LOCALHOST, port), timeout=0.5):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise TimeoutError(f"{proc.spec.name} did not listen on port {port} within {timeout_s:.0f} s")
            time.sleep(0.1)


# ----------------------------------------------------------------- command line


def _key_value(text: str) -> tuple[str, str]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"--env {text!r}: expected KEY=VAL")
    return key, value


def _namespace(text: str) -> str:
    try:
        return validate_namespace(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _port(text: str) -> int:
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--port: {text!r} is not an integer") from None
    if not 1 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"--port: {port} outside 1..65535")
    return port


def _names(text: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise argparse.ArgumentTypeError(f"--only: {text!r} names no service")
    return names


def _log_level(text: str) -> str:
    if text not in LOG_LEVELS:
        raise argparse.ArgumentTypeError(f"--log-level (env LOG_LEVEL): {text!r} is not one of {', '.join(LOG_LEVELS)}")
    return text


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m common.launch", description=__doc__.splitlines()[0])
    p.add_argument("compose", nargs="?", default="compose.yaml", help="compose file (default %(default)s)")
    p.add_argument("--port", type=_port, default=None, help="router port on 127.0.0.1, 1..65535 (default: compose's, 7447)")
    p.add_argument("--only", type=_names, default=None,
                   help="comma-separated services to run (the router always runs)")
    p.add_argument("--env", type=_key_value, action="append", default=[], metavar="KEY=VAL",
                   help="environment override for every service; repeatable (e.g. FUSION_MODE=near)")
    p.add_argument("--namespace", type=_namespace, default=None, help="AAV_NAMESPACE for every service")
    p.add_argument("--log-level", type=_log_level, default=os.environ.get("LOG_LEVEL", "INFO"),
                   metavar="{" + ",".join(LOG_LEVELS) + "}", help="the launcher's own logging level (env LOG_LEVEL)")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s launch %(levelname)s: %(message)s")
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        stack = Stack(args.compose, port=args.port, env=dict(args.env), only=args.only, namespace=args.namespace)
    except (OSError, ComposeError, yaml.YAMLError) as e:
        log.error("%s", e)
        return 2
    try:
        stack.start()
        log.info("stack up: router at %s, namespace %s, services %s",
                 stack.endpoint, stack.namespace, ", ".join(stack.services) or "none")
        while not stop.wait(0.5):
            if stack.finished():
                log.error("every process has exited and none will restart")
                return 1
        return 0
    except (RuntimeError, TimeoutError, OSError) as e:
        log.error("%s", e)
        return 1
    finally:
        stack.stop()


if __name__ == "__main__":
    sys.exit(main())
