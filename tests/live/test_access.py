"""Who may command the vehicle: logins, access control and TLS, on real routers.

- compose gives every service its own login, the one zenoh/users.txt holds,
  and mounts that dictionary where zenoh/router.json5 names it;
- a router started like the launcher starts it (``python -m common.router
  --config zenoh/router.json5``) refuses a session with no login or a wrong
  one, and says so in one line;
- every user puts a marker on every key of the table in common/keys.py, in a
  one-chunk and a three-chunk namespace: a harness subscriber on ``**`` gets
  exactly one marker per key, the owner's (so the controller CAN command,
  and nobody else can);
- only the sim can serve ``{ns}/sim/reset``, only the harness can ask it;
  only a service can declare its own liveliness token, and the health check
  works with a service's login;
- a real lock-step landing (dual, every service a process, the launcher's
  ACL router) while a rogue logged in as ``fusion`` floods the command key
  with climb commands and the frame key with frames of the same trial: none
  reaches the vehicle's subscribers, and the vehicle lands on the pad;
- TLS on loopback with certificates generated here by ``openssl``: a client
  trusting the CA round-trips a sample, one trusting no CA or another CA is
  refused; with mutual TLS a client without a certificate is refused and the
  ACL tells clients apart by certificate common name.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest
import yaml
import zenoh

from common import keys as keys_module
from common.keys import OBSERVERS, SERVICES, VEHICLE_SERVICES, Keys
from common.launch import free_port
from common.mesh import MESH_USER
from common.pki import make_ca, make_signed
from common.messages import Frame, ResetRequest, VelocityCommand
from common.router import local_path
from common.session import (DEMO_HARNESS_PASSWORD, HARNESS_USER, add_args, config_from_args, make_config,
                            open_failure, open_session)
from experiments.landing.runner import LandingRunner, ModelConfig
from world.scene import make_scene
from tests.conftest import ROOT, ROUTER_READY_S, spawn, stop_process, wait_for_tcp

COMPOSE = ROOT / "compose.yaml"
ROUTER_CONFIG = ROOT / "zenoh" / "router.json5"
DICTIONARY = ROOT / "zenoh" / "users.txt"
USERS = (*SERVICES, *VEHICLE_SERVICES, *OBSERVERS, HARNESS_USER, MESH_USER)  # mesh: router B at router A
NAMESPACES = ("aav/0", "trials/dual/w1")  # one and several chunks: the rules must match both
SETTLE_S = 0.5  # after the expected samples, how long extra (forbidden) ones get to show up, s
WAIT_S = 10.0  # bound on any wait for samples that must arrive, s

# The landing: scene 10 has its pad on a 10.7 m roof, so 12 m above it is a short descent.
SCENE_SEED = 10
START_ABOVE_PAD_M = 12.0
MAX_ERROR_M = 0.5
TRIAL_WALL_S = 300.0  # wall-clock bound on the lock-step trial on two busy cores
ROGUE_PHASE = "rogue"  # marks the rogue's commands, so a watcher can count them
ROGUE_FRAME_SIDE = 64  # rogue frames are 64x64 (the sim's are 448x448): the watcher's marker
ROGUE_PERIOD_S = 0.05  # the rogue sends a command and a frame every 50 ms


# ----------------------------------------------------------------- helpers


def compose_services() -> dict:
    return yaml.safe_load(COMPOSE.read_text())["services"]


def dictionary() -> dict[str, str]:
    """zenoh/users.txt as user -> password (one ``user:password`` per line)."""
    return dict(line.split(":", 1) for line in DICTIONARY.read_text().splitlines())


def login(user: str) -> dict[str, str]:
    """make_config keywords of a user's demo login."""
    return {"user": user, "password": dictionary()[user]}


def session_as(endpoint: str, user: str) -> zenoh.Session:
    return open_session(make_config("client", [endpoint], **login(user)), max_wait_s=WAIT_S)


def owners(ns: str) -> dict[str, str]:
    """key -> publishing service, from the table in common/keys.py (the registry of keys)."""
    table = re.findall(r"^\| ``\{ns\}/([^`]+)``\s+\| (\w+)\s+\|", keys_module.__doc__, re.M)
    out = {f"{ns}/{suffix}": owner for suffix, owner in table if "<" not in suffix and "(" not in suffix}
    assert len(out) >= 8, f"common/keys.py's table parsed to {out}"
    return out


class Collector:
    """Samples of a subscription as (key, payload text), thread-safe."""

    def __init__(self):
        self.items: list[tuple[str, str]] = []
        self.lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes().decode("utf-8", "replace")))

    def snapshot(self) -> list[tuple[str, str]]:
        with self.lock:
            return list(self.items)


def wait_until(predicate, timeout_s: float = WAIT_S) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return predicate()


def put_until_seen(session: zenoh.Session, key: str, payload: str, seen: Collector) -> bool:
    """Put ``payload`` every 50 ms until ``seen`` holds a sample: a subscription
    just declared has reached the router only once something comes back."""
    def attempt() -> bool:
        session.put(key, payload)
        return bool(seen.snapshot())
    return wait_until(attempt)


def start_router(listen: str, config: Path, log_path: Path):
    """``python -m common.router`` as the launcher runs it; returns the process once it listens."""
    proc = spawn(["-m", "common.router", "--listen", listen, "--config", str(config)], log_path)
    try:
        wait_for_tcp(int(listen.rsplit(":", 1)[1]), proc, ROUTER_READY_S, log_path)
    except BaseException:
        stop_process(proc)
        raise
    return proc


@pytest.fixture(scope="module")
def acl_router(tmp_path_factory):
    """Endpoint of a router running the project's config (logins and ACL on)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = start_router(endpoint, ROUTER_CONFIG, tmp_path_factory.mktemp("acl") / "router.log")
    try:
        yield endpoint
    finally:
        stop_process(proc)


# ----------------------------------------------------------------- static


def test_every_service_logs_in_as_itself_with_a_dictionary_password():
    users = dictionary()
    assert set(users) == set(USERS), f"zenoh/users.txt has {sorted(users)}, expected {sorted(USERS)}"
    services = compose_services()
    for name in SERVICES:
        env = services[name]["environment"]
        assert env["ZENOH_USER"] == name, f"{name} logs in as {env.get('ZENOH_USER')!r}"
        assert env["ZENOH_PASSWORD"] == users[name], f"{name}: compose's password is not the dictionary's"
    assert users[HARNESS_USER] == DEMO_HARNESS_PASSWORD


def test_compose_mounts_the_dictionary_where_the_config_names_it():
    conf = zenoh.Config.from_file(str(ROUTER_CONFIG))
    named = json.loads(conf.get_json("transport/auth/usrpwd/dictionary_file"))
    mounts = dict(v.split(":")[1::-1] for v in compose_services()["router"]["volumes"])  # target -> source
    assert (ROOT / mounts[named]).resolve() == DICTIONARY
    assert local_path(named, ROUTER_CONFIG.parent) == DICTIONARY  # and the local router finds it too
    assert json.loads(conf.get_json("access_control/enabled")) is True
    assert json.loads(conf.get_json("access_control/default_permission")) == "deny"


def test_local_paths_of_config_files(tmp_path):
    assert local_path("/etc/zenoh/users.txt", tmp_path) == tmp_path / "users.txt"
    assert local_path("/etc/zenoh/tls/ca.pem", tmp_path) == tmp_path / "tls" / "ca.pem"
    assert local_path("certs/ca.pem", tmp_path) == tmp_path / "certs" / "ca.pem"
    assert local_path("/srv/ca.pem", tmp_path) == Path("/srv/ca.pem")


def test_router_names_a_missing_dictionary(tmp_path):
    config = tmp_path / "router.json5"
    config.write_text('{ transport: { auth: { usrpwd: { dictionary_file: "/etc/zenoh/nope.txt" } } } }')
    out = subprocess.run([sys.executable, "-m", "common.router", "--listen", f"tcp/127.0.0.1:{free_port()}",
                          "--config", str(config)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode != 0
    assert "transport/auth/usrpwd/dictionary_file" in out.stderr and str(tmp_path / "nope.txt") in out.stderr


SECURITY_ENV = ("ZENOH_USER", "ZENOH_PASSWORD", "ZENOH_TLS_ROOT_CA", "ZENOH_TLS_CERT", "ZENOH_TLS_KEY")


def _parse(argv: list[str]) -> argparse.Namespace:
    return add_args(argparse.ArgumentParser(prog="svc")).parse_args(argv)


def test_login_and_tls_options(monkeypatch, capsys, tmp_path):
    for name in SECURITY_ENV:
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("ZENOH_USER", "fusion")
    monkeypatch.setenv("ZENOH_PASSWORD", "pw")
    assert (_parse([]).user, _parse(["--user", "sim"]).user) == ("fusion", "sim")  # env, and the option wins
    conf = config_from_args(_parse([]))
    assert json.loads(conf.get_json("transport/auth/usrpwd/user")) == "fusion"
    monkeypatch.delenv("ZENOH_PASSWORD")
    with pytest.raises(SystemExit, match="--password"):  # half a login is one clear line, not a traceback
        config_from_args(_parse([]))
    missing = str(tmp_path / "ca.pem")
    with pytest.raises(SystemExit):
        _parse(["--tls-root-ca", missing])
    assert f"--tls-root-ca (env ZENOH_TLS_ROOT_CA): no such file {missing!r}" in capsys.readouterr().err
    (tmp_path / "me.pem").write_text("not checked here")
    with pytest.raises(SystemExit, match="--tls-key"):
        config_from_args(_parse(["--user", "sim", "--password", "pw", "--tls-cert", str(tmp_path / "me.pem")]))


# ----------------------------------------------------------------- logins and rules, live


@pytest.mark.parametrize("who", ["no login", "wrong password", "unknown user"])
def test_a_session_without_a_valid_login_is_refused(acl_router, who):
    creds = {"no login": {}, "wrong password": {"user": "controller", "password": "guess"},
             "unknown user": {"user": "intruder", "password": "x"}}[who]
    conf = make_config("client", [acl_router], **creds)
    with pytest.raises(zenoh.ZError) as e:
        zenoh.open(conf)
    message = open_failure(conf, e.value)
    assert "is up but refused the session" in message, message
    assert (repr(creds["user"]) if creds else "no login") in message


def test_only_the_owner_of_a_key_may_put_on_it(acl_router):
    expected = {(key, owner) for ns in NAMESPACES for key, owner in owners(ns).items()}
    seen = Collector()
    sessions = {u: session_as(acl_router, u) for u in USERS}
    # A session of its own: a session delivers its own puts to its own subscribers without the router.
    watcher = session_as(acl_router, HARNESS_USER)
    try:
        sub = watcher.declare_subscriber("**", seen)
        assert put_until_seen(sessions["controller"], Keys(NAMESPACES[0]).cmd, "probe", seen), \
            "the controller's put on the command key never reached the harness"
        time.sleep(SETTLE_S)
        with seen.lock:
            seen.items.clear()
        for user, session in sessions.items():
            for key in sorted({k for k, _ in expected}):
                session.put(key, user)
        assert wait_until(lambda: expected <= set(seen.snapshot())), \
            f"owners' markers missing: {sorted(expected - set(seen.snapshot()))}"
        time.sleep(SETTLE_S)
        got = seen.snapshot()
        assert sorted(got) == sorted(expected), f"forbidden puts delivered: {sorted(set(got) - expected)}"
        sub.undeclare()
    finally:
        for session in (*sessions.values(), watcher):
            session.close()


def answers(session: zenoh.Session, key: str, timeout_s: float = 1.0) -> list[str]:
    """The payloads of the replies to one query."""
    return [r.ok.payload.to_string() for r in session.get(key, timeout=timeout_s) if r.ok]


def test_only_the_sim_serves_reset_and_only_the_harness_asks(acl_router):
    reset = Keys(f"test/access-{uuid.uuid4().hex[:6]}").reset
    asked: list[str] = []
    # Servers and askers in separate sessions: a session answers its own queries without the router.
    servers = {u: session_as(acl_router, u) for u in ("sim", "fusion")}
    askers = {u: session_as(acl_router, u) for u in (HARNESS_USER, "fusion", "controller")}
    try:
        def serve(name):
            def on_query(query):
                asked.append(name)
                query.reply(reset, name)
            return on_query
        queryables = [session.declare_queryable(reset, serve(u)) for u, session in servers.items()]
        replies: list[str] = []
        deadline = time.monotonic() + WAIT_S
        while not replies and time.monotonic() < deadline:  # until the queryables have reached the router
            replies = answers(askers[HARNESS_USER], reset)
        assert replies == ["sim"], f"the harness's reset was answered by {replies}"
        for user in ("fusion", "controller"):
            assert answers(askers[user], reset) == [], f"{user} could reset the sim"
        assert set(asked) == {"sim"}, f"queries reached {asked}"
        for q in queryables:
            q.undeclare()
    finally:
        for session in (*servers.values(), *askers.values()):
            session.close()


def test_only_a_service_declares_its_own_token_and_health_works_with_its_login(acl_router):
    ns = f"test/access-{uuid.uuid4().hex[:6]}"
    keys = Keys(ns)
    with session_as(acl_router, "fusion") as fusion, session_as(acl_router, HARNESS_USER) as harness:
        tokens = [fusion.liveliness().declare_token(keys.alive(name)) for name in ("fusion", "sim")]
        assert wait_until(lambda: any(r.ok for r in harness.liveliness().get(keys.alive("fusion"), timeout=1.0)))
        alive = sorted(str(r.ok.key_expr) for r in harness.liveliness().get(keys.alive_any, timeout=1.0) if r.ok)
        assert alive == [keys.alive("fusion")], f"fusion could pose as the sim: {alive}"

        def health(user: str, password: str) -> subprocess.CompletedProcess:
            env = {"ZENOH_USER": user, "ZENOH_PASSWORD": password}
            return subprocess.run([sys.executable, "-m", "common.health", "fusion", "--connect", acl_router,
                                   "--namespace", ns, "--timeout", "3"], cwd=ROOT, capture_output=True, text=True,
                                  timeout=60, env={**os.environ, **env})

        ok = health("fusion", dictionary()["fusion"])  # as compose runs it: in the container, with its login
        assert ok.returncode == 0 and "alive" in ok.stdout, ok.stdout + ok.stderr
        bad = health("fusion", "guess")
        assert bad.returncode == 1 and len(bad.stdout.strip().splitlines()) == 1, bad.stdout + bad.stderr
        assert "refused the session" in bad.stdout and "'fusion'" in bad.stdout
        for t in tokens:
            t.undeclare()


# ----------------------------------------------------------------- a landing under attack


class Rogue:
    """A session flooding the command and frame keys with messages of the trial, in a thread."""

    def __init__(self, session: zenoh.Session, keys: Keys, trial: str):
        self.session, self.keys, self.trial = session, keys, trial
        self.sent = 0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="rogue", daemon=True)

    def _run(self) -> None:
        side = ROGUE_FRAME_SIDE
        seq = 0
        while not self.stop.wait(ROGUE_PERIOD_S):
            # Climb hard: obeyed, it would take the vehicle away from the pad.
            cmd = VelocityCommand(seq=seq, trial=self.trial, vz=3.0, vx=2.0, phase=ROGUE_PHASE)
            frame = Frame(seq=seq, trial=self.trial, width=side, height=side, data=bytes(side * side * 3),
                          fx=side / 2, fy=side / 2, cx=side / 2, cy=side / 2)
            self.session.put(self.keys.cmd, cmd.encode())
            self.session.put(self.keys.frame, frame.encode())
            self.sent += 1
            seq = (seq + 1) % 400  # the seqs a short trial goes through

    def __enter__(self) -> "Rogue":
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.thread.join()


class Watch:
    """What the vehicle's subscribers get on the command and frame keys, counted by sender."""

    def __init__(self, session: zenoh.Session, keys: Keys):
        self.lock = threading.Lock()
        self.rogue_cmds = self.rogue_frames = self.cmds = self.frames = 0
        self.subs = [session.declare_subscriber(keys.cmd, self._cmd),
                     session.declare_subscriber(keys.frame, self._frame)]

    def _cmd(self, sample) -> None:
        cmd = VelocityCommand.decode(sample.payload.to_bytes(), str(sample.key_expr))
        with self.lock:
            self.cmds += 1
            self.rogue_cmds += cmd.phase == ROGUE_PHASE

    def _frame(self, sample) -> None:
        frame = Frame.decode(sample.payload.to_bytes(), str(sample.key_expr))
        with self.lock:
            self.frames += 1
            self.rogue_frames += frame.width == ROGUE_FRAME_SIDE


def test_a_rogue_cannot_command_the_vehicle_or_feed_it_frames(tmp_path, record_property):
    pad = make_scene(SCENE_SEED).pad
    trial = "access-rogue"
    req = ResetRequest(trial=trial, x=pad.x + 2.0, y=pad.y - 2.0, z=pad.z + START_ABOVE_PAD_M, scene_seed=SCENE_SEED,
                       helipad_x=pad.x, helipad_y=pad.y, time_limit_s=60.0)
    log_path = tmp_path / "stack.log"
    t0 = time.monotonic()
    with LandingRunner(ModelConfig("dual"), compose=COMPOSE, namespace="test/access/rogue",
                       log_path=log_path) as runner:
        endpoint, keys = runner.stack.endpoint, runner.keys
        with pytest.raises(zenoh.ZError):
            zenoh.open(make_config("client", [endpoint]))  # no login: not even connected
        with session_as(endpoint, HARNESS_USER) as watcher, session_as(endpoint, "fusion") as rogue_session:
            watch = Watch(watcher, keys)
            with Rogue(rogue_session, keys, trial) as rogue:
                r = runner.fly(req, wall_timeout_s=TRIAL_WALL_S)
            time.sleep(SETTLE_S)
            # The positive control: the controller's login does reach the vehicle's subscribers.
            with session_as(endpoint, "controller") as controller:
                before = watch.cmds
                controller.put(keys.cmd, VelocityCommand(seq=10**6, trial="after-the-trial").encode())
                assert wait_until(lambda: watch.cmds > before), "a put as the controller did not arrive"
    summary = (f"{r.outcome} error {r.error_m:.2f} m at {r.touchdown}, {r.frames} frames; rogue sent {rogue.sent} "
               f"cmd+frame pairs, delivered {watch.rogue_cmds} cmds and {watch.rogue_frames} frames; "
               f"{time.monotonic() - t0:.0f} s")
    print(f"\n{summary}")
    record_property("rogue_landing", summary)
    assert rogue.sent > 20, summary
    assert watch.rogue_cmds == 0 and watch.rogue_frames == 0, summary
    assert watch.frames > 10 and watch.cmds > 10, f"the legit services' messages did not flow: {summary}"
    assert r.outcome == "touchdown" and r.success, f"{summary}; {r.reason}; see {log_path}"
    assert r.error_m <= MAX_ERROR_M, summary


# ----------------------------------------------------------------- TLS on loopback


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> Path:
    """A CA, a server certificate for localhost, two client certificates, and a second, unrelated CA."""
    assert shutil.which("openssl"), "the TLS tests generate their certificates with the openssl binary"
    d = tmp_path_factory.mktemp("pki")
    make_ca(d, "ca", days=2)
    make_ca(d, "other-ca", days=2)
    make_signed(d, "localhost", server_names=["localhost", "127.0.0.1"], days=2)
    for client in ("controller", "rogue"):
        make_signed(d, client, client=True, days=2)
    return d


def _tls_router(pki: Path, tmp_path: Path, tls: dict | None = None, acl: dict | None = None, logins: bool = False):
    """A router on tls/localhost:PORT whose config names its files relative to itself.

    ``tls``: more transport/link/tls entries; ``acl``: an access_control
    section; ``logins``: require the project's logins (zenoh/users.txt).
    """
    config = pki / f"router-{uuid.uuid4().hex[:6]}.json5"
    doc = {"transport": {"link": {"tls": {"listen_certificate": "localhost.pem", "listen_private_key": "localhost.key",
                                          **(tls or {})}}}}
    if logins:
        doc["transport"]["auth"] = {"usrpwd": {"dictionary_file": str(DICTIONARY)}}
    if acl:
        doc["access_control"] = acl
    config.write_text(json.dumps(doc))
    endpoint = f"tls/localhost:{free_port()}"
    return endpoint, start_router(endpoint, config, tmp_path / "router.log")


def _round_trip(a: zenoh.Session, b: zenoh.Session, key: str) -> list[str]:
    seen = Collector()
    sub = a.declare_subscriber(key, seen)
    put_until_seen(b, key, "over tls", seen)
    sub.undeclare()
    return [payload for _, payload in seen.snapshot()]


def test_tls_round_trip_with_the_ca_and_refusal_without(pki, tmp_path):
    endpoint, router = _tls_router(pki, tmp_path, logins=True)  # logins work over TLS as over TCP
    try:
        trusting = make_config("client", [endpoint], tls_root_ca=str(pki / "ca.pem"), **login(HARNESS_USER))
        with open_session(trusting, max_wait_s=WAIT_S) as a, open_session(trusting, max_wait_s=WAIT_S) as b:
            assert "over tls" in _round_trip(a, b, "test/tls/hello")
        with pytest.raises(zenoh.ZError):
            zenoh.open(make_config("client", [endpoint], tls_root_ca=str(pki / "ca.pem")))  # the CA but no login
        for ca in (None, str(pki / "other-ca.pem")):
            conf = make_config("client", [endpoint], tls_root_ca=ca, **login(HARNESS_USER))
            with pytest.raises(zenoh.ZError) as e:
                zenoh.open(conf)
            message = open_failure(conf, e.value)
            assert "refused the session" in message and "root CA" in message and (ca or "none given") in message
    finally:
        stop_process(router)


def test_mutual_tls_and_acl_by_certificate_name(pki, tmp_path):
    acl = {"enabled": True, "default_permission": "deny",
           "rules": [{"id": "deliver", "messages": ["put", "declare_subscriber"], "flows": ["egress"],
                      "permission": "allow", "key_exprs": ["**"]},
                     {"id": "observe", "messages": ["declare_subscriber"], "flows": ["ingress"],
                      "permission": "allow", "key_exprs": ["**"]},
                     {"id": "command", "messages": ["put"], "flows": ["ingress"], "permission": "allow",
                      "key_exprs": ["**/controller/cmd"]}],
           "subjects": [{"id": "everyone", "cert_common_names": ["controller", "rogue"]},
                        {"id": "controller", "cert_common_names": ["controller"]}],
           "policies": [{"rules": ["deliver", "observe"], "subjects": ["everyone"]},
                        {"rules": ["command"], "subjects": ["controller"]}]}
    endpoint, router = _tls_router(pki, tmp_path, tls={"root_ca_certificate": "ca.pem", "enable_mtls": True}, acl=acl)
    ca = str(pki / "ca.pem")

    def as_cert(name: str) -> zenoh.Config:
        return make_config("client", [endpoint], tls_root_ca=ca, tls_cert=str(pki / f"{name}.pem"),
                           tls_key=str(pki / f"{name}.key"))
    try:
        with pytest.raises(zenoh.ZError):
            zenoh.open(make_config("client", [endpoint], tls_root_ca=ca))  # no client certificate
        key = Keys("aav/0").cmd
        with open_session(as_cert("rogue"), max_wait_s=WAIT_S) as rogue, \
                open_session(as_cert("controller"), max_wait_s=WAIT_S) as controller, \
                open_session(as_cert("rogue"), max_wait_s=WAIT_S) as watcher:
            seen = Collector()
            sub = watcher.declare_subscriber(key, seen)
            assert put_until_seen(controller, key, "controller", seen), "the controller's certificate may not command"
            rogue.put(key, "rogue")
            time.sleep(SETTLE_S)
            assert {payload for _, payload in seen.snapshot()} == {"controller"}
            sub.undeclare()
    finally:
        stop_process(router)
