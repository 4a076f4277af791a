"""A landing across two hosts joined by a mesh of Zenoh routers, on this machine.

    python -m bench.mesh [--scene-seed S] [--helipad X,Y] [--start X,Y,Z] [--pings N] [--out FILE]

The two hosts of compose.mesh.yaml are two Linux network namespaces joined
by a veth pair (host A 10.77.0.1, host B 10.77.0.2): host A runs router_a,
sim, fusion and controller (profile host-a), host B router_b and both
experts (profile host-b), every process as compose.mesh.yaml says (router
configs zenoh/mesh/router_*.json5, certificates made fresh by
:mod:`common.pki`, ``host-a.example`` resolved to host A in host B's
``/etc/netns/<B>/hosts``). Router B connects to router A over mutual TLS.

Measured in one run:

1. the same lock-step trial flown on one router (compose.yaml, this
   namespace) and through the mesh (the harness on host A): the two rows
   compare field by field;
2. the latency a router hop adds: round trips from host A to an echo on
   host B (two routers on the path) and to an echo on host A (one router),
   ``--pings`` each with a 64 B payload and with one camera frame
   (448x448 RGB, 602 KB); added one-way latency per hop =
   (RTT through the mesh - RTT on one router) / 2, medians and p99;
3. the rules across the mesh: a client on host B logged in as near_expert
   that puts on ``controller/cmd`` is never delivered on host A (its puts on
   its own detections key are, as a control), and a client on host B that
   dials router A's TLS port without a certificate is refused.

Needs root (``ip netns``); says so in one line otherwise. The last line is

    mesh_landed=<bool> same_row=<bool> hop_ms_p50=<n> hop_frame_ms_p50=<n> rogue_delivered=<n>
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from contextlib import ExitStack, contextmanager
from dataclasses import asdict
from pathlib import Path

from common.argtypes import floats, join_negative_values, non_negative_int, positive_int
from common.compose import build_specs, load_compose
from common.mesh import HOST_A, MESH_PORT, ROUTER_B_CN, SERVICE_PORT
from common.pki import make_mesh_pki
from common.signals import stop_on_signals
from common.supervisor import ProcessSpec, Supervisor

log = logging.getLogger("bench.mesh")

ROOT = Path(__file__).resolve().parents[1]
MESH_COMPOSE = ROOT / "compose.mesh.yaml"
ADDR_A, ADDR_B, PREFIX = "10.77.0.1", "10.77.0.2", 30  # the veth pair's addresses
NAMESPACE = "mesh/dual"  # AAV_NAMESPACE of the mesh's stack
BASELINE_NAMESPACE = "mesh/baseline"
PROBE = "mesh-probe"  # key prefix of the latency probes and the rogue
FRAME_BYTES = 448 * 448 * 3  # one raw camera frame
SMALL_BYTES = 64
WARMUP_PINGS = 10
DEFAULT_PINGS = 200
PONG_TIMEOUT_S = 2.0
ROLE_TIMEOUT_S = 600.0  # the harness role on host A: stack ready + one landing + the probes, s
COMPARED = ("outcome", "success", "touchdown", "error_m", "touchdown_vz", "sim_time_s", "frames", "selections")
# The e2e test's start: 23 m above the pad's roof in scene 3, a one-minute descent.
DEFAULT_SCENE, DEFAULT_PAD, DEFAULT_START, TIME_LIMIT_S = 3, (-80.0, 75.0), (-70.0, 65.0, 40.0), 90.0


class MeshUnavailable(RuntimeError):
    """Network namespaces cannot be made here (not root, no ``ip``, no netns support)."""


# ----------------------------------------------------------------- two hosts on one machine


def _ip(*args: str) -> None:
    out = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    if out.returncode != 0:
        raise MeshUnavailable(f"ip {' '.join(args)}: {out.stderr.strip() or 'failed'}")


@contextmanager
def two_hosts(tag: str | None = None):
    """Network namespaces ``(A, B)`` joined by a veth pair, removed on exit."""
    if os.geteuid() != 0:
        raise MeshUnavailable("network namespaces need root (ip netns); run as root or in a privileged container")
    if shutil.which("ip") is None:
        raise MeshUnavailable("the ip command (iproute2) is not on PATH")
    tag = tag or str(os.getpid() % 100000)
    a, b = f"lzmesh-a{tag}", f"lzmesh-b{tag}"
    hosts_dir = Path("/etc/netns") / b
    made: list[str] = []
    try:
        for ns in (a, b):
            # One left by a run that was killed (same tag) is ours: remove it rather than fail.
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=30)
            _ip("netns", "add", ns)
            made.append(ns)
        _ip("link", "add", f"lzva{tag}", "netns", a, "type", "veth", "peer", "name", f"lzvb{tag}", "netns", b)
        for ns, dev, addr in ((a, f"lzva{tag}", ADDR_A), (b, f"lzvb{tag}", ADDR_B)):
            _ip("-n", ns, "addr", "add", f"{addr}/{PREFIX}", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
            _ip("-n", ns, "link", "set", "lo", "up")
        # ip netns exec bind-mounts /etc/netns/<ns>/hosts over /etc/hosts: host B finds host A by name.
        hosts_dir.mkdir(parents=True, exist_ok=True)
        (hosts_dir / "hosts").write_text(f"127.0.0.1 localhost\n::1 localhost\n{ADDR_A} {HOST_A}\n")
        yield a, b
    finally:
        for ns in made:  # deleting a namespace deletes its end of the veth pair, and so the pair
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=30)
        shutil.rmtree(hosts_dir, ignore_errors=True)


def in_ns(ns: str, argv: list[str]) -> list[str]:
    return ["ip", "netns", "exec", ns, *argv]


# ----------------------------------------------------------------- the stack on both hosts


def host_specs(profile: str, ns: str, work: Path, env: dict[str, str]) -> list[ProcessSpec]:
    """compose.mesh.yaml's processes of ``profile``, run in ``ns``, the router's config copied to ``work``."""
    specs, _ = build_specs(load_compose(MESH_COMPOSE), ROOT, port=SERVICE_PORT, env=env, namespace=NAMESPACE,
                           profile=profile)
    out = []
    for spec in specs:
        argv = list(spec.argv)
        if spec.router:  # its config beside the fresh certificates and the login dictionary
            i = argv.index("--config") + 1
            copy = work / Path(argv[i]).name
            shutil.copy(argv[i], copy)
            argv[i] = str(copy)
        out.append(ProcessSpec(spec.name, in_ns(ns, argv), spec.env, spec.restart))
    return out


def prepare(work: Path) -> None:
    """Certificates and the login dictionary where the routers' configs look (``/etc/zenoh/...`` -> ``work/...``)."""
    make_mesh_pki(work / "tls", [HOST_A, ADDR_A], days=2)
    shutil.copy(ROOT / "zenoh" / "users.txt", work / "users.txt")


def _request(args) -> dict:
    from common.messages import ResetRequest

    req = ResetRequest(trial="mesh-0", x=args.start[0], y=args.start[1], z=args.start[2], scene_seed=args.scene_seed,
                       helipad_x=args.helipad[0], helipad_y=args.helipad[1], time_limit_s=TIME_LIMIT_S)
    return asdict(req)


def _row(r) -> dict:
    from experiments.landing.runner import result_dict

    return result_dict(r, with_track=False)


def fly_baseline(request: dict, log_path: Path) -> dict:
    """The trial on one router: compose.yaml's stack in this namespace."""
    from common.messages import ResetRequest
    from experiments.landing.runner import LandingRunner, ModelConfig

    with LandingRunner(ModelConfig("dual"), compose=ROOT / "compose.yaml", namespace=BASELINE_NAMESPACE,
                       log_path=log_path) as runner:
        return _row(runner.fly(ResetRequest(**request)))


def run(args, work: Path) -> dict:
    """Everything of the module docstring; returns the report."""
    from experiments.landing.runner import ModelConfig
    from services.fusion.gates import HARNESS_ENV

    request = _request(args)
    env = {**ModelConfig("dual").env(), HARNESS_ENV: "1"}
    with open(work / "mesh.log", "a") as mesh_log, two_hosts() as hosts:
        log.info("1/3 the trial on one router (compose.yaml)")
        baseline = fly_baseline(request, work / "baseline.log")
        prepare(work)
        log.info("2/3 the trial through the mesh (hosts %s, %s); 3/3 the probes", *hosts)
        result = fly_mesh(hosts, work, env, request, args.pings, mesh_log)
    result["baseline"] = baseline
    result["same_row"] = all(baseline.get(k) == result["mesh"].get(k) for k in COMPARED)
    result["request"] = request
    return result


def fly_mesh(hosts: tuple[str, str], work: Path, env: dict, request: dict, pings: int, mesh_log) -> dict:
    """Both hosts' stacks, the echoes and the rogue up; the harness role on host A; its report."""
    a, b = hosts
    me = [sys.executable, "-m", "bench.mesh"]
    with ExitStack() as stack:
        specs = host_specs("host-a", a, work, env) + host_specs("host-b", b, work, env)
        supervisor = Supervisor(specs, cwd=ROOT, sink=lambda name, line: mesh_log.write(f"[{name}] {line}\n"))
        supervisor.start()
        stack.callback(supervisor.stop)
        helpers = [subprocess.Popen(in_ns(ns, me + ["--role", "echo", "--target", t]), cwd=ROOT,
                                    stdout=subprocess.DEVNULL, stderr=mesh_log) for ns, t in ((a, "a"), (b, "b"))]
        rogue = subprocess.Popen(in_ns(b, me + ["--role", "rogue", "--work", str(work)]), cwd=ROOT,
                                 stdout=subprocess.PIPE, stderr=mesh_log, text=True)
        stack.callback(_stop, [*helpers, rogue])
        inner = subprocess.run(in_ns(a, me + ["--role", "harness", "--request", json.dumps(request),
                                              "--pings", str(pings)]),
                               cwd=ROOT, capture_output=True, text=True, timeout=ROLE_TIMEOUT_S)
        mesh_log.write(inner.stderr)
        if inner.returncode != 0:
            tail = (inner.stderr.strip().splitlines() or ["no output"])[-1]
            raise RuntimeError(f"the harness on host A failed ({inner.returncode}): {tail}; see {work / 'mesh.log'}")
        result = json.loads(inner.stdout.strip().splitlines()[-1])
        _stop([rogue])
        lines = (rogue.stdout.read() or "").strip().splitlines()
        result["rogue"] = json.loads(lines[0]) if lines else {}
    return result


def _stop(procs) -> None:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in procs:
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()


# ----------------------------------------------------------------- the roles inside the hosts

def _probe_keys(target: str) -> tuple[str, str]:
    # Under the harness's own rule (it may put only a trial's mission): no extra login for the probes.
    return f"{PROBE}/{target}/ping/mission/pad_prior", f"{PROBE}/{target}/pong/mission/pad_prior"


def _local_session(**login):
    from common.session import harness_login, make_config, open_session

    return open_session(make_config("client", [f"tcp/127.0.0.1:{SERVICE_PORT}"], **(login or harness_login())),
                        max_wait_s=60)


def role_echo(target: str) -> None:
    """Answer every ping on ``target``'s key with the same payload, until SIGTERM."""
    ping, pong = _probe_keys(target)
    session = _local_session()
    publisher = session.declare_publisher(pong)
    session.declare_subscriber(ping, lambda s: publisher.put(s.payload))
    _wait_for_sigterm()
    session.close()


def _wait_for_sigterm() -> None:
    stop = stop_on_signals()
    stop.wait(ROLE_TIMEOUT_S)


def round_trips(session, target: str, size: int, n: int) -> list[float]:
    """``n`` round trips (ms) of a ``size``-byte payload to ``target``'s echo, after a warm-up."""
    import threading

    ping, pong = _probe_keys(target)
    got = threading.Event()
    sub = session.declare_subscriber(pong, lambda s: got.set())
    publisher = session.declare_publisher(ping)
    payload = os.urandom(size)
    deadline = time.monotonic() + 30.0
    while True:  # the echo may still be connecting
        got.clear()
        publisher.put(payload)
        if got.wait(0.5):
            break
        if time.monotonic() > deadline:
            raise RuntimeError(f"no echo on host {target.upper()} answered within 30 s")
    rtts = []
    for i in range(WARMUP_PINGS + n):
        got.clear()
        t0 = time.perf_counter()
        publisher.put(payload)
        if not got.wait(PONG_TIMEOUT_S):
            raise RuntimeError(f"ping {i} to host {target.upper()} ({size} B) unanswered after {PONG_TIMEOUT_S} s")
        if i >= WARMUP_PINGS:
            rtts.append((time.perf_counter() - t0) * 1000.0)
    sub.undeclare()
    publisher.undeclare()
    return rtts


def _stats(ms: list[float]) -> dict:
    import numpy as np

    return {"p50": round(float(np.median(ms)), 3), "p99": round(float(np.percentile(ms, 99)), 3), "n": len(ms)}


def latency(session, pings: int) -> dict:
    """RTTs to host A's echo (one router) and host B's (two), and the added one-way ms per hop."""
    out = {}
    for name, size in (("small", SMALL_BYTES), ("frame", FRAME_BYTES)):
        local, mesh = round_trips(session, "a", size, pings), round_trips(session, "b", size, pings)
        s_local, s_mesh = _stats(local), _stats(mesh)
        out[name] = {"bytes": size, "rtt_one_router_ms": s_local, "rtt_mesh_ms": s_mesh,
                     "hop_ms_p50": round((s_mesh["p50"] - s_local["p50"]) / 2, 3),
                     "hop_ms_p99": round((s_mesh["p99"] - s_local["p99"]) / 2, 3)}
    return out


def watch_rogue(session, seconds: float = 3.0) -> dict:
    """What host A receives of the rogue on host B: forbidden commands and allowed control puts."""
    seen = {"cmd": 0, "control": 0}
    subs = [session.declare_subscriber(f"{PROBE}/controller/cmd", lambda s: seen.__setitem__("cmd", seen["cmd"] + 1)),
            session.declare_subscriber(f"{PROBE}/expert/near/detections",
                                       lambda s: seen.__setitem__("control", seen["control"] + 1))]
    time.sleep(seconds)
    for s in subs:
        s.undeclare()
    return seen


def role_harness(request: dict, pings: int) -> dict:
    """On host A: fly the trial through the mesh, then the probes; one JSON line."""
    from common.messages import ResetRequest
    from experiments.landing.runner import LandingRunner, ModelConfig

    with LandingRunner(ModelConfig("dual"), compose=ROOT / "compose.yaml", namespace=NAMESPACE,
                       router_port=SERVICE_PORT, start_services=False, ready_timeout_s=240.0) as runner:
        row = _row(runner.fly(ResetRequest(**request)))
        return {"mesh": row, "latency": latency(runner.session, pings), "rogue_seen": watch_rogue(runner.session)}


def role_rogue(work: Path) -> dict:
    """On host B: dial router A's TLS port without a certificate (must be refused), then put as
    near_expert on the controller's key (must not reach host A) and on its own (must), until SIGTERM."""
    _wait_listening(HOST_A, MESH_PORT)
    # The control: router B's own certificate is accepted, so the refusal is the missing certificate's.
    print(json.dumps({"no_cert_refused": not _dial_router_a(work, None),
                      "router_b_cert_accepted": _dial_router_a(work, ROUTER_B_CN)}), flush=True)
    compose = load_compose(ROOT / "compose.yaml")["services"]["near_expert"]["environment"]
    session = _local_session(user=compose["ZENOH_USER"], password=compose["ZENOH_PASSWORD"])
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    while not stop:
        session.put(f"{PROBE}/controller/cmd", b"rogue")
        session.put(f"{PROBE}/expert/near/detections", b"control")
        time.sleep(0.05)
    session.close()
    return {}


def _dial_router_a(work: Path, cert: str | None) -> bool:
    """Whether router A's TLS port accepts a session that trusts the CA and presents ``cert`` (a name in tls/)."""
    import zenoh

    from common.session import harness_login, make_config

    tls = work / "tls"
    files = {"tls_cert": str(tls / f"{cert}.pem"), "tls_key": str(tls / f"{cert}.key")} if cert else {}
    conf = make_config("client", [f"tls/{HOST_A}:{MESH_PORT}"], tls_root_ca=str(tls / "ca.pem"), **files,
                       **harness_login())
    try:
        zenoh.open(conf).close()
        return True
    except zenoh.ZError:
        return False


def _wait_listening(host: str, port: int, timeout_s: float = 60.0) -> None:
    import socket

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            socket.create_connection((host, port), timeout=1.0).close()
            return
        except OSError:
            if time.monotonic() > deadline:
                raise RuntimeError(f"nothing listens on {host}:{port} after {timeout_s:.0f} s") from None
            time.sleep(0.2)


# ----------------------------------------------------------------- command line


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m bench.mesh", description=__doc__.splitlines()[0])
    p.add_argument("--scene-seed", type=non_negative_int("--scene-seed"), default=DEFAULT_SCENE,
                   help="city of the trial (default %(default)s)")
    p.add_argument("--helipad", type=floats(2, "--helipad"), default=DEFAULT_PAD,
                   help="pad position X,Y, m (default %(default)s)")
    p.add_argument("--start", type=floats(3, "--start"), default=DEFAULT_START,
                   help="start X,Y,Z (Z above the ground), m (default %(default)s)")
    p.add_argument("--pings", type=positive_int("--pings"), default=DEFAULT_PINGS,
                   help="round trips per payload size and host (default %(default)s)")
    p.add_argument("--out", type=Path, default=None, help="write the report (JSON) here")
    p.add_argument("--keep", type=Path, default=None,
                   help="work in this directory and keep it (certificates, configs, logs); default a temporary one")
    p.add_argument("--role", choices=("harness", "echo", "rogue"), default=None, help=argparse.SUPPRESS)
    p.add_argument("--target", choices=("a", "b"), default="a", help=argparse.SUPPRESS)
    p.add_argument("--request", default=None, help=argparse.SUPPRESS)
    p.add_argument("--work", type=Path, default=None, help=argparse.SUPPRESS)
    return p.parse_args(join_negative_values(sys.argv[1:] if argv is None else list(argv)))


def summary_line(report: dict) -> str:
    lat = report["latency"]
    return (f"mesh_landed={report['mesh']['success']} same_row={report['same_row']} "
            f"hop_ms_p50={lat['small']['hop_ms_p50']} hop_frame_ms_p50={lat['frame']['hop_ms_p50']} "
            f"rogue_delivered={report['rogue_seen']['cmd']}")


def main(argv=None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level="INFO", format="%(asctime)s bench.mesh %(levelname)s: %(message)s")
    if args.role == "harness":
        print(json.dumps(role_harness(json.loads(args.request), args.pings)), flush=True)
        return 0
    if args.role == "echo":
        role_echo(args.target)
        return 0
    if args.role == "rogue":
        role_rogue(args.work)
        return 0
    with tempfile.TemporaryDirectory(prefix="mesh-") as tmp:
        work = args.keep or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        try:
            report = run(args, work)
        except MeshUnavailable as e:
            log.error("%s", e)
            return 2
        except (RuntimeError, subprocess.TimeoutExpired) as e:
            log.error("%s", e)
            return 1
    text = json.dumps(report, indent=2)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    print(text)
    print(summary_line(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
