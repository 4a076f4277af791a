"""Run the stack of ``compose.yaml`` as local processes, without Docker.

    python -m common.launch [compose.yaml] [--port N] [--only a,b]
                            [--env KEY=VAL ...] [--namespace NS] [--profile P]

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

What compose may say is in :mod:`common.compose` (anything else is refused);
how processes are started, stopped and restarted is :mod:`common.supervisor`.
This module is :class:`Stack` (the two together) and the command line.
"""
from __future__ import annotations

import argparse
import atexit
import logging
import os
import sys
from pathlib import Path
from typing import Iterable, Mapping, TextIO

import yaml

from common.compose import (DEFAULT_ROUTER_PORT, PYTHONS, ROUTER_IMAGE, ComposeError, ServiceSpec,  # noqa: F401
                            build_specs, command_argv, compose_env, find_router, is_router, load_compose,
                            rewrite_router_endpoint, router_config_file, router_ports)
from common.keys import DEFAULT_NAMESPACE, validate_namespace
from common.signals import stop_on_signals
from common.supervisor import (BACKOFF_MAX_S, BACKOFF_S, GRACE_S, LOCALHOST, MAX_RESTARTS, POLICIES,  # noqa: F401
                               POLL_S, RESTART_WINDOW_S, RestartPolicy, Sink, Supervisor, describe_exit, free_port,
                               make_sink, port_in_use)

# Imported from here by the harness and the tests; they live in common.compose and common.supervisor.
__all__ = ["Stack", "main", "ComposeError", "ServiceSpec", "RestartPolicy", "load_compose", "build_specs",
           "compose_env", "command_argv", "find_router", "is_router", "router_ports", "router_config_file",
           "rewrite_router_endpoint", "free_port", "port_in_use", "make_sink", "describe_exit", "Sink"]

log = logging.getLogger("launch")

ROUTER_READY_S = 20.0      # how long the router may take to accept TCP, s
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")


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
        profile: run the services of this compose profile (and those without
            one), e.g. ``host-a`` of compose.mesh.yaml; None = every service.
    """

    def __init__(self, compose_path: str | os.PathLike = "compose.yaml", *, port: int | None = None,
                 env: Mapping[str, str] | None = None, only: Iterable[str] | None = None,
                 namespace: str | None = None, log_sink: Sink | TextIO | str | os.PathLike | None = None,
                 router: bool = True, service_env: Mapping[str, Mapping[str, str]] | None = None,
                 profile: str | None = None):
        self.compose_path = Path(compose_path).resolve()
        compose = load_compose(self.compose_path)
        if not router and port is None:
            raise ValueError("Stack(router=False) needs the port of the running router")
        unknown = set(service_env or {}) - set(compose["services"])
        if unknown:
            raise ComposeError(f"service_env: unknown service(s) {sorted(unknown)}")
        self.specs, self.port = build_specs(compose, self.compose_path.parent, port=port, env=env,
                                            only=only, namespace=namespace, service_env=service_env,
                                            profile=profile)
        self.owns_router = router
        if not router:
            self.specs = [s for s in self.specs if not s.router]
        # A path is opened here and closed by stop(); streams and callables are the caller's.
        self._log_file = open(log_sink, "a", encoding="utf-8") if isinstance(log_sink, (str, os.PathLike)) else None
        self._supervisor = Supervisor(self.specs, cwd=self.compose_path.parent,
                                      sink=make_sink(self._log_file or log_sink),
                                      ready_port=self.port if router else None, ready_timeout_s=ROUTER_READY_S)
        self._stopped = False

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
        """Start the router, wait until it accepts TCP, then start the rest.

        Every child is forked by the supervisor's monitor thread, which lives
        as long as the stack: Linux's parent-death signal fires when the
        *thread* that forked a child ends (see :class:`common.supervisor.Supervisor`).
        """
        if self._supervisor.started:
            raise RuntimeError("stack already started")
        if self.owns_router and port_in_use(self.port):
            raise RuntimeError(f"port {self.port} is already in use; pass another port (--port)")
        if not self.owns_router and not port_in_use(self.port):
            raise RuntimeError(f"no router listens on port {self.port} (Stack(router=False) joins a running one)")
        atexit.register(self.stop)  # no orphans even if the caller forgets stop()
        try:
            self._supervisor.start()
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self) -> None:
        """Stop every process: services first, then the router. Idempotent."""
        if self._stopped:
            return
        self._stopped = True
        atexit.unregister(self.stop)
        self._supervisor.stop()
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
        return self._supervisor.alive()

    def pids(self) -> dict[str, int | None]:
        """The pid (= process group id) of each process's current run."""
        return self._supervisor.pids()

    def finished(self) -> bool:
        """True when nothing runs and nothing will be restarted."""
        return self._supervisor.finished()

    def down(self) -> list[str]:
        """The processes that exited and will not be restarted (their policy, or too many restarts)."""
        return self._supervisor.down()

    def kill(self, name: str, hold_s: float = 0.0) -> None:
        """SIGKILL a process, as a crash would; its restart policy then applies,
        no sooner than ``hold_s`` from now (a longer outage, for fault tests)."""
        self._supervisor.kill(name, hold_s)

    def restart(self, name: str) -> None:
        """Stop a process gracefully and have it started again at once (not a crash)."""
        self._supervisor.restart(name)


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
    p.add_argument("--profile", default=None,
                   help="run one compose profile's services, e.g. host-a of compose.mesh.yaml (default: all)")
    p.add_argument("--log-level", type=_log_level, default=os.environ.get("LOG_LEVEL", "INFO"),
                   metavar="{" + ",".join(LOG_LEVELS) + "}", help="the launcher's own logging level (env LOG_LEVEL)")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s launch %(levelname)s: %(message)s")
    stop = stop_on_signals()
    try:
        stack = Stack(args.compose, port=args.port, env=dict(args.env), only=args.only, namespace=args.namespace,
                      profile=args.profile)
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
