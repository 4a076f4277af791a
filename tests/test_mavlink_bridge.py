"""services.mavlink_bridge: LANDING_TARGET geometry as PX4 and ArduPilot read it, and the bridge against a
real MAVLink endpoint on loopback.

The live tests run the bridge as a process on a real router; a pymavlink
connection in the test plays the autopilot (HEARTBEAT, ATTITUDE,
DISTANCE_SENSOR, LOCAL_POSITION_NED) and decodes everything the bridge sends.
"""
from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink loads: the bridge speaks MAVLink 2

import math  # noqa: E402
import socket  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from collections import defaultdict  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from pymavlink import mavutil  # noqa: E402

from common.keys import Keys  # noqa: E402
from common.launch import free_port  # noqa: E402
from common.messages import Event, Target, VehicleState, VelocityCommand  # noqa: E402
from services.mavlink_bridge.core import (VELOCITY_TYPE_MASK, AutopilotState, BridgeConfig,  # noqa: E402
                                          command_is_sane, landing_target, ray_range, velocity_setpoint)
from tests.conftest import spawn, stop_process, wait_alive  # noqa: E402

NAMESPACE = "test/mav"
KEYS = Keys(NAMESPACE)
W = H = 448
FX, FY, CX, CY = 224.0, 230.0, 220.0, 228.0  # deliberately not the image centre
READY_S = 30.0
ATT = {"roll": 0.08, "pitch": -0.05, "yaw": 0.3}  # rad, NED
RANGE_CM = 2000  # the rangefinder reads 20 m
TOL_DEG = 0.2


def _target(u, v, w=30.0, h=28.0, seq=1, valid=True, **kw) -> Target:
    return Target(seq=seq, t=seq * 0.1, trial="mav", expert="far", raw_box=[u, v, w, h], box=[u, v, w, h],
                  conf=0.9, valid=valid, width=W, height=H, fx=FX, fy=FY, cx=CX, cy=CY, **kw)


def _true_body_ray(u, v) -> np.ndarray:
    """The unit ray (FRD) to the pixel by the camera's mounting: image right = body right, image up = forward."""
    x_c, y_c = (u - CX) / FX, (v - CY) / FY  # OpenCV camera frame, z along the optical axis (= body down)
    r = np.array([-y_c, x_c, 1.0])
    return r / np.linalg.norm(r)


def _angle_deg(a, b) -> float:
    return math.degrees(math.acos(np.clip(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))


BOXES = [(220.0, 228.0), (400.0, 30.0), (12.0, 440.0), (300.0, 150.0), (100.0, 350.0)]


@pytest.mark.parametrize("u, v", BOXES)
def test_ardupilot_rebuilds_the_true_ray_from_the_angles(u, v):
    """AC_PrecLand_Companion::handle_msg: los_body = normalize(-tan(angle_y), tan(angle_x), 1)."""
    f = landing_target(_target(u, v), BridgeConfig("ardupilot"), None)
    los = np.array([-math.tan(f["angle_y"]), math.tan(f["angle_x"]), 1.0])
    assert _angle_deg(los, _true_body_ray(u, v)) < 1e-6
    assert f["size_x"] == pytest.approx(2 * math.atan(30.0 / 2 / FX)) and f["position_valid"] == 0


@pytest.mark.parametrize("u, v", BOXES)
def test_px4_rebuilds_the_true_ray_with_its_default_sensor_rotation(u, v):
    """landing_target_estimator: ray = R(LTEST_SENS_ROT = yaw 90) (pos_x, pos_y, 1), pos = the angles as sent."""
    f = landing_target(_target(u, v), BridgeConfig("px4"), None)
    yaw90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    ray = yaw90 @ np.array([f["angle_x"], f["angle_y"], 1.0])
    assert _angle_deg(ray, _true_body_ray(u, v)) < 1e-6
    assert f["size_y"] == pytest.approx(28.0 / FY)


def test_without_intrinsics_the_target_is_read_through_the_field_of_view():
    t = _target(336.0, 224.0)
    t.fx = t.fy = t.cx = t.cy = 0.0
    f = landing_target(t, BridgeConfig("ardupilot", hfov_deg=90.0), None)
    assert math.degrees(f["angle_x"]) == pytest.approx(math.degrees(math.atan(112 / 224)))
    assert f["angle_y"] == pytest.approx(0.0)


def test_invalid_targets_are_not_sent():
    assert landing_target(_target(1, 2, valid=False), BridgeConfig(), None) is None


def test_the_range_follows_the_attitude():
    """agl * |ray| / down: checked against rotating the ray into the level frame with full matrices."""
    tx, ty, agl, roll, pitch = 0.2, -0.3, 20.0, 0.1, -0.15
    cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    # FRD body -> level NED-like frame (yaw irrelevant): R = Ry(pitch) Rx(roll), x forward, z down.
    r_level = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]]) @ np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ray = r_level @ np.array([-ty, tx, 1.0])
    assert ray_range(tx, ty, agl, roll, pitch) == pytest.approx(agl * np.linalg.norm(ray) / ray[2])
    assert ray_range(0.0, 0.0, 10.0, 0.0, 0.0) == pytest.approx(10.0)
    assert ray_range(0.0, 0.0, 0.0, 0.0, 0.0) == 0.0  # unknown height: 0, as the message allows


def test_a_velocity_command_becomes_a_body_ned_velocity_only_setpoint():
    f = velocity_setpoint(VelocityCommand(vx=1.0, vy=0.5, vz=-0.8, yaw_rate=0.1), 1234)
    assert (f["vx"], f["vy"], f["vz"], f["yaw_rate"]) == (1.0, -0.5, 0.8, -0.1)
    assert f["coordinate_frame"] == mavutil.mavlink.MAV_FRAME_BODY_NED
    m = f["type_mask"]
    assert m == VELOCITY_TYPE_MASK and not m & (8 | 16 | 32) and not m & 2048  # velocities and yaw rate used
    hover = velocity_setpoint(None, 0)
    assert (hover["vx"], hover["vy"], hover["vz"], hover["yaw_rate"]) == (0.0, 0.0, 0.0, 0.0)


def test_the_autopilot_state_is_converted_to_the_world_enu_frame_and_the_link_is_watched():
    s = AutopilotState(BridgeConfig(link_timeout_s=1.0))
    assert s.check_link(0.0) == []
    s.on_message("HEARTBEAT", {}, 0.0)
    assert [e.kind for e in s.check_link(0.1)] == ["link_back"]
    s.on_message("LOCAL_POSITION_NED", {"x": 3.0, "y": -2.0, "z": -15.0, "vx": 0.5, "vy": 0.2, "vz": 0.3}, 0.1)
    s.on_message("DISTANCE_SENSOR", {"orientation": 25, "current_distance": 1234, "min_distance": 20,
                                     "max_distance": 4000}, 0.1)
    st = s.on_message("ATTITUDE", {"time_boot_ms": 5000, "roll": 0.1, "pitch": 0.2, "yaw": 0.0}, 0.2)
    assert (st.x, st.y, st.z, st.vx, st.vy, st.vz) == pytest.approx((-2.0, 3.0, 15.0, 0.2, 0.5, -0.3))
    assert (st.roll, st.pitch, st.yaw, st.agl, st.t) == pytest.approx((0.1, 0.2, math.pi / 2, 12.34, 5.0))
    st = s.on_message("ATTITUDE", {"time_boot_ms": 7000, "roll": 0.0, "pitch": 0.0, "yaw": 0.0}, 2.0)
    assert st.agl == pytest.approx(15.0)  # the rangefinder is stale: height over home
    assert [e.kind for e in s.check_link(1.5)] == ["link_lost"]


# ----------------------------------------------------------------- live, against a MAVLink endpoint on loopback


class FakeAutopilot:
    """The autopilot's side: sends its telemetry, records what arrives, by type, with arrival times."""

    def __init__(self, port: int):
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1, source_component=1,
                                               dialect="common")
        self.got: dict[str, list] = defaultdict(list)
        self.heartbeats = True
        self.stop = threading.Event()
        self.threads = [threading.Thread(target=self._rx, daemon=True), threading.Thread(target=self._tx, daemon=True)]
        for t in self.threads:
            t.start()

    def _rx(self):
        while not self.stop.is_set():
            msg = self.conn.recv_match(blocking=True, timeout=0.1)
            if msg is not None and msg.get_type() != "BAD_DATA":
                self.got[msg.get_type()].append((time.monotonic(), msg))

    def _tx(self):
        m, k = self.conn.mav, 0
        while not self.stop.is_set():
            if self.conn.clients:  # udpin replies to whoever has spoken to it: once the bridge has
                if self.heartbeats and k % 20 == 0:
                    m.heartbeat_send(mavutil.mavlink.MAV_TYPE_QUADROTOR, mavutil.mavlink.MAV_AUTOPILOT_PX4, 0, 0, 4)
                m.attitude_send(k * 50, ATT["roll"], ATT["pitch"], ATT["yaw"], 0.0, 0.0, 0.0)
                m.distance_sensor_send(k * 50, 20, 4000, RANGE_CM, 0, 0, 25, 0)
                m.local_position_ned_send(k * 50, 1.0, 2.0, -20.0, 0.0, 0.0, 0.0)
            k += 1
            self.stop.wait(0.05)

    def garbage(self, n: int) -> None:
        rng = np.random.default_rng(0)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for _ in range(n):
                s.sendto(rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8).tobytes(),
                         next(iter(self.conn.clients)))

    def close(self):
        self.stop.set()
        for t in self.threads:
            t.join(2)
        self.conn.close()


def _wait(pred, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.05)
    return pred()


@pytest.fixture
def bridge(router, client, tmp_path, request):
    """(autopilot, bridge process, its log): a bridge with the options of the test's ``bridge_args`` marker."""
    port = free_port()
    ap = FakeAutopilot(port)
    extra = request.node.get_closest_marker("bridge_args")
    log = tmp_path / "bridge.log"
    proc = spawn(["-m", "services.mavlink_bridge", "--mavlink", f"udpout:127.0.0.1:{port}", "--connect", router,
                  "--namespace", NAMESPACE, "--link-timeout-s", "1", *(extra.args if extra else ())], log)
    try:
        wait_alive(client, KEYS.alive("mavlink_bridge"), READY_S, proc, log)
        assert _wait(lambda: ap.got["HEARTBEAT"], 10), "no HEARTBEAT from the bridge"
        yield ap, proc, log
    finally:
        stop_process(proc)
        ap.close()


def test_landing_targets_heartbeats_state_and_a_link_that_comes_and_goes(bridge, client):
    ap, proc, log = bridge
    states, events = [], []
    subs = [client.declare_subscriber(KEYS.mavlink_state, lambda s: states.append(VehicleState.decode(s.payload.to_bytes()))),
            client.declare_subscriber(KEYS.mavlink_event, lambda s: events.append(Event.decode(s.payload.to_bytes())))]
    pub = client.declare_publisher(KEYS.target)
    try:
        assert _wait(lambda: len(states) > 5, 10), "no VehicleState from the autopilot's telemetry"
        sent = []
        for k, (u, v) in enumerate(BOXES * 4):
            t = _target(u, v, seq=k + 1, valid=k % 5 != 4)  # every fifth invalid: not sent
            pub.put(t.encode())
            sent.append(t)
            time.sleep(0.05)
        valid = [t for t in sent if t.valid]
        assert _wait(lambda: len(ap.got["LANDING_TARGET"]) >= len(valid), 10)
        time.sleep(0.3)
        got = [m for _, m in ap.got["LANDING_TARGET"]]
        assert len(got) == len(valid)
        for t, m in zip(valid, got):
            yaw90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # PX4's LTEST_SENS_ROT default
            assert _angle_deg(yaw90 @ np.array([m.angle_x, m.angle_y, 1.0]), _true_body_ray(*t.raw_box[:2])) < TOL_DEG
            assert m.time_usec == round(t.t * 1e6) and m.position_valid == 0
            tx, ty = (t.raw_box[0] - CX) / FX, (t.raw_box[1] - CY) / FY
            assert m.distance == pytest.approx(ray_range(tx, ty, RANGE_CM / 100, ATT["roll"], ATT["pitch"]), rel=1e-3)
        st = states[-1]
        assert (st.roll, st.pitch, st.yaw, st.agl, st.x, st.y, st.z) == pytest.approx(
            (ATT["roll"], ATT["pitch"], math.pi / 2 - ATT["yaw"], 20.0, 2.0, 1.0, 20.0), abs=1e-5)
        assert not ap.got["SET_POSITION_TARGET_LOCAL_NED"] and not ap.got["COMMAND_LONG"]  # not asked: never sent

        ap.garbage(300)  # random datagrams at the bridge's port
        n = len(ap.got["LANDING_TARGET"])
        pub.put(_target(*BOXES[1], seq=1000).encode())
        assert _wait(lambda: len(ap.got["LANDING_TARGET"]) == n + 1, 10), "the bridge stopped answering after garbage"

        ap.heartbeats = False  # the autopilot goes silent (its other telemetry too would not matter)
        assert _wait(lambda: [e.kind for e in events][-1:] == ["link_lost"], 10), [e.kind for e in events]
        ap.heartbeats = True
        assert _wait(lambda: [e.kind for e in events][-1:] == ["link_back"], 10), [e.kind for e in events]
        assert proc.poll() is None
        beats = [t for t, _ in ap.got["HEARTBEAT"]]
        span = beats[-1] - beats[0]
        assert span > 2.5 and 0.7 <= (len(beats) - 1) / span <= 1.3, f"{len(beats)} heartbeats over {span:.1f} s"
    finally:
        for s in subs:
            s.undeclare()
        pub.undeclare()
    stop_process(proc)
    text = log.read_text()
    assert "bad_datagrams=" in text and "bad_datagrams=0 " not in text, text[-1500:]


@pytest.mark.bridge_args("--offboard", "--offboard-hz", "20")
def test_offboard_streams_the_commands_then_a_hover_and_never_arms(bridge, client):
    ap, proc, _ = bridge
    pub = client.declare_publisher(KEYS.cmd)
    try:
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end:
            pub.put(VelocityCommand(vx=1.5, vy=-0.5, vz=-0.7, yaw_rate=0.2, phase="descend").encode())
            time.sleep(0.1)
        time.sleep(1.5)  # no commands: stale after 0.5 s -> hover
    finally:
        pub.undeclare()
    sp = ap.got["SET_POSITION_TARGET_LOCAL_NED"]
    times = np.array([t for t, _ in sp])
    assert len(sp) > 40 and np.median(np.diff(times)) <= 0.1, "set-points below 10 Hz"
    moving = [m for t, m in sp if t < t_end]
    assert any((m.vx, m.vy, m.vz, m.yaw_rate) == pytest.approx((1.5, 0.5, 0.7, -0.2)) for m in moving)
    last = sp[-1][1]
    assert (last.vx, last.vy, last.vz, last.yaw_rate) == (0.0, 0.0, 0.0, 0.0)  # a hover once commands stop
    assert all(m.type_mask == VELOCITY_TYPE_MASK and m.coordinate_frame == mavutil.mavlink.MAV_FRAME_BODY_NED
               for _, m in sp)
    assert not ap.got["COMMAND_LONG"], "armed or switched mode without --allow-arm"


@pytest.mark.bridge_args("--offboard", "--allow-arm")
def test_allow_arm_asks_once_for_offboard_mode_and_arming(bridge):
    ap, _, _ = bridge
    assert _wait(lambda: len(ap.got["COMMAND_LONG"]) >= 2, 10)
    time.sleep(1.0)
    cmds = [(m.command, m.param1, m.param2) for _, m in ap.got["COMMAND_LONG"]]
    m = mavutil.mavlink
    assert cmds == [(m.MAV_CMD_DO_SET_MODE, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6.0),  # PX4 OFFBOARD
                    (m.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0.0)]


@pytest.mark.bridge_args("--offboard")
def test_the_bridge_survives_fuzz_on_every_key_it_reads_and_still_answers(bridge, client):
    """Random and mutated Targets, states and commands (tests/test_fuzz_services.py's mutators): dropped and
    counted as decoding (and the bridge's limit on commands) predicts; no crash; nothing it could not decode reaches the autopilot; a good Target still does."""
    from tests.test_fuzz_services import (Draws, Mutator, command_bases, command_faults, decodes, state_bases,
                                          state_faults, target_bases, target_faults)

    ap, proc, log = bridge
    draws, n = Draws(np.random.default_rng(16)), 2000
    kinds = [(KEYS.target, Mutator(Target, target_bases(), target_faults)),
             (KEYS.state, Mutator(VehicleState, state_bases(), state_faults)),
             (KEYS.cmd, Mutator(VelocityCommand, command_bases(), command_faults))]
    bad = 0
    for key, mut in kinds:
        pub = client.declare_publisher(key)
        payloads = mut.payloads(n, draws)
        msgs = [decodes(mut.cls, p) for p in payloads]
        bad += sum(m is None or (mut.cls is VelocityCommand and not command_is_sane(m)) for m in msgs)
        for k, p in enumerate(payloads):
            pub.put(p)
            if k % 200 == 199:
                time.sleep(0.05)  # let the bridge's subscriber keep up: this is about content, not load
        pub.undeclare()
    time.sleep(1.0)
    assert proc.poll() is None
    m = len(ap.got["LANDING_TARGET"])
    pub = client.declare_publisher(KEYS.target)
    pub.put(_target(*BOXES[3], seq=10**6).encode())
    assert _wait(lambda: len(ap.got["LANDING_TARGET"]) == m + 1, 10), "no answer after the fuzz"
    pub.undeclare()
    assert all(math.isfinite(x.angle_x) and math.isfinite(x.angle_y) and math.isfinite(x.distance)
               for _, x in ap.got["LANDING_TARGET"])
    assert all(math.isfinite(x.vx) for _, x in ap.got["SET_POSITION_TARGET_LOCAL_NED"])
    stop_process(proc)
    summary = [ln for ln in log.read_text().splitlines() if "mavlink bridge stopped" in ln][-1]
    assert f"dropped_bad_zenoh={bad}" in summary, (bad, summary)


def test_impossible_boxes_times_and_commands_never_reach_the_autopilot():
    huge = _target(1e300, 1e300, 1e300, 1e300)
    assert landing_target(huge, BridgeConfig(), None) is None  # cannot be in a 448 px frame
    late = _target(224.0, 224.0)
    late.t = 1e300
    assert landing_target(late, BridgeConfig(), None)["time_usec"] == 2**63 - 1
    assert ray_range(0.1, 0.1, 1e300, 0.0, 0.0) == 0.0
    assert not command_is_sane(VelocityCommand(vx=1e30)) and not command_is_sane(VelocityCommand(yaw_rate=-50.0))
    assert command_is_sane(VelocityCommand(vx=3.0, vy=-2.0, vz=-1.0, yaw_rate=0.5))
