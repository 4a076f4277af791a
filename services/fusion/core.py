"""Fusion core: pair the experts' detections by frame, gate, smooth -> Target.

No Zenoh and no clock inside: the shell hands in every message with the
wall time it arrived (``now_s``, any monotonic clock, s) and calls
:meth:`Fusion.poll` often; the core returns the Targets to publish.

Per frame seq the core publishes exactly one Target, in increasing seq order,
valid or not (the lock-step simulator waits for the command of every frame):

1. **pair**: detections are collected per seq until every expected expert
   has answered, or ``deadline_s`` (wall) has passed since the first one
   that ran the network arrived (a skipped answer does not start the wait:
   it comes at once; :meth:`_Pending.due_s`); then the seq is decided with what arrived (dual degrades to one
   expert, never stalls). Deciding seq k first decides every older pending
   seq. Detections for a decided seq (stale, or late past the deadline) and
   repeats are ignored and counted. A frame decided without an expert that
   never answered and with no box chosen is marked ``unseen`` (in real time
   that expert was busy with an earlier frame): no news, not a miss.
2. **gate** (:mod:`services.fusion.gates`): the paper's ``argmin_k D_k`` by
   default.
3. **smooth**: moving average of the last N chosen boxes (paper: N = 5),
   a constant-velocity Kalman smoother, or none.
4. **schedule** (``schedule = gated``, beyond the paper: the paper runs both
   experts on every frame and its gate then throws one away): after each
   Target, which experts should run on the next frame (:meth:`Fusion.schedule_after`):
   the far expert alone while it is in use and its box is small (side under
   ``schedule_far_below_px``), the near expert alone while it is in use and
   its box is large (over ``schedule_near_above_px``), else both. With
   ``schedule_rule = size`` the box's size alone decides, whichever expert drew
   it (a candidate, judged in docs/results/schedule/README.md); with
   ``schedule_ambiguous_both`` a frame on which an expert reported more than one
   box (a second pad or a decoy in view) puts the next one on both, so that the
   gate weighs a box of each expert rather than one expert's best. The experts
   answer a skipped frame with an empty ``skipped`` Detections, so pairing never
   waits for them. With ``schedule_window`` the schedule also names a window:
   the centre of the chosen raw box, so that an expert with a window input
   (the far expert's EXPERT_WINDOW_INPUT) reads only the part of the next frame
   around the pad, at the pad's whole-frame scale; none (the whole frame) on
   every ``schedule_window_full_every``-th frame, so that a better pad is found
   again, and after a frame looked at without a box, unless the last box was
   large (the last metres, below the far expert's range).

State (pending frames, smoothing window, track, last seq) resets on a trial's
reset Event and when detections of a new trial id arrive; late detections of
a trial already left behind are ignored (counted as ``old_trial``).
"""
from __future__ import annotations

import logging
import math
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Iterable

import numpy as np

from common.keys import EXPERTS
from common.geometry import pixel_of
from common.messages import Detections, Event, PadPrior, Schedule, Target, Truth, VehicleState
from common.params import check, nested, param
from common.trial_gate import TrialGate
from services.fusion.learned import GateModel
from services.fusion.gates import (GATES, Candidate, TrackedGate, TrackParams, UncertaintyParams, confidence_gate,
                                   l1_distance, oracle_gate, paper_gate, prior_pick, uncertainty_gate)

log = logging.getLogger("fusion")

MODES = ("dual", "near", "far")
TRUTH_KEPT = 64  # frames of truth (or poses) the oracle (prior) gate holds while their detections are on the way
PRIORS_KEPT = 16  # trials' priors kept (a trial's arrives before its reset)
SMOOTHINGS = ("ma5", "kalman", "none")
SCHEDULES = ("both", "gated")
SCHEDULE_RULES = ("expert", "size")  # what gated keys on: the expert in use and its box, or the box alone


@dataclass(frozen=True)
class FusionConfig:
    """Everything fusion can be told. Defaults are the paper's method.

    ``mode``: ``dual`` (both experts, gated), ``near`` or ``far`` (that
    expert's best box alone, no switching: the paper's baselines).
    ``gate``: ``paper`` (argmin D_k), ``confidence`` or ``tracked`` (see
    :mod:`services.fusion.gates`); only ``dual`` has a choice to make between
    experts, but ``tracked`` also filters a single expert's boxes.
    ``smoothing``: ``ma5`` (moving average over ``window`` frames, the name
    keeps the paper's N = 5 but ``window`` sets N), ``kalman`` or ``none``.
    """

    mode: str = param("dual", "dual: gate between both experts; near/far: that expert alone (the paper's baselines)",
                      choices=MODES, option="--fusion-mode", aliases=("--expert-mode",), dest="fusion_mode")
    gate: str = param("paper", "paper: argmin L1 distance to the centre; confidence; uncertainty: calibrated "
                               "confidence and sigma, agreeing experts fused; tracked: Kalman track with a "
                               "chi-square gate; prior: tracked, started near the mission's prior of the pad; "
                               "oracle: nearest the sim's true pad (trials harness only)",
                      choices=GATES)
    smoothing: str = param("ma5", "ma5: moving average over --window frames; kalman; none", choices=SMOOTHINGS)
    window: int = param(5, "moving-average length N (paper: 5)", "frames", lo=1)
    # Lock-step wants patience (a loaded far expert may take 250 ms, and deciding without it would make runs
    # depend on machine speed); in real time use about one frame period (0.08 s at 10 Hz). A dead expert (no
    # liveliness) is never waited for.
    deadline_s: float = param(1.0, "wall time a frame waits for the slower expert after the first detections of "
                                   "it that ran the network (skips alone: twice this after the first skip; "
                                   "lock-step: patient; real time: about one frame period)", "s", above=0.0)
    width: int = param(448, "camera frame width; the gate's image centre c_x = width / 2", "px", lo=1,
                       option="--frame-width", env="FUSION_FRAME_WIDTH")
    height: int = param(448, "camera frame height; c_y = height / 2", "px", lo=1, option="--frame-height",
                        env="FUSION_FRAME_HEIGHT")
    reset_after_misses: int = param(10, "consecutive frames without a box that clear the smoother", "frames", lo=1)
    nominal_dt_s: float = param(0.1, "frame interval used when frame times do not advance (10 Hz camera)", "s",
                                above=0.0)
    max_dt_s: float = param(1.0, "longer frame gaps are treated as nominal_dt_s (a pause, not motion)", "s", above=0.0)
    # Kalman smoother (smoothing = "kalman"): constant velocity on u, v, w, h independently.
    kalman_meas_std_px: float = param(4.0, "Kalman smoother: noise of each box coordinate (typically 1..20)", "px",
                                      above=0.0)
    kalman_accel_std_px_s2: float = param(80.0, "Kalman smoother: white-noise acceleration of each coordinate "
                                                "(typically 10..500)", "px/s^2", above=0.0)
    # Tracked gate (gate = "tracked" or "prior"): noise model, chi-square gate and timeout.
    track: TrackParams = nested(TrackParams, "track")
    # Uncertainty gate (gate = "uncertainty"): what counts as a pad, and as agreement.
    uncertainty: UncertaintyParams = nested(UncertaintyParams, "uncertainty")
    # Compute-aware scheduling: which experts run on the next frame.
    schedule: str = param("both", "both: every expert on every frame (the paper); gated: publish {ns}/fusion/schedule "
                                  "asking only for the expert in use while the pad is deep inside its regime",
                          choices=SCHEDULES)
    schedule_far_below_px: float = param(40.0, "gated: the far expert alone while its chosen box's side "
                                               "sqrt(w h) is under this (the pad small: high up)", "px", above=0.0)
    schedule_near_above_px: float = param(60.0, "gated: the near expert alone while its chosen box's side is over "
                                                "this (the pad large: low down)", "px", above=0.0)
    schedule_rule: str = param("expert", "gated: expert = one expert alone only while it is the one in use and its "
                                         "box is deep in its regime (as judged); size = by the chosen box's size "
                                         "alone, whichever expert drew it", choices=SCHEDULE_RULES)
    schedule_ambiguous_both: bool = param(False, "gated: both experts after a frame on which an expert reported "
                                                 "more than one box (a second pad or a decoy in view)")
    schedule_probe_every: int = param(5, "gated: every expert runs on each N-th frame (seq % N == 0) all the same, "
                                         "so a skipped expert is never blind for long", "frames", lo=1, hi=1000)
    schedule_window: bool = param(False, "gated: name the chosen box's centre as the next frame's window, which an "
                                         "expert with a window input (EXPERT_WINDOW_INPUT) reads instead of the "
                                         "whole frame")
    schedule_window_full_every: int = param(100, "gated, with a window: no window (the whole frame) on each N-th "
                                                "frame (seq % N == 0), and after a frame without a box unless the "
                                                "last box was over schedule_near_above_px",
                                            "frames", lo=1, hi=100000)
    # Learned gate (gate = "learned"): the model file.
    learned_model: str = param("weights/gate.json", "the learned gate's model (gate=learned), from python -m "
                                                    "experiments.train_gate")
    # Prior gate (gate = "prior"): where the mission believes the pad is.
    pad_prior: str = param("", "X,Y[,Z]: the mission's surveyed pad position, world frame (x east, y north, z the "
                               "roof's height, default 0: the ground), for gate=prior; a trial's PadPrior on {ns}/mission/pad_prior "
                               "overrides it", "m")
    prior_sigma_m: float = param(5.0, "standard deviation of --pad-prior per horizontal axis", "m", above=0.0)
    prior_k_sigma: float = param(3.5, "a track starts only on a box within this many sigma of the prior's "
                                      "projection (plus half the box)", lo=0.5, hi=10.0)

    def __post_init__(self) -> None:
        check(self)
        if self.schedule_far_below_px > self.schedule_near_above_px:
            raise ValueError(f"--schedule-far-below-px ({self.schedule_far_below_px:g}) must not exceed "
                             f"--schedule-near-above-px ({self.schedule_near_above_px:g})")
        self.prior()  # a malformed --pad-prior fails here, naming itself

    def prior(self) -> PadPrior | None:
        """``pad_prior`` as a PadPrior (None when not given)."""
        if not self.pad_prior:
            return None
        try:
            x, y, *z = (float(v) for v in self.pad_prior.split(","))
            if len(z) > 1:
                raise ValueError
        except ValueError:
            raise ValueError(f"--pad-prior: expected X,Y[,Z] in m, got {self.pad_prior!r}") from None
        z = z[0] if z else 0.0
        prior = PadPrior(x=x, y=y, z=z, sigma_m=self.prior_sigma_m)
        prior.validate("--pad-prior")  # a MessageError is a ValueError: one line naming the field
        return prior

    @property
    def experts(self) -> tuple[str, ...]:
        """Experts whose boxes this mode uses, in tie-break order."""
        return EXPERTS if self.mode == "dual" else (self.mode,)


# -- smoothers ------------------------------------------------------------------


class MovingAverage:
    """The paper's smoother: mean of the last N chosen boxes (u, v, w, h)."""

    def __init__(self, n: int):
        self.window: deque[list[float]] = deque(maxlen=n)

    def update(self, box: list[float], dt: float) -> list[float]:
        self.window.append(box)
        return [float(x) for x in np.mean(np.asarray(self.window), axis=0)]

    def reset(self) -> None:
        self.window.clear()


class NoSmoothing:
    def update(self, box: list[float], dt: float) -> list[float]:
        return list(box)

    def reset(self) -> None:
        pass


class KalmanSmoother:
    """Constant-velocity Kalman filter on each of u, v, w, h (px), independently.

    ``meas_std_px``: measurement noise, px; ``accel_std_px_s2``: white-noise
    acceleration, px/s^2 (larger follows faster, smooths less). Returns the
    filtered position after each measurement.
    """

    def __init__(self, meas_std_px: float, accel_std_px_s2: float):
        self.r = meas_std_px ** 2
        self.q = accel_std_px_s2 ** 2
        self.x: np.ndarray | None = None  # (4, 2): position, rate per coordinate
        self.P: np.ndarray | None = None  # (4, 2, 2)

    def reset(self) -> None:
        self.x = self.P = None

    def update(self, box: list[float], dt: float) -> list[float]:
        z = np.asarray(box, dtype=float)
        if self.x is None:
            self.x = np.stack([z, np.zeros(4)], axis=1)
            self.P = np.tile(np.diag([self.r, 100.0 ** 2]), (4, 1, 1))
            return [float(v) for v in z]
        F = np.array([[1.0, dt], [0.0, 1.0]])
        Q = self.q * np.array([[dt ** 4 / 4, dt ** 3 / 2], [dt ** 3 / 2, dt ** 2]])
        x = self.x @ F.T
        P = F @ self.P @ F.T + Q
        s = P[:, 0, 0] + self.r
        k = P[:, :, 0] / s[:, None]                      # (4, 2) gains
        x = x + k * (z - x[:, 0])[:, None]
        P = P - k[:, :, None] * P[:, 0, :][:, None, :]   # (I - K H) P with H = [1, 0]
        self.x, self.P = x, P
        return [float(v) for v in x[:, 0]]


def make_smoother(cfg: FusionConfig):
    if cfg.smoothing == "ma5":
        return MovingAverage(cfg.window)
    if cfg.smoothing == "kalman":
        return KalmanSmoother(cfg.kalman_meas_std_px, cfg.kalman_accel_std_px_s2)
    return NoSmoothing()


# -- pairing -----------------------------------------------------------------------


@dataclass
class _Pending:
    """Detections gathered so far for one frame seq."""

    seq: int
    t: float
    first_s: float  # wall time the first detections of this seq arrived, s
    dets: dict[str, Detections] = field(default_factory=dict)
    computed_s: float | None = None  # wall time the first detections that ran the network arrived, s

    def due_s(self, deadline_s: float) -> float:
        """When the frame is decided with what has arrived. The wait runs from the first answer that ran the
        network: a skipped answer (fusion's schedule) comes at once and says nothing of when the expert that
        runs will answer, so a frame with skips alone waits twice the deadline from the first of them."""
        if self.computed_s is None:
            return self.first_s + 2.0 * deadline_s
        return self.computed_s + deadline_s


def _side(box: list[float]) -> float:
    """A ``[u, v, w, h]`` box's side, sqrt(w h), px: how deep the pad is in an expert's regime."""
    return math.sqrt(max(box[2], 0.0) * max(box[3], 0.0))


def _intrinsics(p: _Pending) -> dict[str, float]:
    """The frame's intrinsics as the experts reported them (every expert sees one frame)."""
    for det in p.dets.values():
        if det.fx > 0 and det.fy > 0:
            return {"fx": det.fx, "fy": det.fy, "cx": det.cx, "cy": det.cy}
    return {}


class Fusion:
    """Pair, gate and smooth the experts' detections into one Target per frame.

    ``on_detections(det, now_s)`` and ``poll(now_s)`` return the Targets now
    decided (seq order); ``on_event(ev)`` / ``reset(trial)`` start a trial;
    ``set_expected(experts)`` names the experts alive (not waited for
    otherwise). ``counts`` holds what happened, for the exit summary.
    """

    def __init__(self, cfg: FusionConfig = FusionConfig()):
        self.cfg = cfg
        self.cx = cfg.width / 2.0
        self.cy = cfg.height / 2.0
        self.counts: Counter[str] = Counter()
        self._alive: set[str] = set(EXPERTS)  # optimistic until told otherwise
        # The trial, the trials left behind and the last decided seq (seqs start at 0: -1 is never newer).
        self.gate = TrialGate(log, self.counts, ended_kind="old_trial", seq_floor=-1)
        self._smoother = make_smoother(cfg)
        self._tracked = TrackedGate(cfg.track) if cfg.gate in ("tracked", "prior") else None
        self._priors: dict[str, PadPrior] = {"": cfg.prior()} if cfg.prior() else {}  # by trial ("" = any)
        # A missing or malformed model is a ValueError naming the file, before anything runs.
        self._learned = GateModel.load(cfg.learned_model) if cfg.gate == "learned" else None
        self._clear()

    # -- trial state -----------------------------------------------------------

    @property
    def trial(self) -> str:
        return self.gate.trial

    def _clear(self) -> None:
        self._pending: dict[int, _Pending] = {}
        self._truth: dict[int, list[float]] = {}  # the oracle gate's: the true pad box by seq
        self._poses: dict[int, tuple] = {}  # the prior gate's: the vehicle pose by seq
        self._last_t: float | None = None  # frame time of the last decided seq, s
        self._last_expert = "none"
        self._prev_pick: list[float] | None = None  # the learned gate's previous box (its temporal context)
        self._misses = 0
        self._ambiguous: dict[int, bool] = {}  # the gated schedule's: seq -> an expert reported several boxes
        self._window_box: list[float] = []  # the schedule window's: the pad's last raw box, frame px
        self._smoother.reset()
        if self._tracked is not None:
            self._tracked.reset()

    def reset(self, trial: str = "") -> None:
        """Forget everything of the previous trial and start ``trial``."""
        self.gate.start(trial)
        self._started(trial)

    def _started(self, trial: str) -> None:
        self._clear()
        self.counts["resets"] += 1
        log.info("reset for trial %r", trial)

    def on_event(self, ev: Event) -> None:
        """A sim Event: ``reset`` starts its trial, other kinds are ignored.

        A reset Event for the trial the core already switched to (its
        detections came first) does not clear that trial a second time.
        """
        if ev.kind == "reset" and self.gate.on_reset_event(ev.trial):
            self._started(ev.trial)

    def set_expected(self, experts: Iterable[str]) -> None:
        """The experts alive now; frames do not wait for the others."""
        alive = {e for e in experts if e in EXPERTS}
        if alive != self._alive:
            log.info("experts alive: %s", ", ".join(sorted(alive)) or "none")
        self._alive = alive

    @property
    def expected(self) -> set[str]:
        """Experts a frame waits for: those of the mode that are alive."""
        return set(self.cfg.experts) & self._alive

    # -- inputs ------------------------------------------------------------------

    def on_prior(self, prior: PadPrior) -> None:
        """A mission's prior of the pad for ``prior.trial`` ("" = every trial without its own)."""
        self._priors[prior.trial] = prior
        log.info("pad prior for trial %r: (%.1f, %.1f, %.1f) m, sigma %.1f m", prior.trial, prior.x, prior.y,
                 prior.z, prior.sigma_m)
        while len(self._priors) > PRIORS_KEPT:
            self._priors.pop(next(k for k in self._priors if k))

    def on_state(self, st: VehicleState) -> None:
        """The vehicle's pose of a frame (the prior gate projects the prior with it; others ignore it)."""
        if self.cfg.gate != "prior" or st.trial != self.trial or self.gate.seq_fault(st.trial, st.seq):
            return
        self._poses[st.seq] = (st.x, st.y, st.z, st.roll, st.pitch, st.yaw)
        while len(self._poses) > TRUTH_KEPT:
            self._poses.pop(min(self._poses))

    def prior_pixel(self, seq: int, intrinsics: dict) -> tuple[float, float, float] | None:
        """Where this trial's prior projects in frame ``seq``: (u, v, radius px), or None when unknown."""
        prior = self._priors.get(self.trial) or self._priors.get("")
        pose = self._poses.pop(seq, None)
        if prior is None or pose is None:
            return None
        fx = intrinsics.get("fx") or self.cx  # unknown intrinsics: the sim's 90 deg camera
        fy = intrinsics.get("fy") or self.cy
        at = pixel_of((prior.x, prior.y, prior.z), pose, fx, fy, intrinsics.get("cx") or self.cx,
                      intrinsics.get("cy") or self.cy)
        if at is None:
            return None
        u, v, depth = at
        return u, v, self.cfg.prior_k_sigma * prior.sigma_m * fx / depth

    def on_truth(self, truth: Truth) -> None:
        """The sim's truth of a frame (the oracle gate's input; other gates ignore it)."""
        if self.cfg.gate != "oracle" or truth.trial != self.trial or self.gate.seq_fault(truth.trial, truth.seq):
            return
        self._truth[truth.seq] = truth.pad_box
        while len(self._truth) > TRUTH_KEPT:
            self._truth.pop(min(self._truth))

    def on_detections(self, det: Detections, now_s: float) -> list["Target"]:
        """Take one expert's detections; return the Targets this decides."""
        if det.expert not in EXPERTS:
            self._count_once("unknown_expert", f"detections from unknown expert {det.expert!r} ignored")
            return []
        if self.gate.is_ended(det.trial):
            self._count_once("old_trial", f"detections of {det.expert} for seq {det.seq} of the ended "
                                          f"trial {det.trial!r} ignored")
            return []
        if self.gate.follow(det.trial):
            self._started(det.trial)
        if self.gate.seq_fault(det.trial, det.seq) is not None:
            self._count_once("stale", f"detections of {det.expert} for seq {det.seq} <= last decided "
                                      f"seq {self.gate.last_seq} ignored (late or stale)")
            return []
        p = self._pending.get(det.seq)
        if p is None:
            p = self._pending[det.seq] = _Pending(det.seq, det.t, now_s)
        if det.expert in p.dets:
            self._count_once("duplicate", f"second detections of {det.expert} for seq {det.seq} ignored")
            return []
        p.dets[det.expert] = det
        if det.skipped:
            self.counts[f"skipped_{det.expert}"] += 1
        elif p.computed_s is None:
            p.computed_s = now_s
        if self.expected <= p.dets.keys():
            return self._decide_through(det.seq, now_s)
        return []

    def poll(self, now_s: float) -> list["Target"]:
        """Decide the frames that are complete or past their deadline."""
        ready = [s for s, p in self._pending.items()
                 if self.expected <= p.dets.keys() or now_s >= p.due_s(self.cfg.deadline_s)]
        return self._decide_through(max(ready), now_s) if ready else []

    def _count_once(self, kind: str, msg: str) -> None:
        """Count an ignored input; log the first of each kind at WARNING."""
        self.gate.ignore(kind, msg)

    # -- deciding ----------------------------------------------------------------

    def _decide_through(self, seq: int, now_s: float) -> list[Target]:
        """Decide every pending seq <= ``seq``, oldest first."""
        out = []
        for s in sorted(k for k in self._pending if k <= seq):
            p = self._pending.pop(s)
            missing = self.expected - p.dets.keys()
            if missing:
                why = "deadline" if s == seq and now_s >= p.due_s(self.cfg.deadline_s) else "overtaken"
                self.counts[why] += 1
                self._count_once(f"missing_{why}", f"seq {s} decided without {', '.join(sorted(missing))} ({why})")
            out.append(self._decide(p, bool(missing)))
        return out

    def _frame_dt(self, t: float) -> float:
        """Seconds since the previous decided frame (nominal when unknown or odd)."""
        if self._last_t is None:
            return self.cfg.nominal_dt_s
        dt = t - self._last_t
        return dt if 0.0 < dt <= self.cfg.max_dt_s else self.cfg.nominal_dt_s

    def _candidates(self, p: _Pending) -> tuple[dict[str, Candidate], list[Candidate]]:
        """Best box per expert in use (fixed order) and every box of those experts."""
        best: dict[str, Candidate] = {}
        every: list[Candidate] = []
        for e in self.cfg.experts:
            det = p.dets.get(e)
            if det is None or not det.boxes:  # a skipped frame (fusion's schedule) has none either
                continue
            sigmas = det.sigma_px or [0.0] * len(det.boxes)
            cal = det.conf_cal or [-1.0] * len(det.boxes)
            every.extend(Candidate.from_row(e, row, s, p) for row, s, p in zip(det.boxes, sigmas, cal))
            best[e] = max((c for c in every if c.expert == e), key=lambda c: c.conf)  # Detections.best()
        return best, every

    def _gate(self, best: dict[str, Candidate], every: list[Candidate], dt: float, t: float,
              seq: int = -1, intrinsics: dict | None = None) -> Candidate | None:
        if self.cfg.gate == "prior":
            at = self.prior_pixel(seq, intrinsics or {})
            if at is None:
                self._count_once("no_prior", f"seq {seq}: no prior of the pad or no pose; no new track started")
                return self._tracked.step(every, best, dt, t, self.cx, self.cy, starter=lambda: None)
            return self._tracked.step(every, best, dt, t, self.cx, self.cy, starter=lambda: prior_pick(every, *at))
        if self.cfg.gate == "oracle":
            if seq not in self._truth:
                self._count_once("no_truth", f"seq {seq}: no truth from the sim; the oracle chose nothing")
                return None
            return oracle_gate(every, self._truth.pop(seq))
        if self._tracked is not None:
            return self._tracked.step(every, best, dt, t, self.cx, self.cy)
        if self.cfg.gate == "confidence":
            return confidence_gate(best)
        if self.cfg.gate == "uncertainty":
            return uncertainty_gate(every, self.cfg.uncertainty)
        if self.cfg.gate == "learned":
            return self._learned_pick(every)
        return paper_gate(best, self.cx, self.cy)

    def _learned_pick(self, every: list[Candidate]) -> Candidate | None:
        rows = {e: [[c.u, c.v, c.w, c.h, c.conf, c.sigma, c.conf_cal] for c in every if c.expert == e]
                for e in self.cfg.experts}
        pick = self._learned.pick({e: r for e, r in rows.items() if r}, self._prev_pick, self.cfg.width,
                                  self.cfg.height)
        self._prev_pick = pick[1][:4] if pick else None
        return Candidate.from_row(pick[0], pick[1], pick[1][5], pick[1][6]) if pick else None

    def _decide(self, p: _Pending, unanswered: bool = False) -> Target:
        """Gate and smooth one frame. ``unanswered``: an expert of the mode never answered for it (real time:
        still busy with an earlier frame); with no box chosen the Target is marked ``unseen``, not a miss."""
        dt = self._frame_dt(p.t)
        best, every = self._candidates(p)
        chosen = self._gate(best, every, dt, p.t, p.seq, _intrinsics(p))
        self.gate.accept(p.seq)
        self._last_t = p.t
        if self.cfg.schedule == "gated" and self.cfg.schedule_ambiguous_both:
            self._note_ambiguity(p.seq, every)
        target = Target(seq=p.seq, t=p.t, trial=self.trial, mode=self.cfg.mode,
                        distances_px={e: l1_distance(c, self.cx, self.cy) for e, c in best.items()},
                        width=self.cfg.width, height=self.cfg.height, **_intrinsics(p))
        self.counts["frames"] += 1
        if chosen is None and unanswered:
            self.counts["unseen"] += 1
            target.unseen = True
            return target
        if chosen is None:
            self._miss()
            return target
        self._misses = 0
        if self._last_expert not in ("none", chosen.expert):
            self.counts["switches"] += 1
        self._last_expert = chosen.expert
        self.counts["valid"] += 1
        self.counts[f"chose_{chosen.expert}"] += 1
        target.expert = chosen.expert
        target.raw_box = chosen.box
        target.box = self._smoother.update(chosen.box, dt)
        target.conf = chosen.conf
        target.sigma_px = chosen.sigma
        target.valid = True
        return target

    def schedule_after(self, target: Target) -> Schedule | None:
        """With ``schedule = gated`` in dual mode, which experts should run on the frame after ``target``'s: the
        expert in use alone while the pad's box is deep inside its regime (module docstring), else both."""
        cfg = self.cfg
        if cfg.schedule != "gated" or cfg.mode != "dual":
            return None
        run = list(EXPERTS)
        ambiguous = self._ambiguous.pop(target.seq, False)
        self.counts["scheduled_ambiguous"] += ambiguous
        if target.valid and len(target.box) == 4 and not ambiguous:
            side = _side(target.box)
            # One expert alone hands the paper's gate that expert's best box unchallenged (no other expert's box
            # to weigh by D_k), so the band of both is kept wide; a rule by size alone with the far expert alone
            # to 55 px was flown and not kept, at 40 px it is schedule_rule = size: docs/results/schedule/README.md.
            by_size = cfg.schedule_rule == "size"
            if (by_size or target.expert == "far") and side < cfg.schedule_far_below_px:
                run = ["far"]
            elif (by_size or target.expert == "near") and side > cfg.schedule_near_above_px:
                run = ["near"]
        self.counts[f"scheduled_{'both' if len(run) > 1 else run[0]}"] += 1
        window = self._window_after(target)
        self.counts["scheduled_window"] += bool(window)
        return Schedule(seq=target.seq + 1, t=target.t, trial=target.trial, run=run,
                        probe_every=cfg.schedule_probe_every, window=window)

    def _window_after(self, target: Target) -> list[float]:
        """The next frame's window centre, frame px: the chosen raw box's (the pad where it was last seen, not
        the smoothed box, which lags it), or none (the whole frame) on each frame of the full-frame cadence and
        after a frame looked at without a box, unless that box was over ``schedule_near_above_px``. Kept over
        such a frame and over an unseen one (in real time an expert still busy: no news): the whole frame is the
        far expert's slow one (a slow answer makes the next frame unseen again), and a pad last seen that large
        is below the far expert's range (the last metres, where the pad fills the frame)."""
        cfg = self.cfg
        if not cfg.schedule_window:
            return []
        if target.valid and len(target.raw_box) == 4:
            self._window_box = target.raw_box
        elif not target.unseen and self._window_box and _side(self._window_box) <= cfg.schedule_near_above_px:
            self._window_box = []
        if not self._window_box or (target.seq + 1) % cfg.schedule_window_full_every == 0:
            return []
        return [round(self._window_box[0], 2), round(self._window_box[1], 2)]

    def _note_ambiguity(self, seq: int, every: list) -> None:
        """Whether an expert reported more than one box on ``seq`` (read once by :meth:`schedule_after`)."""
        self._ambiguous[seq] = len(every) > len({c.expert for c in every})  # more boxes than experts with one
        while len(self._ambiguous) > TRUTH_KEPT:  # frames decided but never scheduled after (a test's direct calls)
            del self._ambiguous[next(iter(self._ambiguous))]

    def _miss(self) -> None:
        """A frame without a chosen box; a long run of them clears the smoother."""
        self._misses += 1
        if self._misses == self.cfg.reset_after_misses:
            self._smoother.reset()

    def summary(self) -> str:
        """One line of counts for the log."""
        c = self.counts
        extra = ""
        if self._tracked is not None:
            extra = f" track_rejected={self._tracked.rejected} track_drops={self._tracked.drops}"
        if self.cfg.schedule == "gated":
            extra += "".join(f" {k}={c[k]}" for k in ("scheduled_far", "scheduled_near", "scheduled_both",
                                                      "scheduled_ambiguous", "scheduled_window", "skipped_far",
                                                      "skipped_near"))
        return (f"frames={c['frames']} valid={c['valid']} far={c['chose_far']} near={c['chose_near']} "
                f"switches={c['switches']} deadline={c['deadline']} overtaken={c['overtaken']} unseen={c['unseen']} "
                f"stale={c['stale']} duplicate={c['duplicate']} old_trial={c['old_trial']} "
                f"unknown_expert={c['unknown_expert']} "
                f"resets={c['resets']}{extra}")
