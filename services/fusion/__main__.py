"""Fusion service: both experts' detections in, one Target per frame out.

    python -m services.fusion [--fusion-mode dual|near|far]
        [--gate paper|confidence|uncertainty|learned|tracked|prior|oracle]
        [--smoothing ma5|kalman|none] [--window N] [--deadline-s S] [options]
        [--connect ...] [--namespace ...]

Subscribes ``{ns}/expert/{far,near}/detections`` and ``{ns}/sim/event``
(with ``--gate prior`` also ``{ns}/sim/state`` and ``{ns}/mission/pad_prior``;
with the harness-only ``--gate oracle`` ``{ns}/sim/truth``),
publishes ``{ns}/fusion/target`` (with ``--schedule gated`` also ``{ns}/fusion/schedule``), holds the liveliness token
``{ns}/alive/fusion`` and watches ``{ns}/alive/{far,near}_expert`` so that a
frame never waits for an expert that is gone. The logic is
:class:`services.fusion.core.Fusion`; this file only wires it to Zenoh.
"""
from __future__ import annotations

import argparse
import logging
import os
import threading
import time

import zenoh

from common import params
from common.keys import EXPERTS, Keys
from common.messages import (MAX_BOX_FRAMES, Detections, Event, PadPrior, Target, Truth, VehicleState,
                             box_within_reach)
from common.service import Inbox, payload_bytes, stop_on_signals
from common.session import add_args, config_from_args, keys_from_args, open_session, parse_checked, setup_logging
from services.fusion.core import Fusion, FusionConfig
from services.fusion.gates import HARNESS_ENV, HARNESS_ONLY
from services.fusion.learned import GateModel

log = logging.getLogger("fusion")

POLL_S = 0.01          # deadline poll period, s
LIVELINESS_GET_S = 1.0  # how long the start-up liveliness query may take, s
def impossible_box(det: Detections, width: int, height: int) -> str | None:
    """Why a box of ``det`` cannot be in a ``width`` x ``height`` frame (None if every box can)."""
    for i, (u, v, w, h, _) in enumerate(det.boxes):
        if not box_within_reach(u, v, w, h, width, height):
            return (f"Detections.boxes[{i}]: ({u:g}, {v:g}, {w:g}, {h:g}) px is more than {MAX_BOX_FRAMES:g} "
                    f"frames out or across a {width}x{height} frame")
    return None


# -- command line -----------------------------------------------------------------


ENV_PREFIX = "FUSION"
DECLARATIONS = [(FusionConfig, ENV_PREFIX)]  # every option; the README table is generated from these


def build_parser() -> argparse.ArgumentParser:
    """Options of every FusionConfig field; each default also comes from FUSION_<FIELD> (the option wins)."""
    p = argparse.ArgumentParser(prog="python -m services.fusion", description=__doc__.splitlines()[0])
    params.add_options(p, FusionConfig, ENV_PREFIX, "fusion")
    add_args(p)
    return p


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Parse and check the options as one FusionConfig (its errors exit like argparse's)."""
    return parse_checked(build_parser(), config_from, argv)


def config_from(args: argparse.Namespace) -> FusionConfig:
    cfg = params.build(FusionConfig, args, ENV_PREFIX)
    if cfg.gate in HARNESS_ONLY and os.environ.get(HARNESS_ENV) != "1":
        raise ValueError(f"--gate {cfg.gate}: reads the sim's truth, so only the trials harness may run it "
                         f"(it sets {HARNESS_ENV}=1); never a deployable gate")
    if cfg.gate == "learned":
        try:
            GateModel.load(cfg.learned_model)  # a missing or malformed model exits here, naming the file
        except ValueError as e:
            raise ValueError(f"--learned-model: {e}") from None
    return cfg


# -- the shell -----------------------------------------------------------------------


class FusionService:
    """Wires a :class:`Fusion` core to a Zenoh session (callbacks run on Zenoh threads)."""

    def __init__(self, session: zenoh.Session, keys: Keys, cfg: FusionConfig):
        self.core = Fusion(cfg)
        self.keys = keys
        self.inbox = Inbox(log)
        self.published = 0
        self._lock = threading.Lock()  # the core is not thread-safe; Zenoh calls back from its own threads
        self._alive_tokens: set[str] = set()
        self._liveliness_known = False
        self._expert_of = {keys.alive(f"{e}_expert"): e for e in EXPERTS}
        self._pub = session.declare_publisher(keys.target)
        self._schedule_pub = session.declare_publisher(keys.schedule) if cfg.schedule == "gated" else None
        self._token = session.liveliness().declare_token(keys.alive("fusion"))
        self._subs = [session.declare_subscriber(keys.detections(e), self._on_detections) for e in EXPERTS]
        self._subs.append(session.declare_subscriber(keys.event, self._feed(Event, self.core.on_event)))
        if cfg.gate == "oracle":  # the sim's truth: only the harness-only oracle gate reads it
            self._subs.append(session.declare_subscriber(keys.truth, self._feed(Truth, self.core.on_truth)))
        if cfg.gate == "prior":  # the pose projects the mission's prior of the pad into each frame
            self._subs.append(session.declare_subscriber(keys.state, self._feed(VehicleState, self.core.on_state)))
            self._subs.append(session.declare_subscriber(keys.pad_prior, self._feed(PadPrior, self.core.on_prior)))
        self._subs.append(session.liveliness().declare_subscriber(keys.alive_any, self._on_liveliness, history=True))
        self._query_liveliness(session)

    def _query_liveliness(self, session: zenoh.Session) -> None:
        """Learn which experts are alive now (an expert that never started is then not waited for)."""
        found = set()
        for reply in session.liveliness().get(self.keys.alive_any, timeout=LIVELINESS_GET_S):
            if reply.ok is not None and str(reply.ok.key_expr) in self._expert_of:
                found.add(self._expert_of[str(reply.ok.key_expr)])
        with self._lock:
            self._alive_tokens |= found
            self._liveliness_known = True
            self.core.set_expected(self._alive_tokens)

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        expert = self._expert_of.get(str(sample.key_expr))
        if expert is None:
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive_tokens.add(expert)
            else:
                self._alive_tokens.discard(expert)
                log.warning("%s expert's liveliness token is gone; frames no longer wait for it", expert)
            if self._liveliness_known:
                self.core.set_expected(self._alive_tokens)

    def _on_detections(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        det = self.inbox.decode(Detections, payload_bytes(sample), key)
        if det is None:
            return
        if det.expert != key.split("/")[-2]:
            self.inbox.drop(key, f"Detections.expert: {det.expert!r} does not match the key")
            return
        why = impossible_box(det, self.core.cfg.width, self.core.cfg.height)
        if why is not None:
            self.inbox.drop(key, why)
            return
        with self._lock:
            self._publish(self.core.on_detections(det, time.monotonic()))

    def _feed(self, cls, method):
        """A subscriber callback: decode ``cls`` (a bad payload is counted and logged once) and hand it to
        the core's ``method`` under the lock."""
        def on_sample(sample: zenoh.Sample) -> None:
            msg = self.inbox.decode(cls, payload_bytes(sample), str(sample.key_expr))
            if msg is not None:
                with self._lock:
                    method(msg)
        return on_sample

    def poll(self) -> None:
        """Publish the frames whose deadline passed."""
        with self._lock:
            self._publish(self.core.poll(time.monotonic()))

    def _publish(self, targets: list[Target]) -> None:
        for t in targets:
            # The schedule first: in lock-step it must reach the experts before the frame this Target lets the
            # sim render (the controller commands on the Target, then the sim steps).
            sched = self.core.schedule_after(t) if self._schedule_pub is not None else None
            if sched is not None:
                self._schedule_pub.put(sched.encode())
            self._pub.put(t.encode())
            self.published += 1

    def summary(self) -> str:
        by_key = " ".join(f"{k}={n}" for k, n in sorted(self.inbox.by_key.items())) or "none"
        return f"published={self.published} {self.core.summary()} dropped_bad={self.inbox.dropped} ({by_key})"

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self._token.undeclare()
        self._pub.undeclare()


def main(args: argparse.Namespace, stop: threading.Event | None = None) -> int:
    """Run fusion until ``stop`` is set (SIGINT/SIGTERM when None). Returns an exit code."""
    cfg = config_from(args)
    keys = keys_from_args(args)
    stop = stop if stop is not None else stop_on_signals()
    with open_session(config_from_args(args), stop) as session:
        svc = FusionService(session, keys, cfg)
        schedule = cfg.schedule if cfg.schedule == "both" else (
            f"{cfg.schedule} (rule {cfg.schedule_rule}: far alone while its box is under "
            f"{cfg.schedule_far_below_px:g} px, near alone while its box is over {cfg.schedule_near_above_px:g} px"
            f"{', both after a frame with several boxes of an expert' * cfg.schedule_ambiguous_both}, "
            f"probe every {cfg.schedule_probe_every}"
            f"{f', window on the box, whole frame every {cfg.schedule_window_full_every}' * cfg.schedule_window})")
        log.info("fusion up: mode=%s gate=%s smoothing=%s window=%d deadline=%.3f s schedule=%s, publishing %s",
                 cfg.mode, cfg.gate, cfg.smoothing, cfg.window, cfg.deadline_s, schedule, keys.target)
        while not stop.wait(POLL_S):
            svc.poll()
        svc.poll()
        log.info("fusion stopping: %s", svc.summary())
        svc.close()
    return 0


if __name__ == "__main__":
    a = parse_args()
    setup_logging(a.log_level, "fusion")
    raise SystemExit(main(a))
