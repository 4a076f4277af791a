"""Controller service: one velocity command per Target, until touchdown.

    python -m services.controller [--a-ref-px2 A] [--kp-lat K] [--ki-lat K] [--kpx-max K]
                                  [--max-lateral-mps V] [--max-descent-mps V] [--final-descent-mps V]
                                  [--t-lost-s T] [--max-retries N] [--connect ...] [--namespace ...]

Subscribes ``{ns}/fusion/target`` and ``{ns}/sim/state`` (only the newest
state is kept, and used only for safety limits) and ``{ns}/sim/event``
(reset); publishes ``{ns}/controller/cmd`` (one VelocityCommand per Target,
same seq, trial and t) and ``{ns}/controller/event`` (``lost``, ``abort``);
holds the liveliness token ``{ns}/alive/controller``. The logic is
:class:`services.controller.core.Controller`; this file only wires it to Zenoh.
"""
from __future__ import annotations

import argparse
import logging
import threading
from collections import Counter
from dataclasses import dataclass

import zenoh

from common import params
from common.params import check, param
from common.keys import STATE_SOURCES, Keys
from common.messages import Event, Target, VehicleState
from common.service import Inbox, payload_bytes, stop_on_signals
from common.session import add_args, config_from_args, keys_from_args, open_session, parse_checked, setup_logging
from services.controller.core import Controller, ControllerConfig

log = logging.getLogger("controller")

ENV_PREFIX = "CONTROLLER"


@dataclass(frozen=True)
class ShellConfig:
    """What the Zenoh shell is told besides the core's ControllerConfig."""

    state_source: str = param("sim", "whose VehicleState feeds the safety limits: sim ({ns}/sim/state) or mavlink "
                                     "({ns}/mavlink/state, a real autopilot through services.mavlink_bridge)",
                              choices=STATE_SOURCES)

    def __post_init__(self) -> None:
        check(self)


DECLARATIONS = [(ControllerConfig, ENV_PREFIX), (ShellConfig, ENV_PREFIX)]  # the README table is generated from these


def build_parser() -> argparse.ArgumentParser:
    """Options of every declared field; each default also comes from CONTROLLER_<FIELD> (the option wins)."""
    p = argparse.ArgumentParser(prog="python -m services.controller", description=__doc__.splitlines()[0])
    params.add_options(p, ControllerConfig, ENV_PREFIX, "controller")
    params.add_options(p, ShellConfig, ENV_PREFIX, "controller service")
    add_args(p)
    return p


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Parse and check the options as one ControllerConfig (its errors exit like argparse's)."""
    return parse_checked(build_parser(), config_from, argv)


def config_from(args: argparse.Namespace) -> ControllerConfig:
    """The config of the options; a cross-field error names the options (not the fields) it is about."""
    return params.build(ControllerConfig, args, ENV_PREFIX)


class ControllerService:
    """Wires a :class:`Controller` core to a Zenoh session (callbacks run on Zenoh threads)."""

    def __init__(self, session: zenoh.Session, keys: Keys, cfg: ControllerConfig, state_source: str = "sim"):
        self.core = Controller(cfg)
        self.state_key = keys.state_from(state_source)
        self.inbox = Inbox(log)
        self.phases: Counter[str] = Counter()
        self.events: Counter[str] = Counter()
        self._state: VehicleState | None = None
        self._lock = threading.Lock()  # the core is not thread-safe; Zenoh calls back from its own threads
        self._cmd_pub = session.declare_publisher(keys.cmd)
        self._event_pub = session.declare_publisher(keys.controller_event)
        self._token = session.liveliness().declare_token(keys.alive("controller"))
        self._subs = [
            session.declare_subscriber(self.state_key, self._on_state),
            session.declare_subscriber(keys.event, self._on_event),
            session.declare_subscriber(keys.target, self._on_target),
        ]

    def _on_state(self, sample: zenoh.Sample) -> None:
        state = self.inbox.decode(VehicleState, payload_bytes(sample), str(sample.key_expr))
        if state is not None:
            with self._lock:
                self._state = state

    def _on_event(self, sample: zenoh.Sample) -> None:
        ev = self.inbox.decode(Event, payload_bytes(sample), str(sample.key_expr))
        if ev is not None and ev.kind == "reset":
            with self._lock:
                self.core.on_event(ev)

    def _on_target(self, sample: zenoh.Sample) -> None:
        target = self.inbox.decode(Target, payload_bytes(sample), str(sample.key_expr))
        if target is None:
            return
        with self._lock:
            if not self.core.admit(target):
                # Of an ended trial (its command would answer a frame of the new one), a duplicate
                # or out of order (a second command for an old frame): counted by the core.
                return
            state = self._state
            if state is not None and state.trial and target.trial and state.trial != target.trial:
                state = None  # a state of another trial says nothing about this one
            cmd, events = self.core.update(target, state, target.t)
            self._cmd_pub.put(cmd.encode())
            self.phases[cmd.phase] += 1
            for ev in events:
                self._event_pub.put(ev.encode())
                self.events[ev.kind] += 1
                log.warning("event %s at t=%.1f s: %s", ev.kind, ev.t, ev.reason)

    def summary(self) -> str:
        phases = " ".join(f"{k}={v}" for k, v in sorted(self.phases.items()))
        events = " ".join(f"{k}={v}" for k, v in sorted(self.events.items())) or "none"
        ignored = " ".join(f"{k}={v}" for k, v in sorted(self.core.counts.items())) or "none"
        return (f"commands={sum(self.phases.values())} ({phases or 'none'}) events: {events} "
                f"state={self.core.state} targets ignored: {ignored} dropped_bad={self.inbox.dropped} "
                f"({_by_key(self.inbox)})")

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self._token.undeclare()
        self._cmd_pub.undeclare()
        self._event_pub.undeclare()


def _by_key(inbox: Inbox) -> str:
    return " ".join(f"{k}={n}" for k, n in sorted(inbox.by_key.items())) or "none"


def main(args: argparse.Namespace, stop: threading.Event | None = None) -> int:
    """Run the controller until ``stop`` is set (SIGINT/SIGTERM when None). Returns an exit code."""
    cfg = config_from(args)
    keys = keys_from_args(args)
    stop = stop if stop is not None else stop_on_signals()
    with open_session(config_from_args(args), stop) as session:
        svc = ControllerService(session, keys, cfg, args.state_source)
        log.info("controller up: A_ref=%.0f px^2 kp=%.2f ki=%.3f kpx_max=%.4f, state from %s, publishing %s",
                 cfg.a_ref_px2, cfg.kp_lat_mps, cfg.ki_lat_mps_s, cfg.kpx_max_mps_per_px, svc.state_key, keys.cmd)
        stop.wait()
        log.info("controller stopping: %s", svc.summary())
        svc.close()
    return 0


if __name__ == "__main__":
    a = parse_args()
    setup_logging(a.log_level, "controller")
    raise SystemExit(main(a))
