"""The simulator service: JSBSim flight and the downward camera, over Zenoh.

    python -m services.sim [--connect tcp/HOST:PORT] [--namespace NS] [options]

Reads ``{ns}/controller/cmd`` and answers the ``{ns}/sim/reset`` queryable;
publishes ``{ns}/sim/state``, ``{ns}/sim/truth`` (where the pad is in the frame: for evaluation) then
``{ns}/sim/frame`` for every step, and
``{ns}/sim/event`` (reset, touchdown, crash, timeout, cmd_timeout).

Lock-step (the default for experiments): frame k is published, and the sim
advances only when command k of the trial arrives, or after
``--cmd-timeout-s`` (logged, an Event ``cmd_timeout``, and the vehicle
hovers for that step). Real time: the sim paces by the wall clock and flies
the newest command; after 0.5 s without one the autopilot holds a hover.
"""
from __future__ import annotations

import argparse
import logging
import queue
import threading
import time
from dataclasses import dataclass

import zenoh

from common import session as zs
from common import params
from common.params import check, param
from common.keys import Keys
from common.messages import Event, MessageError, ResetReply, ResetRequest, VelocityCommand
from common.service import Inbox, payload_bytes, stop_on_signals
from services.sim.core import SimConfig, SimCore

log = logging.getLogger("sim")

HOVER_AFTER_S = 0.5  # real time: hover when the newest command is older than this, s
MAX_COMMAND = 100.0  # |vx|, |vy|, |vz| (m/s) or |yaw_rate| (rad/s) beyond this is impossible: dropped
                     # (the autopilot clips to 12 m/s anyway; ~1e308 overflowed its clip into NaN states)


def impossible_command(cmd: VelocityCommand) -> str | None:
    """Why ``cmd`` cannot be flown (None if it can)."""
    for name in ("vx", "vy", "vz", "yaw_rate"):
        value = getattr(cmd, name)
        if not abs(value) <= MAX_COMMAND:
            return f"VelocityCommand.{name}: {value:g} outside +-{MAX_COMMAND:g}"
    return None


class SimNode:
    """The thin Zenoh shell around :class:`SimCore`; one thread owns the core."""

    def __init__(self, session: zenoh.Session, keys: Keys, core: SimCore, cmd_timeout_s: float):
        self.keys, self.core, self.cmd_timeout_s = keys, core, cmd_timeout_s
        self.inbox = Inbox(log)
        block = zenoh.CongestionControl.BLOCK  # lock-step must never lose a frame
        self.pub_frame = session.declare_publisher(keys.frame, congestion_control=block)
        self.pub_state = session.declare_publisher(keys.state, congestion_control=block)
        self.pub_event = session.declare_publisher(keys.event, congestion_control=block)
        self.pub_truth = session.declare_publisher(keys.truth)  # evaluation only: nothing waits on it
        self.cmds: queue.Queue[VelocityCommand] = queue.Queue()
        self.sub_cmd = session.declare_subscriber(keys.cmd, self._on_cmd)
        self.resets = session.declare_queryable(keys.reset)
        self.token = session.liveliness().declare_token(keys.alive("sim"))
        self.trial = ""
        self.generation = 0  # counts accepted resets
        self.stale = 0  # commands of another seq or trial, ignored while waiting
        self.drained = 0  # commands that arrived with no trial waiting for them
        self.last_cmd, self.last_cmd_wall = None, 0.0
        self.delayed = DelayedPublisher(self.pub_frame)  # real time with camera_latency_ms

    def _on_cmd(self, sample) -> None:
        cmd = self.inbox.decode(VelocityCommand, payload_bytes(sample), self.keys.cmd)
        if cmd is None:
            return
        why = impossible_command(cmd)
        if why is not None:
            self.inbox.drop(self.keys.cmd, why)
            return
        self.cmds.put(cmd)

    # --- resets -----------------------------------------------------------
    def poll_reset(self) -> bool:
        query = self.resets.try_recv()
        if query is None:
            return False
        payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            req = ResetRequest.decode(payload, self.keys.reset)
            self.core.reset(req, self.keys.reset)
        except MessageError as e:
            self.inbox.drop(self.keys.reset, f"reset refused: {e.reason}")  # counted, logged once per kind
            query.reply(self.keys.reset, ResetReply(ok=False, error=str(e)).encode())
            return True
        self.trial = req.trial
        self.generation += 1
        self.last_cmd = None
        self._drain()
        query.reply(self.keys.reset, ResetReply(ok=True, trial=req.trial).encode())
        self.pub_event.put(self.core.reset_event().encode())
        return True

    def _drain(self) -> None:
        """Forget queued commands (of a trial over, or of none), counted in ``drained``."""
        while not self.cmds.empty():
            self.cmds.get_nowait()
            self.drained += 1

    # --- stepping ---------------------------------------------------------
    def publish_observation(self) -> bool:
        """Publish the step's state and frame; False when the camera lost the frame (frame_drop)."""
        st, frame = self.core.observe()
        self.pub_state.put(st.encode())
        if frame is None:
            return False
        self.pub_truth.put(self.core.truth.encode())
        delay_s = self.core.req.camera_latency_ms / 1000.0 if self.core.req.mode == "realtime" else 0.0
        if delay_s > 0:
            self.delayed.put(time.monotonic() + delay_s, frame.encode())
        else:
            self.pub_frame.put(frame.encode())
        return True

    def wait_command(self, stop) -> VelocityCommand | None:
        """Lock-step: the command for the current seq; None after the timeout
        or when a reset arrived meanwhile (``self.generation`` changed)."""
        generation = self.generation
        deadline = time.monotonic() + self.cmd_timeout_s
        while not stop.is_set() and time.monotonic() < deadline:
            if self.poll_reset() and self.generation != generation:
                return None  # a new trial started: do not wait for the old one
            try:
                cmd = self.cmds.get(timeout=0.005)
            except queue.Empty:
                continue
            if cmd.trial == self.trial and cmd.seq == self.core.seq:
                return cmd
            self.stale += 1
            log.log(logging.WARNING if self.stale == 1 else logging.DEBUG,
                    "ignored command seq %d of trial %r (waiting for seq %d of %r; %d ignored so far)",
                    cmd.seq, cmd.trial, self.core.seq, self.trial, self.stale)
        if not stop.is_set():
            log.warning("trial %s: no command for seq %d within %.1f s; hovering", self.trial, self.core.seq,
                        self.cmd_timeout_s)
            self.pub_event.put(Event(kind="cmd_timeout", seq=self.core.seq, t=self.core.t, trial=self.trial,
                                     reason=f"no command within {self.cmd_timeout_s} s", source="sim").encode())
        return None

    def latest_command(self) -> VelocityCommand | None:
        cmd = None
        while not self.cmds.empty():
            c = self.cmds.get_nowait()
            if c.trial == self.trial:
                cmd = c
        return cmd

    def run(self, stop) -> None:
        """Serve resets and fly trials until ``stop`` is set."""
        while not stop.is_set():
            self.poll_reset()
            if self.core.req is None or self.core.done:
                self._drain()  # no trial to command: the queue must not grow while idle
                time.sleep(0.002)
                continue
            if self.core.req.mode == "lockstep":
                self._step_lockstep(stop)
            else:
                self._step_realtime()

    def _step_lockstep(self, stop) -> None:
        generation = self.generation
        if not self.publish_observation():
            self._advance(self.last_cmd)  # no frame, no command to wait for: the last one flies on
            return
        cmd = self.wait_command(stop)
        if self.generation == generation:
            self.last_cmd = cmd
            self._advance(cmd)

    def _step_realtime(self) -> None:
        t0 = time.monotonic()
        self.publish_observation()
        c = self.latest_command()
        if c is not None:
            self.last_cmd, self.last_cmd_wall = c, t0
        fresh = self.last_cmd is not None and t0 - self.last_cmd_wall <= HOVER_AFTER_S
        self._advance(self.last_cmd if fresh else None)
        time.sleep(max(0.0, 1.0 / self.core.req.camera_hz - (time.monotonic() - t0)))

    def _advance(self, cmd) -> None:
        for ev in self.core.advance(cmd):
            self.pub_event.put(ev.encode())


class DelayedPublisher:
    """Puts payloads on a publisher at their due time (monotonic s), in order, from a thread of its own:
    a camera whose frames reach the experts late (real time, ResetRequest.camera_latency_ms)."""

    def __init__(self, publisher):
        self.publisher = publisher
        self.queue: queue.Queue[tuple[float, bytes]] = queue.Queue()
        threading.Thread(target=self._run, name="sim-delayed-frames", daemon=True).start()

    def put(self, due: float, payload: bytes) -> None:
        self.queue.put((due, payload))

    def _run(self) -> None:
        while True:
            due, payload = self.queue.get()  # FIFO: the delay is the same for every frame, so due times rise
            time.sleep(max(0.0, due - time.monotonic()))
            self.publisher.put(payload)


def main(args: argparse.Namespace) -> None:
    keys = zs.keys_from_args(args)
    cfg = params.build(SimConfig, args, ENV_PREFIX)
    stop = stop_on_signals()
    with zs.open_session(zs.config_from_args(args), stop) as session:
        node = SimNode(session, keys, SimCore(cfg), args.cmd_timeout_s)
        log.info("sim ready on %s (camera %dx%d, %.0f deg, physics %.0f Hz)", keys.ns, cfg.width, cfg.height,
                 cfg.fov_deg, cfg.physics_hz)
        node.run(stop)
        by_key = " ".join(f"{k}={n}" for k, n in sorted(node.inbox.by_key.items())) or "none"
        log.info("sim stopped; %d bad messages dropped (%s), %d stale commands ignored, %d with no trial waiting",
                 node.inbox.dropped, by_key, node.stale, node.drained)


ENV_PREFIX = "SIM"


@dataclass(frozen=True)
class ShellConfig:
    """What the Zenoh shell is told besides the core's SimConfig."""

    cmd_timeout_s: float = param(5.0, "lock-step: wait this long for command k, then hover for the step and send a "
                                      "cmd_timeout Event", "s", lo=0.05, hi=600.0)

    def __post_init__(self) -> None:
        check(self)


DECLARATIONS = [(SimConfig, ENV_PREFIX), (ShellConfig, ENV_PREFIX)]  # the README table is generated from these


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m services.sim", description=__doc__.splitlines()[0])
    params.add_options(p, SimConfig, ENV_PREFIX, "sim")
    params.add_options(p, ShellConfig, ENV_PREFIX, "sim service")
    zs.add_args(p)
    return p


def parse_args(argv=None) -> argparse.Namespace:
    return zs.parse_checked(build_parser(), lambda a: (params.build(SimConfig, a, ENV_PREFIX), params.build(ShellConfig, a, ENV_PREFIX)),
                            argv)


if __name__ == "__main__":
    a = parse_args()
    zs.setup_logging(a.log_level, "sim")
    main(a)
