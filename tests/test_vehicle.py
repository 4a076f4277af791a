"""Off the simulator: compose.vehicle.yaml is right, and a simulated landing can be watched over MAVLink.

``experiments.landing.land --mavlink udpout:...`` runs the bridge of
compose.vehicle.yaml beside the lock-step stack; a pymavlink listener in the
test receives a LANDING_TARGET per fused target, stamped with sim time.
"""
from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink loads: the bridge speaks MAVLink 2

import importlib  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import threading  # noqa: E402

import pytest  # noqa: E402
import yaml  # noqa: E402
from pymavlink import mavutil  # noqa: E402

from common.keys import VEHICLE_SERVICES  # noqa: E402
from common.launch import build_specs, free_port, load_compose  # noqa: E402
from services.sim.scene import make_scene  # noqa: E402
from tests.conftest import ROOT  # noqa: E402

COMPOSE = ROOT / "compose.vehicle.yaml"
LAND_S = 400.0  # start-up of five services and a short lock-step landing on two busy cores, s
SCENE_SEED = 10  # pad on a 10.7 m roof: 12 m above it is a short descent (as tests/test_access.py)
PARSERS = {"camera": "services.camera.__main__", "far_expert": "services.expert.node",
           "near_expert": "services.expert.node", "fusion": "services.fusion.__main__",
           "mavlink_bridge": "services.mavlink_bridge.__main__", "controller": "services.controller.__main__"}


def _services() -> dict:
    return yaml.safe_load(COMPOSE.read_text())["services"]


def test_the_vehicle_stack_has_no_sim_and_reads_the_camera_and_the_autopilot():
    services = _services()
    assert set(services) == {"router", "camera", "far_expert", "near_expert", "fusion", "mavlink_bridge", "controller"}
    assert set(VEHICLE_SERVICES) <= set(services)
    for e in ("far_expert", "near_expert"):
        assert services[e]["environment"]["EXPERT_FRAME_SOURCE"] == "camera"
    assert services["controller"]["environment"]["CONTROLLER_STATE_SOURCE"] == "mavlink"
    assert services["mavlink_bridge"]["environment"]["MAVLINK_OFFBOARD"] == ""  # targets only, unless asked
    cam = services["camera"]["environment"]["CAMERA_SIZE"].split("x")
    fus = services["fusion"]["environment"]
    assert cam == [fus["FUSION_FRAME_WIDTH"], fus["FUSION_FRAME_HEIGHT"]]  # the gate's image centre is the frame's


def test_every_vehicle_service_logs_in_as_itself_with_the_dictionary_password():
    users = dict(line.split(":", 1) for line in (ROOT / "zenoh" / "users.txt").read_text().splitlines())
    for name, svc in _services().items():
        if name == "router":
            continue
        env = svc["environment"]
        assert env["ZENOH_USER"] == name and env["ZENOH_PASSWORD"] == users[name], name


@pytest.mark.parametrize("name", sorted(PARSERS))
def test_every_value_compose_gives_a_service_is_one_its_command_line_accepts(name, monkeypatch):
    env = {k: str(v) for k, v in _services()[name]["environment"].items()}
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    module = importlib.import_module(PARSERS[name])
    args = module.parse_args(name.split("_")[0], []) if name.endswith("_expert") else module.parse_args([])
    assert args.namespace == env["AAV_NAMESPACE"]


def test_the_launcher_reads_the_vehicle_compose_file():
    specs, port = build_specs(load_compose(COMPOSE), ROOT, port=17447)
    assert [s.name for s in specs] == ["router", "camera", "far_expert", "near_expert", "fusion", "mavlink_bridge",
                                       "controller"]
    assert all(s.env["ZENOH_CONNECT"] == "tcp/127.0.0.1:17447" for s in specs if not s.router)


def test_land_with_mavlink_sends_landing_targets_in_sim_time(tmp_path):
    port = free_port()
    listener = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1, source_component=1,
                                          dialect="common")
    got, stop = [], threading.Event()

    def receive():
        while not stop.is_set():
            m = listener.recv_match(type="LANDING_TARGET", blocking=True, timeout=0.2)
            if m is not None:
                got.append(m)

    rx = threading.Thread(target=receive, daemon=True)
    rx.start()
    pad = make_scene(SCENE_SEED).pad
    start = f"{pad.x + 2.0},{pad.y - 2.0},{pad.z + 12.0}"
    try:
        r = subprocess.run([sys.executable, "-m", "experiments.land", "--model", "dual", "--start", start,
                            "--scene-seed", str(SCENE_SEED), "--time-limit-s", "60", "--log", str(tmp_path / "land.log"),
                            "--mavlink", f"udpout:127.0.0.1:{port}"], cwd=ROOT, capture_output=True, text=True,
                           timeout=LAND_S)
    finally:
        stop.set()
        rx.join(2)
        listener.close()
    assert r.returncode == 0 and "touchdown_error_m=" in r.stdout, r.stdout[-2000:] + r.stderr[-2000:]
    assert len(got) > 20, f"{len(got)} LANDING_TARGET messages"
    stamps = [m.time_usec for m in got]
    assert stamps == sorted(stamps) and all(s % 100_000 == 0 for s in stamps)  # 10 Hz frames, sim time
    assert stamps[-1] <= 60_000_000
    last = got[-1]
    assert abs(last.angle_x) < 0.3 and abs(last.angle_y) < 0.3 and last.distance > 0  # the pad below, near the end
