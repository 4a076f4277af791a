"""Fly landing trials through the real stack: router, services as processes.

:class:`LandingRunner` starts the services of one model configuration with
:class:`common.launch.Stack` (wired by compose.yaml), opens a client session,
and flies trials one after another through the sim's reset queryable,
recording what every service said until the trial ends.
"""
from __future__ import annotations

import json
import logging
import math
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from common.keys import Keys
from common.launch import Stack, free_port, make_sink
from common.keys import EXPERTS
from common.messages import (Detections, Event, Frame, MessageError, PadPrior, ResetReply, ResetRequest, Target,
                             Truth, VehicleState, VelocityCommand)
from experiments.landing import diagnosis
from common.session import harness_login, make_config, open_session
from services.fusion.core import MODES
from services.fusion.gates import HARNESS_ENV

log = logging.getLogger("runner")

MODELS = MODES  # fusion's modes are the models a trial compares
TERMINAL = ("touchdown", "crash", "timeout", "abort", "decoy_landing")
SETTLE_S = 2.0  # after the terminal Event, how long the last frame's state and command may still take, s
RECORD_LINGER_S = 0.5  # after a recorded trial's end, so that its last messages reach the recorder too, s
DOWN_CHECK_S = 1.0  # how often a trial in flight checks that none of its stack's services is down for good, s
SERVICES = {"dual": ["sim", "far_expert", "near_expert", "fusion", "controller"],
            "near": ["sim", "near_expert", "fusion", "controller"],
            "far": ["sim", "far_expert", "fusion", "controller"]}


@dataclass(frozen=True)
class ModelConfig:
    """One configuration to compare: fusion mode, gate and smoothing."""

    name: str
    mode: str = "dual"  # dual | near | far
    gate: str = "paper"  # paper | confidence | tracked
    smoothing: str = "ma5"  # ma5 | kalman | none

    def env(self) -> dict[str, str]:
        return {"FUSION_MODE": self.mode, "FUSION_GATE": self.gate, "FUSION_SMOOTHING": self.smoothing}


@dataclass
class TrialResult:
    trial: str
    model: str
    start: list[float]
    outcome: str = "hang"  # touchdown | crash | timeout | abort | decoy_landing | hang
    success: bool = False
    touchdown: list[float] | None = None  # x, y, z where it ended, m
    error_m: float = float("nan")  # horizontal distance to the pad where it ended, m
    touchdown_vz: float = 0.0
    reason: str = ""
    sim_time_s: float = 0.0
    wall_time_s: float = 0.0
    frames: int = 0
    selections: dict = field(default_factory=dict)  # expert -> frames it was chosen
    track: list = field(default_factory=list)  # [t, x, y, z, agl, phase, expert]
    phases: list = field(default_factory=list)  # [t, phase] on each change
    events: list = field(default_factory=list)
    diagnosis: dict = field(default_factory=dict)  # experiments.landing.diagnosis.summarize of the frames
    expert_cpu_s: dict = field(default_factory=dict)  # expert -> CPU seconds its detections took (Detections.cpu_ms)
    expert_skipped: dict = field(default_factory=dict)  # expert -> frames it skipped by fusion's schedule


class _Recorder:
    """Collects one trial's messages from subscriber callbacks."""

    def __init__(self, trial: str, lockstep: bool = True):
        self.trial = trial
        self.lockstep = lockstep  # the sim waits for the command of every frame it publishes
        self.done = threading.Event()
        self.lock = threading.Lock()
        self.last_state: VehicleState | None = None
        self.by_seq: dict[int, VehicleState] = {}
        self.expert_by_seq: dict[int, str] = {}
        self.phase = ""
        self.last_cmd_seq = self.last_target_seq = -1  # the newest command's and Target's seq
        self.result_event: Event | None = None
        self.r_track, self.r_phases, self.r_events, self.selections = [], [], [], {}
        # The diagnosis: each frame's truth, the experts' boxes and the gate's raw box, by seq.
        self.truth: dict[int, Truth] = {}
        self.boxes: dict[int, dict[str, list]] = {}
        self.chosen: dict[int, list] = {}
        self.chosen_expert: dict[int, str] = {}
        self.cpu_ms: dict[str, float] = {}
        self.skipped: dict[str, int] = {}

    def _after_end(self, seq: int) -> bool:
        end = self.result_event
        return end is not None and seq > end.seq

    def on_truth(self, t: Truth) -> None:
        if t.trial == self.trial:
            with self.lock:
                if not self._after_end(t.seq):
                    self.truth[t.seq] = t

    def on_detections(self, det: Detections) -> None:
        if det.trial == self.trial:
            with self.lock:
                if not self._after_end(det.seq):
                    self.boxes.setdefault(det.seq, {})[det.expert] = diagnosis.box_rows(det)
                    self.cpu_ms[det.expert] = self.cpu_ms.get(det.expert, 0.0) + det.cpu_ms
                    self.skipped[det.expert] = self.skipped.get(det.expert, 0) + det.skipped

    def diagnosis(self) -> dict:
        """Each frame's verdict against the sim's truth (experiments.landing.diagnosis)."""
        with self.lock:
            letters, on_twin, per_frame = [], 0, []
            for seq in sorted(self.truth):
                t, chosen = self.truth[seq], self.chosen.get(seq, [])
                boxes = self.boxes.get(seq, {})
                letters.append(diagnosis.verdict(t.pad_box, boxes, chosen))
                on_twin += diagnosis.on_box(chosen, t.twin_box)
                kept = [sorted(boxes.get(e, []), key=lambda b: -b[4])[:diagnosis.BOXES_KEPT] for e in EXPERTS]
                per_frame.append([seq, t.pad_box, self.chosen_expert.get(seq, "none"), chosen,
                                  *[[[round(v, 2) for v in b] for b in bs] for bs in kept]])
            return diagnosis.summarize("".join(letters), on_twin, per_frame, EXPERTS)

    def on_state(self, st: VehicleState) -> None:
        if st.trial == self.trial:
            with self.lock:
                end = self.result_event
                if end is not None and st.seq > end.seq:
                    return  # the sim flies on after a controller's abort: not part of the trial
                self.last_state = self.by_seq[st.seq] = st
                self.r_track.append([round(st.t, 2), round(st.x, 3), round(st.y, 3), round(st.z, 3), round(st.agl, 3),
                                     self.phase, self.expert_by_seq.get(st.seq - 1, "")])

    def on_target(self, tg: Target) -> None:
        if tg.trial == self.trial:
            with self.lock:
                end = self.result_event
                if end is not None and tg.seq > end.seq:
                    return  # after a controller's abort fusion decides on: not part of the trial
                self.last_target_seq = max(self.last_target_seq, tg.seq)
                self.expert_by_seq[tg.seq] = tg.expert
                self.chosen[tg.seq] = tg.raw_box
                self.chosen_expert[tg.seq] = tg.expert
                self.selections[tg.expert] = self.selections.get(tg.expert, 0) + 1

    def on_cmd(self, cmd: VelocityCommand) -> None:
        if cmd.trial != self.trial:
            return
        with self.lock:
            end = self.result_event
            if end is not None and cmd.seq > end.seq:
                return
            self.last_cmd_seq = max(self.last_cmd_seq, cmd.seq)
            if cmd.phase != self.phase:
                self.phase = cmd.phase
                self.r_phases.append([round(cmd.t, 2), cmd.phase])

    def settled(self) -> bool:
        """Whether the messages of the trial's last frame are in. For the controller's abort (of frame k) that
        is the sim's state k, fusion's Target k and the controller's command k: each comes from its own
        publisher, so under load the Event may overtake them (seen as a missing last frame, phase or choice
        in 3 of 30 rows). A sim Event is the sim's own last word (its seq is the step after the last frame),
        but fusion's Target of the last commanded frame may still be on its way (the controller answered
        it, so fusion sent it): wait for it, or a choice goes uncounted (1 of 200 rows of bench.workers).
        In lock-step the last frame (the Event's seq - 1), when the camera published it (its Truth, sent before
        the frame, is in), was commanded, so its Target and command come: wait for both (the newest command's
        Target alone missed one choice in 13 of 430 benchmark rows, when that command was late too)."""
        with self.lock:
            ev = self.result_event
            if ev is None:
                return False
            if ev.source != "controller":
                last = ev.seq - 1
                if self.lockstep and ev.kind != "cmd_timeout" and last in self.truth:
                    return self.last_cmd_seq >= last and self.last_target_seq >= last
                return self.last_target_seq >= self.last_cmd_seq
            return ev.seq in self.by_seq and self.last_cmd_seq >= ev.seq and self.last_target_seq >= ev.seq

    def on_event(self, ev: Event) -> None:
        if ev.trial != self.trial:
            return
        with self.lock:
            self.r_events.append({"kind": ev.kind, "t": round(ev.t, 2), "source": ev.source, "reason": ev.reason})
            if ev.kind in TERMINAL and self.result_event is None:
                self.result_event = ev
                self.done.set()


class _FrameRecorder:
    """Writes one trial's frames as JPEGs and, per frame, what each service saw
    (``frames/<model>/<trial>/000123.jpg`` + ``meta.jsonl``, for the video)."""

    def __init__(self, trial: str, out_dir: Path):
        self.trial, self.dir = trial, out_dir
        out_dir.mkdir(parents=True, exist_ok=True)
        self.meta: dict[int, dict] = {}
        self.lock = threading.Lock()

    def _entry(self, seq: int) -> dict:
        return self.meta.setdefault(seq, {"seq": seq, "far": [], "near": [], "expert": "none", "raw_box": [], "box": []})

    def on_frame(self, frame: Frame) -> None:
        if frame.trial == self.trial:
            import cv2

            cv2.imwrite(str(self.dir / f"{frame.seq:06d}.jpg"), np.ascontiguousarray(frame.image()[..., ::-1]),
                        [cv2.IMWRITE_JPEG_QUALITY, 85])
            with self.lock:
                self._entry(frame.seq)["t"] = frame.t

    def on_detections(self, det: Detections) -> None:
        if det.trial == self.trial:
            with self.lock:
                self._entry(det.seq)[det.expert] = det.boxes[:5]

    def on_target(self, tg: Target) -> None:
        if tg.trial == self.trial:
            with self.lock:
                e = self._entry(tg.seq)
                e.update(expert=tg.expert, raw_box=tg.raw_box, box=tg.box)

    def on_state(self, st: VehicleState) -> None:
        if st.trial == self.trial:
            with self.lock:
                self._entry(st.seq).update(agl=round(st.agl, 2), z=round(st.z, 2))

    def on_cmd(self, cmd: VelocityCommand) -> None:
        if cmd.trial == self.trial:
            with self.lock:
                self._entry(cmd.seq)["phase"] = cmd.phase

    def close(self) -> None:
        with open(self.dir / "meta.jsonl", "w") as f:
            for seq in sorted(self.meta):
                f.write(json.dumps(self.meta[seq]) + "\n")


class LandingRunner:
    """A running stack for one model configuration, flying trials on demand."""

    def __init__(self, model: ModelConfig, *, compose: str | Path = "compose.yaml", namespace: str | None = None,
                 log_path: Path | None = None, extra_env: dict | None = None, ready_timeout_s: float = 120.0,
                 router_port: int | None = None, service_env: dict | None = None, start_services: bool = True):
        """``router_port``: join the router already listening on that local
        port (several vehicles, one router); None starts the stack's own.
        ``extra_env`` goes to every service, ``service_env[name]`` to one.
        ``start_services=False`` (with ``router_port``) starts nothing and flies
        the services that are already up on that router's network (bench.mesh:
        they run on other hosts)."""
        self.model = model
        self.namespace = namespace or f"trials/{model.name}"
        self.keys = Keys(self.namespace)
        env = {**model.env(), HARNESS_ENV: "1", **(extra_env or {})}
        self._log_file = open(log_path, "a") if log_path else None
        # Runners sharing a router (and a log file, appended line by line) name their namespace.
        prefix = f"{self.namespace} " if router_port is not None else ""
        sink = self._sink = make_sink(self._log_file, prefix) if self._log_file else (lambda name, line: None)
        self.stack = Stack(compose, port=free_port() if router_port is None else router_port, env=env,
                           only=SERVICES[model.mode] if start_services else [], namespace=self.namespace, log_sink=sink,
                           router=router_port is None, service_env=service_env)
        self.stack.start()
        try:
            self.session = open_session(make_config("client", [self.stack.endpoint], **harness_login()), max_wait_s=30)
            self._subscribe()
            self._wait_ready(SERVICES[model.mode], ready_timeout_s)
        except BaseException:
            self.stack.stop()
            raise

    def _subscribe(self) -> None:
        self.rec: _Recorder | None = None
        self.frames: _FrameRecorder | None = None
        k = self.keys

        def route(cls, method, target="rec"):
            def cb(sample):
                rec = getattr(self, target)
                if rec is None:
                    return
                try:
                    msg = cls.decode(sample.payload.to_bytes(), str(sample.key_expr))
                except MessageError:
                    return
                getattr(rec, method)(msg)
            return cb

        self.subs = [self.session.declare_subscriber(k.state, route(VehicleState, "on_state")),
                     self.session.declare_subscriber(k.target, route(Target, "on_target")),
                     self.session.declare_subscriber(k.cmd, route(VelocityCommand, "on_cmd")),
                     self.session.declare_subscriber(k.event, route(Event, "on_event")),
                     self.session.declare_subscriber(k.controller_event, route(Event, "on_event")),
                     self.session.declare_subscriber(k.truth, route(Truth, "on_truth")),
                     *[self.session.declare_subscriber(k.detections(e), route(Detections, "on_detections"))
                       for e in EXPERTS]]
        # Only a recorded trial pays for frames and detections reaching the harness.
        self._frame_subs = [(k.frame, route(Frame, "on_frame", "frames")),
                            *[(k.detections(e), route(Detections, "on_detections", "frames")) for e in EXPERTS],
                            (k.target, route(Target, "on_target", "frames")),
                            (k.state, route(VehicleState, "on_state", "frames")),
                            (k.cmd, route(VelocityCommand, "on_cmd", "frames"))]

    def _wait_ready(self, services: list[str], timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        missing = set(services)
        while missing and time.monotonic() < deadline:
            for reply in self.session.liveliness().get(self.keys.alive_any, timeout=2.0):
                if reply.ok is not None:
                    missing.discard(str(reply.ok.key_expr).rsplit("/", 1)[-1])
            if missing:
                dead = [n for n, ok in self.stack.alive().items() if not ok]
                if dead and time.monotonic() > deadline - timeout_s + 20:
                    log.warning("not running yet: %s", ", ".join(dead))
                time.sleep(0.5)
        if missing:
            raise RuntimeError(f"services not ready after {timeout_s:.0f} s: {', '.join(sorted(missing))}")

    def reset(self, req: ResetRequest, timeout_s: float = 30.0) -> ResetReply:
        for reply in self.session.get(self.keys.reset, payload=req.encode(), timeout=timeout_s):
            if reply.ok is not None:
                return ResetReply.decode(reply.ok.payload.to_bytes(), self.keys.reset)
            raise RuntimeError(f"reset failed: {reply.err.payload.to_string()}")
        raise RuntimeError(f"no answer from the sim on {self.keys.reset} within {timeout_s} s")

    def fly(self, req: ResetRequest, wall_timeout_s: float = 900.0, record_frames: Path | None = None,
            record_mcap: Path | None = None, prior: PadPrior | None = None) -> TrialResult:
        """Fly one trial to its end (or ``wall_timeout_s``) and return what happened.
        With ``record_frames`` (a directory), its frames are kept for a video;
        with ``record_mcap`` (a file), services.recorder records the trial's namespace there;
        ``prior`` (the mission's prior of the pad, for the prior gate) is sent before the reset."""
        rec = _Recorder(req.trial, lockstep=req.mode == "lockstep")
        self.rec = rec
        subs = []
        if record_frames is not None:
            self.frames = _FrameRecorder(req.trial, Path(record_frames))
            subs = [self.session.declare_subscriber(key, cb) for key, cb in self._frame_subs]
        mcap = self._recorder(req, Path(record_mcap)) if record_mcap is not None else None
        t0 = time.monotonic()
        if prior is not None:
            self.session.put(self.keys.pad_prior, prior.encode())
        try:
            reply = self.reset(req)
            if not reply.ok:
                raise ValueError(reply.error)
            finished = self._wait_done(rec, req.trial, t0 + wall_timeout_s)
            settle_until = time.monotonic() + SETTLE_S
            while finished and not rec.settled() and time.monotonic() < settle_until:
                time.sleep(0.01)
        finally:
            if mcap is not None:
                time.sleep(RECORD_LINGER_S)
                mcap.stop()
        self.rec = None
        if self.frames is not None:
            for sub in subs:
                sub.undeclare()
            self.frames.close()
            self.frames = None
        res = TrialResult(trial=req.trial, model=self.model.name, start=[req.x, req.y, req.z, req.yaw],
                          wall_time_s=round(time.monotonic() - t0, 2), track=rec.r_track, phases=rec.r_phases,
                          events=rec.r_events, selections=rec.selections, frames=len(rec.r_track),
                          diagnosis=rec.diagnosis(),
                          expert_cpu_s={e: round(ms / 1000.0, 3) for e, ms in sorted(rec.cpu_ms.items())},
                          expert_skipped=dict(sorted(rec.skipped.items())))
        ev = rec.result_event
        if finished and ev is not None:
            res.outcome, res.reason, res.sim_time_s = ev.kind, ev.reason, round(ev.t, 2)
            res.success = ev.kind == "touchdown"
        # Where it ended: the sim's Event says; for the controller's (abort), the state
        # of the frame it answered last, not whichever state arrived last (a race).
        if ev is not None and ev.source == "sim":
            end = ev
        else:
            end = rec.by_seq.get(ev.seq, rec.last_state) if ev is not None else rec.last_state
        if end is not None:
            res.touchdown = [round(end.x, 3), round(end.y, 3), round(end.z, 3)]
            res.error_m = math.hypot(end.x - req.helipad_x, end.y - req.helipad_y)
            res.touchdown_vz = round(getattr(end, "vz", 0.0), 3)
            if not res.sim_time_s:
                res.sim_time_s = round(end.t, 2)
        return res

    def _wait_done(self, rec: "_Recorder", trial: str, deadline: float) -> bool:
        """Wait for the trial's end (True) or the deadline (False); a service of this stack left down for good
        raises: its trial would end by timeout and be recorded as a failure of the model, not of the harness."""
        while not rec.done.wait(DOWN_CHECK_S):
            down = self.stack.down()
            if down:
                raise RuntimeError(f"trial {trial}: {', '.join(down)} exited and will not be restarted (see the "
                                   "services' log); the trial is not recorded")
            if time.monotonic() >= deadline:
                return False
        return True

    def _recorder(self, req: ResetRequest, out: Path):
        from services.recorder.process import RecorderProcess

        sink = (lambda line: self._sink("recorder", line)) if self._log_file else None
        return RecorderProcess(out, self.namespace, self.stack.endpoint, scene_seed=req.scene_seed,
                               helipad=(req.helipad_x, req.helipad_y), log_sink=sink)

    def close(self) -> None:
        try:
            self.session.close()
        finally:
            self.stack.stop()
            if self._log_file:
                self._log_file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def result_dict(r: TrialResult, with_track: bool = True) -> dict:
    d = asdict(r)
    if not with_track:  # the per-frame records: files of their own beside trials.jsonl
        d.pop("track")
        d.pop("diagnosis")
    return d
