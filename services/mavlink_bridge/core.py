"""MAVLink bridge core: fused targets and commands out, the autopilot's state in (no sockets, no clock).

Frames and conventions (docs/vehicle.md has the derivations and sources)
-------------------------------------------------------------------------
* The camera looks straight down with image UP = vehicle FORWARD and image
  RIGHT = vehicle RIGHT (the sim's mounting, and the usual one). A box centre
  ``(u, v)`` px gives the tangents ``tx = (u - cx) / fx`` (to the right) and
  ``ty = (v - cy) / fy`` (towards the back); the ray to the target in body FRD
  is ``(-ty, tx, 1)``.
* ``LANDING_TARGET`` (angles only, ``position_valid = 0``):

  - **ArduPilot** (``AC_PrecLand_Companion::handle_msg``) rebuilds the body ray
    as ``(-tan(angle_y), tan(angle_x), 1)``: so ``angle_x = atan(tx)``,
    ``angle_y = atan(ty)`` (rad), sizes ``2 atan(w / 2 fx)`` (rad).
  - **PX4** (``MavlinkReceiver::handle_message_landing_target``) copies
    ``angle_x``/``angle_y`` into ``irlock_report.pos_x``/``pos_y``, which its
    ``landing_target_estimator`` uses as *tangents* in a sensor frame rotated
    into the body by ``LTEST_SENS_ROT`` (default 2, yaw 90 deg: body ray
    ``(-pos_y, pos_x, 1)``): so ``angle_x = tx``, ``angle_y = ty``, sizes
    ``w / fx``.
  - ``distance``: range along the ray, m, from the height above ground and the
    attitude (``agl * |ray| / down-component``); 0 when the height is unknown.
  - ``time_usec``: the frame's own time (``Target.t``), us: sim time in the
    simulator, the camera's clock on a vehicle.
* ``SET_POSITION_TARGET_LOCAL_NED`` (``--offboard``): ``MAV_FRAME_BODY_NED``,
  velocity and yaw rate only (type mask 1479); the controller's FLU command
  ``(vx fwd, vy left, vz up, yaw_rate CCW)`` becomes ``(vx, -vy, -vz, -yaw_rate)``.
* ``VehicleState`` from ``ATTITUDE`` (NED: yaw clockwise from north) and
  ``LOCAL_POSITION_NED``: world ENU as everywhere in this project
  (``x = east = y_ned``, ``y = north = x_ned``, ``z = -z_ned``,
  ``yaw_enu = pi/2 - yaw_ned``); ``agl`` from a downward ``DISTANCE_SENSOR``
  while fresh, else ``GLOBAL_POSITION_INT.relative_alt``, else ``-z_ned``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from common.messages import Event, Target, VehicleState, VelocityCommand, box_within_reach

AUTOPILOTS = ("px4", "ardupilot")
MAV_FRAME_BODY_FRD = 12
MAV_FRAME_BODY_NED = 8
LANDING_TARGET_TYPE_VISION_OTHER = 3
MAV_SENSOR_ROTATION_PITCH_270 = 25  # DISTANCE_SENSOR pointing down
# Ignore position (1, 2, 4), acceleration (64, 128, 256) and yaw (1024): velocity and yaw rate only.
VELOCITY_TYPE_MASK = 1 | 2 | 4 | 64 | 128 | 256 | 1024
MIN_DOWN = 0.05  # a ray this close to the horizon gives no usable range (down-component of a unit-z ray)
MAX_AGL_M = 10_000.0  # a height above this is no reading (a range from it would be meaningless), m
MAX_CMD_MPS = 50.0  # a velocity command component beyond this is not a command a multirotor can follow, m/s
MAX_YAW_RATE = 10.0  # likewise for the yaw rate, rad/s
MAX_TIME_USEC = 2**63 - 1


@dataclass(frozen=True)
class BridgeConfig:
    """What the bridge is told. Times in s, angles in deg."""

    autopilot: str = "px4"          # px4 | ardupilot: their LANDING_TARGET receivers differ (module docstring)
    hfov_deg: float = 90.0          # camera horizontal FOV when a Target carries no intrinsics, deg (sim: 90)
    link_timeout_s: float = 3.0     # no HEARTBEAT from the autopilot this long -> link lost, s
    cmd_timeout_s: float = 0.5      # an offboard command older than this is replaced by a hover (zero velocity), s
    range_timeout_s: float = 1.0    # a DISTANCE_SENSOR reading older than this is not used, s

    def __post_init__(self) -> None:
        if self.autopilot not in AUTOPILOTS:
            raise ValueError(f"autopilot {self.autopilot!r}: expected one of {AUTOPILOTS}")
        if not 0 < self.hfov_deg < 180:
            raise ValueError(f"hfov_deg {self.hfov_deg}: must be in (0, 180) deg")
        for name in ("link_timeout_s", "cmd_timeout_s", "range_timeout_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} {getattr(self, name)}: must be > 0 s")


def intrinsics(target: Target, hfov_deg: float) -> tuple[float, float, float, float]:
    """The Target's ``fx, fy, cx, cy`` px, or a pinhole of ``hfov_deg`` over its frame size."""
    if target.fx > 0 and target.fy > 0:
        return target.fx, target.fy, target.cx, target.cy
    f = (target.width / 2) / math.tan(math.radians(hfov_deg) / 2)
    return f, f, target.width / 2, target.height / 2


def tangents(target: Target, hfov_deg: float) -> tuple[float, float, float, float]:
    """``tx, ty`` of the box centre and ``w / fx, h / fy`` of its size (raw box: what fusion chose this frame)."""
    fx, fy, cx, cy = intrinsics(target, hfov_deg)
    u, v, w, h = target.raw_box
    return (u - cx) / fx, (v - cy) / fy, w / fx, h / fy


def ray_range(tx: float, ty: float, agl: float, roll: float, pitch: float) -> float:
    """Range along the body ray ``(-ty, tx, 1)`` to a ground ``agl`` m below, given roll/pitch (rad); 0 if unusable."""
    # Down-component of the FRD ray in the level frame (yaw does not change it).
    down = math.sin(pitch) * ty + math.cos(pitch) * math.sin(roll) * tx + math.cos(pitch) * math.cos(roll)
    if not (0 < agl <= MAX_AGL_M and down > MIN_DOWN):
        return 0.0
    return agl * math.sqrt(1.0 + tx * tx + ty * ty) / down


def landing_target(target: Target, cfg: BridgeConfig, state: VehicleState | None) -> dict | None:
    """LANDING_TARGET fields for a valid Target (None otherwise: also a box that cannot be in its frame),
    as ``cfg.autopilot`` reads them."""
    if not target.valid or len(target.raw_box) != 4 or target.width < 1 or target.height < 1:
        return None
    if not box_within_reach(*target.raw_box, target.width, target.height):
        return None
    tx, ty, sx, sy = tangents(target, cfg.hfov_deg)
    if cfg.autopilot == "ardupilot":
        ax, ay = math.atan(tx), math.atan(ty)
        size_x, size_y = 2 * math.atan(sx / 2), 2 * math.atan(sy / 2)
    else:
        ax, ay, size_x, size_y = tx, ty, sx, sy
    distance = ray_range(tx, ty, state.agl, state.roll, state.pitch) if state is not None else 0.0
    return {"time_usec": min(max(0, int(round(target.t * 1e6))), MAX_TIME_USEC), "target_num": 0, "frame": MAV_FRAME_BODY_FRD,
            "angle_x": ax, "angle_y": ay, "distance": distance, "size_x": size_x, "size_y": size_y,
            "type": LANDING_TARGET_TYPE_VISION_OTHER, "position_valid": 0}


def command_is_sane(cmd: VelocityCommand) -> bool:
    """Whether a multirotor could follow ``cmd`` at all (the controller's own limits are far inside these)."""
    return max(abs(cmd.vx), abs(cmd.vy), abs(cmd.vz)) <= MAX_CMD_MPS and abs(cmd.yaw_rate) <= MAX_YAW_RATE


def velocity_setpoint(cmd: VelocityCommand | None, time_boot_ms: int) -> dict:
    """SET_POSITION_TARGET_LOCAL_NED fields for ``cmd`` (None: hover, zero velocity)."""
    vx, vy, vz, yaw_rate = (cmd.vx, -cmd.vy, -cmd.vz, -cmd.yaw_rate) if cmd is not None else (0.0, 0.0, 0.0, 0.0)
    return {"time_boot_ms": time_boot_ms, "coordinate_frame": MAV_FRAME_BODY_NED, "type_mask": VELOCITY_TYPE_MASK,
            "x": 0.0, "y": 0.0, "z": 0.0, "vx": vx, "vy": vy, "vz": vz, "afx": 0.0, "afy": 0.0, "afz": 0.0,
            "yaw": 0.0, "yaw_rate": yaw_rate}


class AutopilotState:
    """Accumulates the autopilot's messages into VehicleStates; tracks the link.

    ``on_message(type, fields, now_s)`` returns a VehicleState to publish (on
    each ATTITUDE, once a position is known) or None; ``check_link(now_s)``
    returns ``link_lost`` / ``link_back`` Events on changes.
    """

    def __init__(self, cfg: BridgeConfig):
        self.cfg = cfg
        self.att: dict | None = None
        self.pos: dict | None = None
        self.rel_alt_m: float | None = None
        self.range_m: tuple[float, float] | None = None  # (metres, when received s)
        self.landed: bool | None = None
        self.last_heartbeat_s: float | None = None
        self.link_up = False
        self.seq = 0

    def on_message(self, kind: str, f: dict, now_s: float) -> VehicleState | None:
        if kind == "HEARTBEAT":
            self.last_heartbeat_s = now_s
        elif kind == "ATTITUDE":
            self.att = f
            return self._state(now_s)
        elif kind == "LOCAL_POSITION_NED":
            self.pos = f
        elif kind == "GLOBAL_POSITION_INT":
            self.rel_alt_m = f["relative_alt"] / 1000.0
        elif kind == "DISTANCE_SENSOR" and f.get("orientation") == MAV_SENSOR_ROTATION_PITCH_270:
            d = f["current_distance"] / 100.0
            if f["min_distance"] / 100.0 <= d <= f["max_distance"] / 100.0:
                self.range_m = (d, now_s)
        elif kind == "EXTENDED_SYS_STATE":
            self.landed = f.get("landed_state") == 1  # MAV_LANDED_STATE_ON_GROUND
        return None

    def agl(self, now_s: float) -> float:
        """Height above what is below, m: the rangefinder while fresh, else the height over home."""
        if self.range_m is not None and now_s - self.range_m[1] <= self.cfg.range_timeout_s:
            return self.range_m[0]
        if self.rel_alt_m is not None:
            return self.rel_alt_m
        return -self.pos["z"] if self.pos is not None else 0.0

    def _state(self, now_s: float) -> VehicleState:
        a, p = self.att, self.pos or {}
        self.seq += 1
        agl = self.agl(now_s)
        return VehicleState(seq=self.seq, t=a["time_boot_ms"] / 1000.0, x=p.get("y", 0.0), y=p.get("x", 0.0),
                            z=-p.get("z", 0.0), vx=p.get("vy", 0.0), vy=p.get("vx", 0.0), vz=-p.get("vz", 0.0),
                            roll=a["roll"], pitch=a["pitch"], yaw=_wrap(math.pi / 2 - a["yaw"]), agl=agl,
                            on_ground=bool(self.landed) if self.landed is not None else agl < 0.1)

    def check_link(self, now_s: float) -> list[Event]:
        up = self.last_heartbeat_s is not None and now_s - self.last_heartbeat_s <= self.cfg.link_timeout_s
        if up == self.link_up:
            return []
        self.link_up = up
        if up:
            return [Event(kind="link_back", reason="autopilot HEARTBEAT received", source="mavlink_bridge")]
        return [Event(kind="link_lost", reason=f"no autopilot HEARTBEAT for {self.cfg.link_timeout_s:g} s",
                      source="mavlink_bridge")]


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi
