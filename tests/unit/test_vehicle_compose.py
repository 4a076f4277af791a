"""compose.vehicle.yaml is right: no sim, every service logs in as itself, every value is one its service accepts."""
from __future__ import annotations

import importlib

import pytest
import yaml

from common.keys import VEHICLE_SERVICES
from common.launch import build_specs, load_compose
from tests.conftest import ROOT

COMPOSE = ROOT / "compose.vehicle.yaml"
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
