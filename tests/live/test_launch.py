"""compose.yaml is the wiring of the system; common.launch runs it without Docker.

The static tests check that compose.yaml names every service package with
its real module, sets only environment variables that some code reads, and
wires the router as the official image on 7447. The live tests start the
router on a free port (never 7447: another stack may hold it) plus a real
light service, watch its liveliness token through a real Zenoh client,
crash it, and check that nothing outlives the stack.
"""
from __future__ import annotations

import ast
import functools
import importlib
import importlib.metadata
import importlib.util
import io
import json
import re
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest
import yaml
import zenoh

from common.keys import OBSERVERS, SERVICES, VEHICLE_SERVICES, Keys
from common.launch import (ComposeError, RestartPolicy, Stack, build_specs, free_port, load_compose,
                           make_sink, rewrite_router_endpoint, router_ports)
from common.session import DEMO_HARNESS_PASSWORD, HARNESS_USER, harness_login, make_config, open_session
from tests.conftest import Lines

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = ROOT / "compose.yaml"
# The light service the live tests run: no torch, no JSBSim.
LIGHT = "fusion"
# Services whose shell imports quickly (no torch), so their parser can be run in-process.
QUICK_IMPORT = ("sim", "fusion", "controller")
TOKEN_WAIT_S = 20.0  # start-up of a service on 2 shared cores, with margin
ENV_NAME = re.compile(r"^[A-Z][A-Z0-9_]*$")


# ----------------------------------------------------------------- helpers


@pytest.fixture(scope="module")
def compose() -> dict:
    return load_compose(COMPOSE)


def service_packages() -> list[str]:
    """Every directory under services/ that runs as ``python -m services.<name>``."""
    return sorted(p.parent.name for p in (ROOT / "services").glob("*/__main__.py"))


def runnable(module: str) -> bool:
    """Whether ``python -m module`` finds code: a module, or a package with ``__main__``."""
    spec = importlib.util.find_spec(module)
    if spec is None:
        return False
    return spec.submodule_search_locations is None or importlib.util.find_spec(f"{module}.__main__") is not None


def project_sources(module: str, seen: set[Path] | None = None) -> set[Path]:
    """The files of ``module``'s package plus every project module they import, transitively.

    An env variable may be read by shared code (e.g. one expert shell for
    both experts), so the search follows the service's own imports instead
    of guessing file names.
    """
    seen = set() if seen is None else seen
    for path in _module_files(module):
        if path in seen:
            continue
        seen.add(path)
        for imported in _project_imports(path):
            project_sources(imported, seen)
    return seen


def _module_files(module: str) -> list[Path]:
    path = ROOT.joinpath(*module.split("."))
    if path.is_dir():
        return sorted(path.glob("*.py"))
    return [path.with_suffix(".py")] if path.with_suffix(".py").is_file() else []


def _project_imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return {n for n in names if n.split(".")[0] in ("common", "services", "detector")}


@functools.lru_cache(maxsize=None)
def help_text(module: str) -> str:
    """``python -m module --help``, for env names that code builds instead of spelling."""
    out = subprocess.run([sys.executable, "-m", module, "--help"], cwd=ROOT, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, f"python -m {module} --help failed: {out.stderr[-500:]}"
    return out.stdout


def wait_token(session: zenoh.Session, key: str, present: bool, timeout_s: float = TOKEN_WAIT_S) -> bool:
    """Poll the liveliness of ``key`` until it is ``present`` (True) or gone (False)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        found = any(r.ok is not None for r in session.liveliness().get(key, timeout=1.0))
        if found == present:
            return True
        time.sleep(0.2)
    return False


def live_processes_in_groups(pgids: set[int]) -> list[str]:
    """Processes (not zombies) whose process group is one of ``pgids``."""
    left = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
        except OSError:
            continue  # exited while we looked
        # pid (comm) state ppid pgrp ...; comm may hold spaces, so split after ')'.
        fields = text[text.rindex(")") + 2:].split()
        if int(fields[2]) in pgids and fields[0] != "Z":
            left.append(text.split(")")[0] + ")")
    return left


# ----------------------------------------------------------------- compose.yaml


def test_every_service_package_is_in_compose(compose):
    """Each service runs from compose.yaml, or on a vehicle from compose.vehicle.yaml (camera, MAVLink
    bridge); the observers (recorder, viewer) are started on demand by a user or the harness."""
    vehicle = yaml.safe_load((ROOT / "compose.vehicle.yaml").read_text())["services"]
    for name in service_packages():
        if name in OBSERVERS:
            continue
        where = compose["services"] if name not in VEHICLE_SERVICES else vehicle
        assert name in where, f"services/{name} has no service in its compose file"
        assert where[name]["command"] == ["python", "-m", f"services.{name}"], name


def test_compose_runs_every_designed_service(compose):
    assert set(SERVICES) <= set(compose["services"]), "compose.yaml lacks a service of common.keys.SERVICES"


@pytest.mark.parametrize("name", SERVICES)
def test_command_module_exists(compose, name):
    command = compose["services"][name]["command"]
    assert command[:2] == ["python", "-m"], f"{name}: command {command} is not python -m MODULE"
    assert runnable(command[2]), f"{name}: python -m {command[2]} has nothing to run"


@pytest.mark.parametrize("name", SERVICES)
def test_compose_env_names_are_read_by_the_service(compose, name):
    svc = compose["services"][name]
    module = svc["command"][2]
    text = "\n".join(p.read_text(encoding="utf-8")
                     for p in project_sources(module)
                     | {ROOT / "common" / "session.py"})
    env = svc.get("environment") or {}
    assert env, f"{name}: no environment in compose"
    for key in env:
        assert ENV_NAME.match(key), f"{name}: {key!r} is not an environment variable name"
        # A name built in code (CONTROLLER_<FIELD>) is not in the source; the help lists it.
        assert re.search(rf"[\"']{key}[\"']", text) or re.search(rf"\b{key}\b", help_text(module)), \
            f"{name}: compose sets {key} but neither the code of {module} nor its --help names it"


@pytest.mark.parametrize("name", QUICK_IMPORT)
def test_compose_env_values_parse(compose, name, monkeypatch):
    """The values compose gives are accepted by the service's own option parser.

    Not the experts: importing their shell imports torch.
    """
    main = importlib.import_module(f"services.{name}.__main__")
    for key, value in (compose["services"][name].get("environment") or {}).items():
        monkeypatch.setenv(key, str(value))
    main.parse_args([])  # argparse exits (a test failure) on a bad value


@pytest.mark.parametrize("name", SERVICES)
def test_service_healthcheck_checks_its_token(compose, name):
    svc = compose["services"][name]
    test = svc["healthcheck"]["test"]
    assert test[:5] == ["CMD", "python", "-m", "common.health", name], test
    assert svc["environment"]["ZENOH_CONNECT"] == "tcp/router:7447"
    assert svc["environment"]["AAV_NAMESPACE"] == "aav/0"
    assert "router" in svc["depends_on"]
    assert RestartPolicy.parse(svc["restart"]).mode != "no", f"{name}: a crashed service must come back"
    assert svc["build"] == "."


def test_router_is_the_official_image_on_7447(compose):
    router = compose["services"]["router"]
    image, tag = router["image"].split(":")
    assert image == "eclipse/zenoh"
    zenoh_version = importlib.metadata.version("eclipse-zenoh")
    assert tag.split(".")[:2] == zenoh_version.split(".")[:2], f"router {tag} vs eclipse-zenoh {zenoh_version}"
    assert router_ports(router) == (7447, 7447)
    assert any(str(v).startswith("./zenoh/router.json5:") for v in router["volumes"])


def test_router_config_has_multicast_off():
    conf = zenoh.Config.from_file(str(ROOT / "zenoh" / "router.json5"))
    assert json.loads(conf.get_json("mode")) == "router"
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/[::]:7447"]
    assert "ACCESS CONTROL" in (ROOT / "zenoh" / "router.json5").read_text()


# ----------------------------------------------------------------- launcher, pure parts


def test_rewrite_touches_only_the_router_endpoint():
    assert rewrite_router_endpoint("tcp/router:7447", "router", 7447, 5000) == "tcp/127.0.0.1:5000"
    assert rewrite_router_endpoint("tcp/router:7447,tcp/other:7447", "router", 7447, 5000) \
        == "tcp/127.0.0.1:5000,tcp/other:7447"
    assert rewrite_router_endpoint("tcp/router:74470", "router", 7447, 5000) == "tcp/router:74470"
    assert rewrite_router_endpoint("udp/router:7447", "router", 7447, 5000) == "udp/127.0.0.1:5000"
    assert rewrite_router_endpoint("tcp/myrouter:7447", "router", 7447, 5000) == "tcp/myrouter:7447"
    assert rewrite_router_endpoint("router", "router", 7447, 5000) == "router"
    assert rewrite_router_endpoint("0.5", "router", 7447, 5000) == "0.5"


def test_restart_policy():
    assert RestartPolicy.parse(False).mode == "no"  # YAML's unquoted no
    assert not RestartPolicy.parse("no").wants_restart(1, 0)
    assert RestartPolicy.parse("always").wants_restart(0, 0)
    assert RestartPolicy.parse("unless-stopped").wants_restart(0, 0)
    on_failure = RestartPolicy.parse("on-failure:2")
    assert on_failure.wants_restart(-9, 1) and not on_failure.wants_restart(-9, 2)
    assert not on_failure.wants_restart(0, 0)
    with pytest.raises(ValueError):  # the compose reader turns it into a ComposeError naming file and service
        RestartPolicy.parse("sometimes")


def test_specs_from_compose(compose):
    specs, port = build_specs(compose, ROOT, port=5123, env={"FUSION_MODE": "near"}, only=["fusion"],
                              namespace="trial/3")
    assert port == 5123 and [s.name for s in specs] == ["router", "fusion"]
    router, fusion = specs
    assert router.argv[1:5] == ["-m", "common.router", "--listen", "tcp/127.0.0.1:5123"]
    assert router.argv[5:] == ["--config", str(ROOT / "zenoh" / "router.json5")]
    assert fusion.argv == [sys.executable, "-m", "services.fusion"]
    assert fusion.env["ZENOH_CONNECT"] == "tcp/127.0.0.1:5123"
    assert fusion.env["FUSION_MODE"] == "near" and fusion.env["AAV_NAMESPACE"] == "trial/3"
    assert fusion.env["FUSION_WINDOW"] == compose["services"]["fusion"]["environment"]["FUSION_WINDOW"]
    assert build_specs(compose, ROOT)[1] == 7447  # compose's port when none is given
    with pytest.raises(ComposeError):
        build_specs(compose, ROOT, only=["nope"])


def test_service_env_reaches_only_its_service_and_wins(compose):
    specs, _ = build_specs(compose, ROOT, port=5123, env={"EXPERT_CPUS": "0,1"},
                           service_env={"far_expert": {"EXPERT_CPUS": "1"}})
    by_name = {s.name: s for s in specs}
    assert by_name["far_expert"].env["EXPERT_CPUS"] == "1"
    assert by_name["near_expert"].env["EXPERT_CPUS"] == "0,1"
    with pytest.raises(ComposeError):
        Stack(COMPOSE, port=5123, service_env={"nope": {"A": "1"}})


def test_sink_prefixes_lines():
    out = io.StringIO()
    make_sink(out)("fusion", "up")
    assert out.getvalue() == "[fusion] up\n"


def test_launch_cli_rejects_bad_arguments():
    out = subprocess.run([sys.executable, "-m", "common.launch", "--env", "NOEQUALS"], cwd=ROOT,
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 2 and "KEY=VAL" in out.stderr


# ----------------------------------------------------------------- launcher, live


def test_stack_runs_a_real_service_restarts_it_and_leaves_nothing_behind():
    name = LIGHT
    ns = f"test/launch-{uuid.uuid4().hex[:8]}"
    key = Keys(ns).alive(name)
    lines = Lines()
    stack = Stack(COMPOSE, port=free_port(), only=[name], namespace=ns, log_sink=lines)
    assert stack.names == ["router", name] and stack.namespace == ns
    with stack:
        assert stack.alive() == {"router": True, name: True}
        with open_session(make_config("client", [stack.endpoint], **harness_login()), max_wait_s=10) as client:
            assert wait_token(client, key, present=True), f"{key} never appeared; {name} said: {lines.of(name)[-5:]}"

            health = subprocess.run([sys.executable, "-m", "common.health", name, "--connect", stack.endpoint,
                                     "--namespace", ns, "--user", HARNESS_USER, "--password", DEMO_HARNESS_PASSWORD],
                                    cwd=ROOT, capture_output=True, text=True, timeout=30)
            assert health.returncode == 0, health.stdout + health.stderr
            assert "alive" in health.stdout

            changes: list[zenoh.SampleKind] = []
            watch = client.liveliness().declare_subscriber(key, lambda sample: changes.append(sample.kind),
                                                           history=True)
            # the token's present state first: the router has the subscription, so it cannot miss the DELETE
            deadline = time.monotonic() + TOKEN_WAIT_S
            while not changes and time.monotonic() < deadline:
                time.sleep(0.05)
            assert changes == [zenoh.SampleKind.PUT], f"token history: {changes}"
            first_pid = stack.pids()[name]
            stack.kill(name)  # a crash: compose says unless-stopped, so it comes back
            assert stack.alive()[name] is False
            deadline = time.monotonic() + TOKEN_WAIT_S
            while changes[-2:] != [zenoh.SampleKind.DELETE, zenoh.SampleKind.PUT] and time.monotonic() < deadline:
                time.sleep(0.1)
            watch.undeclare()
            assert changes[1:] == [zenoh.SampleKind.DELETE, zenoh.SampleKind.PUT], f"token changes: {changes}"
            assert stack.pids()[name] != first_pid and stack.alive()[name]
        pgids = {pid for pid in stack.pids().values() if pid}
    assert stack.alive() == {"router": False, name: False}
    assert live_processes_in_groups(pgids) == []
    assert lines.of(name) and lines.of("router"), "child output did not reach the sink"


def test_health_fails_for_a_missing_token_and_a_missing_router():
    port = free_port()  # nothing listens there
    out = subprocess.run([sys.executable, "-m", "common.health", "fusion", "--connect", f"tcp/127.0.0.1:{port}",
                          "--timeout", "1"], cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert out.returncode == 1
    assert len(out.stdout.strip().splitlines()) == 1 and "not reachable" in out.stdout


ROUTER_ONLY = """
services:
  router:
    image: eclipse/zenoh:1.10.2
    ports: ["7447:7447"]
"""
# A child that ignores SIGTERM and leaves a grandchild in its process group.
STUBBORN = ("import signal, subprocess, sys, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
            "subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)']); "
            "print('ready', flush=True); time.sleep(60)")


def test_restart_policies_and_cap(tmp_path, caplog, monkeypatch):
    """on-failure:2 restarts twice then leaves it down; no never restarts; stop kills the stubborn."""
    monkeypatch.setattr("common.supervisor.GRACE_S", 0.5)
    (tmp_path / "compose.yaml").write_text(ROUTER_ONLY + f"""
  crash:
    command: ["python", "-c", "print('boom', flush=True); raise SystemExit(3)"]
    restart: on-failure:2
  once:
    command: ["python", "-c", "import os; print(os.environ['ZENOH_CONNECT'])"]
    environment:
      ZENOH_CONNECT: tcp/router:7447
    restart: "no"
  stubborn:
    command: ["python", "-c", "{STUBBORN}"]
""")
    lines = Lines()
    port = free_port()
    stack = Stack(tmp_path / "compose.yaml", port=port, log_sink=lines)
    with caplog.at_level("WARNING", logger="launch"), stack:
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and "crash exited with code 3; restart policy 'on-failure': leaving it down" \
                not in caplog.text:
            time.sleep(0.1)
        assert lines.of("crash") == ["boom"] * 3, caplog.text
        assert lines.of("once") == [f"tcp/127.0.0.1:{port}"]
        assert lines.of("stubborn") == ["ready"]
        assert stack.alive() == {"router": True, "crash": False, "once": False, "stubborn": True}
        pgids = {pid for pid in stack.pids().values() if pid}
        t0 = time.monotonic()
    assert time.monotonic() - t0 < 5.0
    assert "stubborn did not stop within the grace period" in caplog.text
    assert live_processes_in_groups(pgids) == []


def run_cli_until_ready(tmp_path: Path, sleeper: str, stop) -> tuple[subprocess.Popen, str, set[int]]:
    """``python -m common.launch`` on the router and a ``sleeper`` service; ``stop(cli)`` once the
    sleeper said ready. Returns the launcher, its output and the process groups it started."""
    (tmp_path / "compose.yaml").write_text(ROUTER_ONLY + f"""
  sleeper:
    command: ["python", "-c", "{sleeper}"]
    restart: always
""")
    cli = subprocess.Popen([sys.executable, "-m", "common.launch", str(tmp_path / "compose.yaml"),
                            "--port", str(free_port())], cwd=ROOT, stdout=subprocess.PIPE,
                           stderr=subprocess.STDOUT, text=True)
    output = []
    watchdog = threading.Timer(30, cli.kill)  # the read loop below must not hang the suite
    watchdog.start()
    try:
        for line in cli.stdout:
            output.append(line)
            if line.startswith("[sleeper] ready"):
                break
        output.append(stop(cli))
    finally:
        watchdog.cancel()
        cli.kill()
    text = "".join(output)
    pgids = {int(pid) for pid in re.findall(r"started \w+ \(pid (\d+)\)", text)}
    assert len(pgids) == 2, text
    return cli, text, pgids


def test_launch_cli_stops_everything_on_sigterm(tmp_path):
    def sigterm(cli):
        cli.send_signal(signal.SIGTERM)
        return cli.communicate(timeout=20)[0]

    sleeper = ("import subprocess, sys, time; subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)']); "
               "print('ready', flush=True); time.sleep(60)")
    cli, text, pgids = run_cli_until_ready(tmp_path, sleeper, sigterm)
    assert cli.returncode == 0, text
    assert live_processes_in_groups(pgids) == []


def test_kill_9_of_the_launcher_leaves_no_service(tmp_path):
    """Each child gets SIGTERM when the launcher dies (the parent-death signal), even by SIGKILL.

    (A grandchild outside the parent-death signal would outlive it: only children get it.)
    """
    def sigkill(cli):
        cli.kill()
        cli.wait()
        return ""

    _, _, pgids = run_cli_until_ready(tmp_path, "import time; print('ready', flush=True); time.sleep(60)", sigkill)
    deadline = time.monotonic() + 10
    while live_processes_in_groups(pgids) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert live_processes_in_groups(pgids) == [], "services outlived a kill -9 of the launcher"
