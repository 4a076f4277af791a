"""python -m services.mavlink_bridge --mavlink ENDPOINT: the landing system as a MAVLink companion computer.

Reads ``{ns}/fusion/target`` (every valid one becomes a ``LANDING_TARGET``
for PX4's or ArduPilot's precision landing), ``{ns}/controller/cmd`` (with
``--offboard`` only: streamed as ``SET_POSITION_TARGET_LOCAL_NED``) and
``{ns}/sim/state`` (beside the simulator: height and attitude for the
target's range when no autopilot reports them). Publishes the autopilot's
``ATTITUDE`` / ``LOCAL_POSITION_NED`` / ``GLOBAL_POSITION_INT`` /
``DISTANCE_SENSOR`` as a VehicleState on ``{ns}/mavlink/state`` (the
controller's ``--state-source mavlink``) and ``link_lost`` / ``link_back``
Events on ``{ns}/mavlink/event``; holds ``{ns}/alive/mavlink_bridge``. Sends
HEARTBEAT at 1 Hz as an onboard controller. It never arms the vehicle or
changes its mode unless ``--allow-arm``. Conventions: services/mavlink_bridge/core.py.
"""
from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")  # LANDING_TARGET's position/type fields are MAVLink 2 extensions

import argparse  # noqa: E402
import logging  # noqa: E402
import re  # noqa: E402
import struct  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402

from pymavlink import mavutil  # noqa: E402

from common import session as zs  # noqa: E402
from common.argtypes import number, one_of  # noqa: E402
from common.messages import Target, VehicleState, VelocityCommand  # noqa: E402
from common.service import Inbox, payload_bytes, stop_on_signals  # noqa: E402
from services.mavlink_bridge.core import (AUTOPILOTS, MAX_CMD_MPS, MAX_YAW_RATE, AutopilotState,  # noqa: E402
                                          BridgeConfig, command_is_sane, landing_target, velocity_setpoint)

log = logging.getLogger("mavlink_bridge")

DIALECT = {"px4": "common", "ardupilot": "ardupilotmega"}
TICK_S = 0.01  # the send loop's period (heartbeat, offboard stream, link check), s
HEARTBEAT_S = 1.0  # HEARTBEAT period, s (MAVLink's 1 Hz)
STATE_FRESH_S = 1.0  # the autopilot's attitude is preferred over the sim's for this long after it arrives, s
_ENDPOINT = re.compile(r"^(udpin|udpout|udp|tcp|tcpin):[^:\s]+:\d{1,5}$|^(/dev/\S+|COM\d+),\d+$")
# Custom modes for --allow-arm: PX4 OFFBOARD (main mode 6), ArduPilot Copter GUIDED (4).
OFFBOARD_MODE = {"px4": 6, "ardupilot": 4}


class Bridge:
    """Zenoh on one side, one MAVLink connection on the other. Sends are serialised by one lock."""

    def __init__(self, session, keys, conn, cfg: BridgeConfig, offboard_hz: float = 0.0, allow_arm: bool = False):
        self.keys, self.conn, self.cfg = keys, conn, cfg
        self.offboard_period_s = 1.0 / offboard_hz if offboard_hz > 0 else 0.0
        self.allow_arm = allow_arm
        self.autopilot = AutopilotState(cfg)
        self.inbox = Inbox(log)
        self.counts = {"landing_target": 0, "setpoint": 0, "heartbeat": 0, "command": 0, "bad_datagrams": 0, "states": 0}
        self._lock = threading.Lock()
        self._cmd: tuple[VelocityCommand, float] | None = None
        self._sim_state: VehicleState | None = None
        self._mav_state: tuple[VehicleState, float] | None = None
        self._hover_said = self._arm_sent = False
        self._t0 = time.monotonic()
        self.state_pub = session.declare_publisher(keys.mavlink_state)
        self.event_pub = session.declare_publisher(keys.mavlink_event)
        self.token = session.liveliness().declare_token(keys.alive("mavlink_bridge"))
        self.subs = [session.declare_subscriber(keys.target, self._on_target),
                     session.declare_subscriber(keys.state, self._on_sim_state)]
        if self.offboard_period_s:
            self.subs.append(session.declare_subscriber(keys.cmd, self._on_cmd))

    # -- Zenoh side ------------------------------------------------------------------

    def _on_target(self, sample) -> None:
        target = self.inbox.decode(Target, payload_bytes(sample), str(sample.key_expr))
        if target is None:
            return
        fields = landing_target(target, self.cfg, self._range_state())
        if fields is not None:
            self._send("landing_target", self.conn.mav.landing_target_send, **fields)

    def _on_sim_state(self, sample) -> None:
        st = self.inbox.decode(VehicleState, payload_bytes(sample), str(sample.key_expr))
        if st is not None:
            self._sim_state = st

    def _on_cmd(self, sample) -> None:
        key = str(sample.key_expr)
        cmd = self.inbox.decode(VelocityCommand, payload_bytes(sample), key)
        if cmd is None:
            return
        if not command_is_sane(cmd):
            self.inbox.drop(key, f"VelocityCommand beyond {MAX_CMD_MPS:g} m/s or {MAX_YAW_RATE:g} rad/s")
            return
        self._cmd = (cmd, time.monotonic())

    def _range_state(self) -> VehicleState | None:
        """The autopilot's state while fresh, else the sim's (beside the simulator), else None."""
        mav = self._mav_state
        if mav is not None and time.monotonic() - mav[1] <= STATE_FRESH_S:
            return mav[0]
        return self._sim_state

    # -- MAVLink side ----------------------------------------------------------------

    def _send(self, what: str, fn, **fields) -> None:
        try:
            with self._lock:
                fn(**fields)
            self.counts[what] += 1
        except OSError as e:  # nobody listening yet on a UDP port, a serial line unplugged
            log.debug("%s not sent: %s", what, e)
        except (OverflowError, struct.error) as e:  # a value MAVLink cannot carry: a bug upstream, never a crash
            self.inbox.drop(f"mavlink/{what}", f"not sent, a field does not fit MAVLink: {e}")

    def receive(self, stop: threading.Event) -> None:
        """The receive loop (its own thread): decode, update the autopilot's state, publish it."""
        while not stop.is_set():
            try:
                msg = self.conn.recv_match(blocking=True, timeout=0.2)
            except (OSError, ValueError) as e:  # a refused UDP port, a garbled frame pymavlink could not skip
                log.debug("receive: %s", e)
                stop.wait(0.05)
                continue
            if msg is not None:
                self._handle(msg)

    def _handle(self, msg) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.counts["bad_datagrams"] += 1
            self.inbox.drop("mavlink", "bytes that are not a MAVLink message")
            return
        if kind == "HEARTBEAT" and not self._from_autopilot(msg):
            return  # a ground station or another companion: not the link this bridge watches
        state = self.autopilot.on_message(kind, msg.to_dict(), time.monotonic())
        if state is not None:
            self._mav_state = (state, time.monotonic())
            self.state_pub.put(state.encode())
            self.counts["states"] += 1

    def _from_autopilot(self, msg) -> bool:
        return (msg.autopilot != mavutil.mavlink.MAV_AUTOPILOT_INVALID
                and msg.get_srcComponent() != self.conn.source_component)

    def run(self, stop: threading.Event) -> None:
        """The send loop: HEARTBEAT at 1 Hz, the offboard stream, link changes, until ``stop``."""
        next_beat = next_set = time.monotonic()
        while not stop.is_set():
            now = time.monotonic()
            if now >= next_beat:
                self._send("heartbeat", self.conn.mav.heartbeat_send, type=mavutil.mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                           autopilot=mavutil.mavlink.MAV_AUTOPILOT_INVALID, base_mode=0, custom_mode=0,
                           system_status=mavutil.mavlink.MAV_STATE_ACTIVE)
                next_beat = now + HEARTBEAT_S
            if self.offboard_period_s and now >= next_set:
                self._stream_setpoint(now)
                next_set = now + self.offboard_period_s
            for ev in self.autopilot.check_link(now):
                self.event_pub.put(ev.encode())
                (log.info if ev.kind == "link_back" else log.warning)("%s: %s", ev.kind, ev.reason)
                self._arm_sent = False
            if self.allow_arm and self.autopilot.link_up and not self._arm_sent:
                self._arm_and_switch()
            stop.wait(TICK_S)

    def _stream_setpoint(self, now: float) -> None:
        """The latest command, or a hover once it is stale: the autopilot needs the stream to stay in offboard."""
        cmd = self._cmd
        fresh = cmd is not None and now - cmd[1] <= self.cfg.cmd_timeout_s
        if not fresh and cmd is not None and not self._hover_said:
            log.warning("controller command older than %.1f s: streaming a hover", self.cfg.cmd_timeout_s)
        self._hover_said = not fresh
        boot_ms = int((now - self._t0) * 1000) & 0xFFFFFFFF
        self._send("setpoint", self.conn.mav.set_position_target_local_ned_send, target_system=self.conn.target_system,
                   target_component=self.conn.target_component, **velocity_setpoint(cmd[0] if fresh else None, boot_ms))

    def _arm_and_switch(self) -> None:
        """--allow-arm only: ask for the offboard/guided mode and arm, once per link-up."""
        self._arm_sent = True
        m = mavutil.mavlink
        log.warning("--allow-arm: switching to %s and arming", "OFFBOARD" if self.cfg.autopilot == "px4" else "GUIDED")
        for command, params in ((m.MAV_CMD_DO_SET_MODE, (m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                                         OFFBOARD_MODE[self.cfg.autopilot], 0, 0, 0, 0, 0)),
                                (m.MAV_CMD_COMPONENT_ARM_DISARM, (1, 0, 0, 0, 0, 0, 0))):
            self._send("command", self.conn.mav.command_long_send, target_system=self.conn.target_system,
                       target_component=self.conn.target_component, command=command, confirmation=0,
                       param1=params[0], param2=params[1], param3=params[2], param4=params[3], param5=params[4],
                       param6=params[5], param7=params[6])

    def summary(self) -> str:
        c = self.counts
        return " ".join(f"{k}={v}" for k, v in c.items()) + f" dropped_bad_zenoh={self.inbox.dropped}"

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.token.undeclare()


def endpoint(text: str) -> str:
    if not _ENDPOINT.match(text.strip()):
        raise argparse.ArgumentTypeError(f"--mavlink (or env MAVLINK_ENDPOINT): {text!r} is not udpin:HOST:PORT, "
                                         "udpout:HOST:PORT, tcp:HOST:PORT or SERIAL_DEVICE,BAUD")
    return text.strip()


def connect(spec: str, autopilot: str, system_id: int, component_id: int):
    """A pymavlink connection for ``spec`` (serial ``DEVICE,BAUD`` split here)."""
    kw = {"source_system": system_id, "source_component": component_id, "dialect": DIALECT[autopilot],
          "robust_parsing": True}
    if "," in spec:
        device, baud = spec.rsplit(",", 1)
        return mavutil.mavlink_connection(device, baud=int(baud), **kw)
    return mavutil.mavlink_connection(spec, **kw)


def parse_args(argv=None) -> argparse.Namespace:
    env = os.environ.get
    p = argparse.ArgumentParser(prog="python -m services.mavlink_bridge", description=__doc__.splitlines()[0])
    g = p.add_argument_group("mavlink")
    g.add_argument("--mavlink", type=endpoint, default=env("MAVLINK_ENDPOINT"), required=env("MAVLINK_ENDPOINT") is None,
                   help="udpin:0.0.0.0:14540 (PX4 SITL sends its onboard link there), udpout:HOST:PORT, tcp:HOST:PORT or "
                        "/dev/ttyUSB0,921600 (env MAVLINK_ENDPOINT)")
    g.add_argument("--autopilot", type=one_of(AUTOPILOTS, "--autopilot (or env MAVLINK_AUTOPILOT)"),
                   default=env("MAVLINK_AUTOPILOT", "px4"), metavar="{" + ",".join(AUTOPILOTS) + "}",
                   help="whose LANDING_TARGET receiver to speak to (angles differ) (env MAVLINK_AUTOPILOT; default px4)")
    g.add_argument("--system-id", type=number("--system-id (or env MAVLINK_SYSTEM_ID)", int, 1, 255),
                   default=env("MAVLINK_SYSTEM_ID", "1"), help="this companion's MAVLink system id, 1..255 (the "
                   "vehicle's, as companions use) (env MAVLINK_SYSTEM_ID; default 1)")
    g.add_argument("--component-id", type=number("--component-id (or env MAVLINK_COMPONENT_ID)", int, 1, 255),
                   default=env("MAVLINK_COMPONENT_ID", "191"),
                   help="component id, 1..255 (env MAVLINK_COMPONENT_ID; default 191, MAV_COMP_ID_ONBOARD_COMPUTER)")
    g.add_argument("--offboard", action="store_true", default=env("MAVLINK_OFFBOARD", "") == "1",
                   help="stream the controller's velocity commands as SET_POSITION_TARGET_LOCAL_NED (env MAVLINK_OFFBOARD=1; "
                        "default off: targets only)")
    g.add_argument("--offboard-hz", type=number("--offboard-hz (or env MAVLINK_OFFBOARD_HZ)", float, 10.0, 100.0),
                   default=env("MAVLINK_OFFBOARD_HZ", "20"), help="set-point stream rate, 10..100 Hz (PX4 leaves "
                   "offboard below 2 Hz) (env MAVLINK_OFFBOARD_HZ; default 20)")
    g.add_argument("--allow-arm", action="store_true", default=env("MAVLINK_ALLOW_ARM", "") == "1",
                   help="with --offboard: switch to OFFBOARD (PX4) / GUIDED (ArduPilot) and arm (env MAVLINK_ALLOW_ARM=1; "
                        "default never)")
    g.add_argument("--hfov-deg", type=number("--hfov-deg (or env MAVLINK_HFOV_DEG)", float, above=0.0, hi=179.0),
                   default=env("MAVLINK_HFOV_DEG", "90"),
                   help="camera FOV for Targets without intrinsics, deg (env MAVLINK_HFOV_DEG; default 90, the sim's)")
    g.add_argument("--link-timeout-s", type=number("--link-timeout-s (or env MAVLINK_LINK_TIMEOUT_S)", float, above=0.0),
                   default=env("MAVLINK_LINK_TIMEOUT_S", "3"),
                   help="no autopilot HEARTBEAT this long = link lost, s (env MAVLINK_LINK_TIMEOUT_S; default 3)")
    zs.add_args(p)
    a = p.parse_args(argv)
    if a.allow_arm and not a.offboard:
        p.error("--allow-arm: needs --offboard (arming without a set-point stream would leave the vehicle idle)")
    return a


def main(args: argparse.Namespace) -> int:
    keys, conf = zs.keys_from_args(args), zs.config_from_args(args)
    cfg = BridgeConfig(args.autopilot, args.hfov_deg, args.link_timeout_s)
    try:
        conn = connect(args.mavlink, args.autopilot, args.system_id, args.component_id)
    except (OSError, ValueError) as e:
        raise SystemExit(f"mavlink_bridge: --mavlink {args.mavlink}: {e}") from None
    stop = stop_on_signals()
    with zs.open_session(conf, stop) as session:
        bridge = Bridge(session, keys, conn, cfg, args.offboard_hz if args.offboard else 0.0, args.allow_arm)
        rx = threading.Thread(target=bridge.receive, args=(stop,), name="mavlink-rx", daemon=True)
        rx.start()
        log.info("mavlink bridge up: %s (%s, system %d component %d), offboard %s, arm %s, namespace %s",
                 args.mavlink, args.autopilot, args.system_id, args.component_id,
                 f"{args.offboard_hz:g} Hz" if args.offboard else "off", "allowed" if args.allow_arm else "never",
                 keys.ns)
        bridge.run(stop)
        rx.join(1.0)
        log.info("mavlink bridge stopped: %s", bridge.summary())
        bridge.close()
    conn.close()
    return 0


if __name__ == "__main__":
    a = parse_args()
    zs.setup_logging(a.log_level, "mavlink_bridge")
    raise SystemExit(main(a))
