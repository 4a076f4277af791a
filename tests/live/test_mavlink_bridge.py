"""services.mavlink_bridge as a real process on a real router, against a MAVLink endpoint on loopback.

A pymavlink connection in the test plays the autopilot (HEARTBEAT, ATTITUDE, DISTANCE_SENSOR,
LOCAL_POSITION_NED) and decodes everything the bridge sends. The geometry itself: tests/unit/test_mavlink_bridge.py.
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

from common.launch import free_port  # noqa: E402
from common.messages import Event, Target, VehicleState, VelocityCommand  # noqa: E402
from services.mavlink_bridge.core import VELOCITY_TYPE_MASK, command_is_sane, ray_range  # noqa: E402
from tests.conftest import spawn, stop_process, wait_alive  # noqa: E402
from tests.unit.test_mavlink_bridge import (ATT, BOXES, CX, CY, FX, FY, KEYS, NAMESPACE, RANGE_CM,  # noqa: E402
                                            TOL_DEG, _angle_deg, _target, _true_body_ray)

READY_S = 30.0  # the bridge's start-up: Python, pymavlink and a Zenoh session, s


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
                # 2 Hz, not PX4's 1: with the fixture's 1 s link timeout, a 1 Hz beat plus this loop's own
                # time lands past the timeout now and then (a spurious link_lost and a second arming request)
                if self.heartbeats and k % 10 == 0:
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
    subs = [client.declare_subscriber(KEYS.mavlink_state,
                                      lambda s: states.append(VehicleState.decode(s.payload.to_bytes()))),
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
        assert _wait(lambda: len(ap.got["HEARTBEAT"]) >= 4, 10)  # enough of the bridge's beats to time them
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
    counted as decoding (and the bridge's limit on commands) predicts; no crash; nothing it could not decode
    reaches the autopilot; a good Target still does."""
    from tests.live.test_fuzz_services import (BLOCK, Draws, Mutator, command_bases, command_faults, decodes,
                                               state_bases, state_faults, target_bases, target_faults)

    ap, proc, log = bridge
    draws, n = Draws(np.random.default_rng(16)), 2000
    kinds = [(KEYS.target, Mutator(Target, target_bases(), target_faults)),
             (KEYS.state, Mutator(VehicleState, state_bases(), state_faults)),
             (KEYS.cmd, Mutator(VelocityCommand, command_bases(), command_faults))]
    bad = 0
    for key, mut in kinds:
        # BLOCK, once matched: with the default (DROP) a busy machine lost 25 of 6,000 payloads before the bridge
        pub = client.declare_publisher(key, congestion_control=BLOCK)
        assert _wait(lambda: pub.matching_status.matching, 20), f"no bridge subscriber on {key}"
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
