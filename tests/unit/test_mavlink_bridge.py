"""services.mavlink_bridge's core: LANDING_TARGET geometry as PX4 and ArduPilot read it, set-points, the
autopilot's state and link. The bridge as a process against a MAVLink endpoint: tests/live/test_mavlink_bridge.py.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink import mavutil

from common.keys import Keys
from common.messages import Target, VelocityCommand
from services.mavlink_bridge.core import (VELOCITY_TYPE_MASK, AutopilotState, BridgeConfig, command_is_sane,
                                          landing_target, ray_range, velocity_setpoint)

NAMESPACE = "test/mav"
KEYS = Keys(NAMESPACE)
W = H = 448
FX, FY, CX, CY = 224.0, 230.0, 220.0, 228.0  # deliberately not the image centre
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


def test_impossible_boxes_times_and_commands_never_reach_the_autopilot():
    huge = _target(1e300, 1e300, 1e300, 1e300)
    assert landing_target(huge, BridgeConfig(), None) is None  # cannot be in a 448 px frame
    late = _target(224.0, 224.0)
    late.t = 1e300
    assert landing_target(late, BridgeConfig(), None)["time_usec"] == 2**63 - 1
    assert ray_range(0.1, 0.1, 1e300, 0.0, 0.0) == 0.0
    assert not command_is_sane(VelocityCommand(vx=1e30)) and not command_is_sane(VelocityCommand(yaw_rate=-50.0))
    assert command_is_sane(VelocityCommand(vx=3.0, vy=-2.0, vz=-1.0, yaw_rate=0.5))
