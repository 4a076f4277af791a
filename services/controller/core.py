"""Controller core: image-based visual servo with a landing state machine.

No Zenoh inside. One call per Target::

    cmd, events = Controller(cfg).update(target, state, t)

**Errors** (the paper's, on the SMOOTHED box ``(u, v, w, h)``, px)::

    e_x = c_x - u        e_y = c_y - v        e_z = A_ref - A,  A = w h

**Image axes -> vehicle axes.** The camera looks straight down, fixed to the
body, image UP (v decreasing) = vehicle FORWARD, image RIGHT (u increasing)
= vehicle RIGHT. Commands are in the level-heading frame FLU (vx forward,
vy LEFT, vz UP). Hence

| image error              | meaning            | command              |
|--------------------------|--------------------|----------------------|
| ``e_x > 0`` (u < c_x)    | pad LEFT of centre | ``vy > 0`` (go left) |
| ``e_x < 0`` (u > c_x)    | pad RIGHT          | ``vy < 0``           |
| ``e_y > 0`` (v < c_y)    | pad AHEAD (up)     | ``vx > 0`` (forward) |
| ``e_y < 0`` (v > c_y)    | pad BEHIND         | ``vx < 0``           |

i.e. ``vy = K e_x / s``, ``vx = K e_y / s``. (The paper's prose says a
positive ``e_x`` means the pad is to the right; with ``e_x = c_x - u`` it is
to the left; the table follows the geometry.)

**Lateral gain scheduling.** A pixel error means more metres at altitude:
with focal length f and pad side S, ``e_px = f * offset_m / height`` and
``s = sqrt(w h) = f * S / height``, so ``e_px / s = offset_m / S`` does not
depend on height. The PI acts on this normalised error (in pad widths), so
one gain gives the same metres-to-m/s response at 100 m and at 10 m. The
camera is body-fixed: a tilt of theta moves the image by ``f tan(theta)`` px,
which is ``tan(theta) * height / S`` pad widths, a positive feedback through
the tilt the command itself causes (accelerating forward pitches the nose
down, the camera looks back, the pad seems further ahead). It grows with
height, so the normalised gain is capped at ``kpx_max_mps_per_px`` m/s per
pixel (``K_eff = min(kp / s, kpx_max)`` m/s/px): high up the loop is a pure
pixel servo slow enough for the tilt loop, low down the normalised one.
(Closed loop with the JSBSim F450 and its autopilot, a cap of 0.025 m/s/px
already limit-cycles at 70-110 m with 22 deg of tilt; 0.015 lands.)

**Descent.** ``sqrt(A_ref / A) = height / height_ref`` (the box side scales
as 1/height), a monotone function of ``e_z`` that is 1 at ``A = A_ref``. The
descent rate is ``descent_min + descent_gain * (sqrt(A_ref/A) - 1)``, clipped
to ``max_descent``: fast high up, slow near ``A_ref``, and scaled down to 0
as the lateral error grows from ``align_tol`` to ``realign_tol``. It also
slows while the chosen box is uncertain: with ``r = sigma_px / sqrt(w h)``
(the Target's centre standard deviation from the expert's DFL head, relative
to the box side) the rate is scaled by 1 below ``sigma_slow_rel``, fading
linearly to 0 (hold height) at ``sigma_stop_rel``; a Target without sigma
(0) is not slowed. On validation frames boxes on the pad had r at most 0.07
(near) and 0.11 (far), and r ranks the real centre error (Spearman 0.61 /
0.40): only unsure boxes slow the descent.

**States** (PX4 precland style: one ``_run_<state>`` per :class:`Phase`, one
``_switch_to`` checked against :data:`TRANSITIONS`):

| state     | command                                   | leaves to                                  |
|-----------|-------------------------------------------|--------------------------------------------|
| acquire   | hover                                     | align after ``acquire_frames`` valid;      |
|           |                                           | lost after ``acquire_timeout_s`` without   |
| align     | lateral PI, no vertical                   | descend when aligned ``align_frames``;     |
|           |                                           | lost after ``t_lost_s`` without target     |
| descend   | lateral PI + descent while aligned        | final when ``A >= A_ref``; align when the  |
|           |                                           | error exceeds ``realign_tol``; lost        |
| final     | lateral PI + ``final_descent_mps``; once  | lost only if the target vanished while     |
|           | blind, steer onto the pad fix (padfix.py) | still small (``final_blind_frac``)         |
| lost      | hover ``lost_hover_s``, then climb slowly | align after ``reacquire_frames`` valid;    |
|           |                                           | abort after ``lost_timeout_s``             |
| abort     | hover (terminal until reset)              | --                                         |

Entering lost emits Event ``lost``; a lost entry beyond ``max_retries``, or a
lost episode that times out, goes to abort and emits Event ``abort``.

**Safety**: descent is capped at ``agl_descent_gain * agl`` (not below
``final_descent_mps``) and stopped while the tilt exceeds ``max_tilt_descend_deg``.

**Unseen frames** (real time): a Target marked ``unseen`` (fusion: no box,
an expert never looked at the frame) says nothing of the pad; up to
``unseen_hold_frames`` in a row repeat the last command (the safety limits
applied anew), later ones count as frames without a target. In lock-step
every expert answers every frame, so none is unseen.

VehicleState is used for those limits and for the pad fix (the vehicle's own
pose turns trusted boxes into the pad's place on the ground); the pad's true
position is never read.
"""
from __future__ import annotations

import logging
import math
from enum import StrEnum
from dataclasses import dataclass

from common.geometry import tilt_rad
from common.messages import Event, Target, VehicleState, VelocityCommand, box_within_reach
from common.params import check, param
from common.trial_gate import TrialGate
from services.controller.padfix import PadFix

log = logging.getLogger("controller")

class Phase(StrEnum):
    """The controller's states; the value is the ``phase`` of every command."""

    ACQUIRE = "acquire"
    ALIGN = "align"
    DESCEND = "descend"
    FINAL = "final"
    LOST = "lost"
    ABORT = "abort"


ACQUIRE, ALIGN, DESCEND, FINAL, LOST, ABORT = Phase
STATES = tuple(Phase)
# Every transition the controller may make; any other is a bug (RuntimeError). A state that may go to
# LOST may also go to ABORT: a LOST entry beyond max_retries is an ABORT.
TRANSITIONS: dict[Phase, frozenset[Phase]] = {
    ACQUIRE: frozenset({ALIGN, LOST, ABORT}),
    ALIGN: frozenset({DESCEND, LOST, ABORT}),
    DESCEND: frozenset({ALIGN, FINAL, LOST, ABORT}),
    FINAL: frozenset({LOST, ABORT}),
    LOST: frozenset({ALIGN, ABORT}),
    ABORT: frozenset(),
}


@dataclass(frozen=True)
class ControllerConfig:
    """Gains, thresholds and limits. Unit and sane range in each comment.

    "pad widths" is the normalised lateral error ``e_px / sqrt(w h)``
    (= offset in metres / pad side in metres).
    """

    # reference area: FINAL starts at A >= a_ref_px2
    a_ref_px2: float = param(40000.0, "reference box area A_ref at which FINAL starts (a 200x200 px box, 45 % of the "
                                      "448 px frame width; typically 5000..150000)", "px^2", above=0.0,
                             option="--a-ref-px2")
    # lateral PI on the normalised error
    kp_lat_mps: float = param(2.0, "lateral P gain per pad width of error (typically 0.3..3; at 2.5 the Kalman "
                                   "smoother's lag already rings the body-fixed camera's tilt loop)", "m/s", lo=0.0,
                              option="--kp-lat")
    ki_lat_mps_s: float = param(0.0, "lateral I gain per pad width per second (typically 0..0.5; 0: the autopilot "
                                     "already holds ground velocity in wind)", "m/s^2", lo=0.0, option="--ki-lat")
    int_lat_max_mps: float = param(0.8, "clamp on each axis's integral term (typically 0..2)", "m/s", lo=0.0)
    kpx_max_mps_per_px: float = param(0.015, "cap on the effective lateral gain: keeps the body-fixed camera's tilt "
                                             "loop stable high up (typically 0.005..0.02)", "(m/s)/px", above=0.0,
                                      option="--kpx-max")
    max_lateral_mps: float = param(3.0, "clip on the horizontal speed command, norm (typically 0.5..5)", "m/s",
                                   above=0.0)
    # vertical
    descent_min_mps: float = param(0.8, "descent rate at A = A_ref while aligned (typically 0.2..1.5)", "m/s", lo=0.0)
    descent_gain_mps: float = param(0.7, "extra descent per unit of sqrt(A_ref/A) - 1 (= height/height_ref - 1) "
                                         "(typically 0.1..2)", "m/s", lo=0.0)
    max_descent_mps: float = param(4.0, "clip on the descent rate (typically 1..6)", "m/s", above=0.0)
    sigma_slow_rel: float = param(0.12, "DESCEND slows once the box centre's sigma exceeds this fraction of the box "
                                        "side (boxes on the pad: at most 0.11 on validation frames)", lo=0.0)
    sigma_stop_rel: float = param(0.25, "... and holds height from this fraction on", above=0.0)
    final_descent_mps: float = param(0.9, "constant descent in FINAL (typically 0.3..1.5; touchdown above 3 m/s is "
                                          "a crash); <= max_descent_mps", "m/s", above=0.0)
    # alignment
    align_tol: float = param(0.25, "aligned when the normalised error is below this (typically 0.05..1)",
                             "pad widths", above=0.0)
    align_frames: int = param(5, "consecutive aligned frames ALIGN needs before DESCEND", "frames", lo=1)
    realign_tol: float = param(0.6, "DESCEND -> ALIGN above this error (descent fades out before it); > align_tol",
                               "pad widths", above=0.0)
    # Errors are measured in units of max(box side, this * frame width): a small, far pad may be a few pad widths
    # off and still descend (a cone: the same metres grow in pixels as it sinks, so the descent waits for the
    # lateral loop).
    align_floor_frac: float = param(0.25, "errors are measured in units of max(box side, this * frame width)",
                                    "frame widths", lo=0.0, hi=1.0)
    final_stop_tol: float = param(1.0, "FINAL holds height while the error is above this", "pad widths", above=0.0)
    # target loss
    acquire_frames: int = param(3, "consecutive valid targets that end ACQUIRE or LOST", "frames", lo=1)
    acquire_timeout_s: float = param(10.0, "ACQUIRE without any valid target this long -> LOST", "s", above=0.0)
    t_lost_s: float = param(3.0, "no valid target this long -> LOST (typically 0.5..10)", "s", above=0.0,
                            option="--t-lost-s")
    # In real time an expert slower than the camera leaves frames unanswered; fusion marks such a frame unseen
    # (no box chosen, an expert never looked): no news of the pad, so fly on as before rather than hold height.
    unseen_hold_frames: int = param(2, "Targets marked unseen in a row that repeat the last command; later ones, "
                                       "and every one with 0, count as frames without a target", "frames", lo=0)
    gap_hold_tau_s: float = param(0.5, "during a short gap the last lateral command decays with this time constant",
                                  "s", above=0.0)
    final_hold_tau_s: float = param(1.5, "in FINAL without target or pad fix the last lateral command decays with "
                                         "this", "s", above=0.0)
    final_hold_gain_per_s: float = param(1.0, "blind in FINAL, the lateral command is this x the offset from the pad "
                                              "fix (where trusted boxes put the pad on the ground; 0: the last "
                                              "command decays instead, as in the runs published before it)", "1/s",
                                         lo=0.0)
    pad_fix_tau_s: float = param(0.3, "time constant of the pad fix's average over trusted boxes", "s", lo=0.0)
    final_blind_frac: float = param(0.7, "FINAL keeps descending blind if the last box side was >= this fraction of "
                                         "the frame width", "frame widths", lo=0.0, hi=1.0)
    final_trust_frac: float = param(0.55, "in FINAL, boxes this large (side / frame width) are no longer trusted: "
                                          "descend blind", "frame widths", lo=0.0, hi=1.0)
    lost_hover_s: float = param(2.0, "LOST hovers this long before climbing", "s", lo=0.0)
    lost_climb_mps: float = param(0.5, "LOST climb rate (typically 0..2)", "m/s", lo=0.0)
    lost_timeout_s: float = param(20.0, "a LOST episode longer than this -> ABORT; > lost_hover_s", "s", above=0.0)
    max_retries: int = param(3, "LOST entries allowed per trial; the next one -> ABORT", "entries", lo=0)
    # safety limits from VehicleState
    agl_descent_gain: float = param(0.3, "descent capped at this * agl (never below final_descent_mps) (typically "
                                         "0.1..1)", "1/s", above=0.0)
    max_tilt_descend_deg: float = param(20.0, "no descent while tilted more than this (typically 5..40)", "deg",
                                        above=0.0, hi=90.0)
    max_dt_s: float = param(0.5, "longer steps are clamped to this for the integrator and decays", "s", above=0.0)

    def __post_init__(self) -> None:
        checks = [
            (self.a_ref_px2 > 0, "a_ref_px2 must be > 0"),
            (self.kp_lat_mps >= 0 and self.ki_lat_mps_s >= 0, "kp_lat_mps and ki_lat_mps_s must be >= 0"),
            (self.kpx_max_mps_per_px > 0, "kpx_max_mps_per_px must be > 0"),
            (self.max_lateral_mps > 0 and self.max_descent_mps > 0, "max_lateral_mps and max_descent_mps must be > 0"),
            (0 < self.final_descent_mps <= self.max_descent_mps, "final_descent_mps must be in (0, max_descent_mps]"),
            (self.sigma_slow_rel < self.sigma_stop_rel, "sigma_slow_rel must be below sigma_stop_rel"),
            (0 < self.align_tol < self.realign_tol, "need 0 < align_tol < realign_tol"),
            (self.align_frames >= 1 and self.acquire_frames >= 1, "frame counts must be >= 1"),
            (self.t_lost_s > 0 and self.acquire_timeout_s > 0, "t_lost_s and acquire_timeout_s must be > 0"),
            (self.lost_timeout_s > self.lost_hover_s >= 0, "need lost_timeout_s > lost_hover_s >= 0"),
            (self.max_retries >= 0, "max_retries must be >= 0"),
        ]
        check(self)
        for ok, why in checks:
            if not ok:
                raise ValueError(f"ControllerConfig: {why}")


@dataclass
class Measurement:
    """One valid smoothed box turned into the controller's quantities."""

    ex_px: float      # c_x - u, px (positive: pad left of centre)
    ey_px: float      # c_y - v, px (positive: pad ahead)
    size_px: float    # sqrt(w h), px
    area_px2: float   # A = w h, px^2
    width_px: int     # frame width, px
    rel_sigma: float = 0.0  # the chosen box centre's standard deviation / size_px (0 = unknown)

    @property
    def norm_err(self) -> float:
        """Lateral error magnitude in pad widths (offset_m / pad side_m)."""
        return math.hypot(self.ex_px, self.ey_px) / self.size_px

    def align_err(self, floor_frac: float) -> float:
        """Lateral error in units of max(box side, floor_frac * frame width): the
        descent criterion, pad widths close in, a fraction of the frame far out."""
        return math.hypot(self.ex_px, self.ey_px) / max(self.size_px, floor_frac * self.width_px)


def measure(target: Target | None) -> Measurement | None:
    """The errors of a valid target with a usable box, else None.

    A geometrically impossible box is not usable: a frame or box of no size,
    or a side or centre offset beyond ``common.messages.MAX_BOX_FRAMES`` frame sizes (finite
    but huge numbers would overflow the loop into NaN commands).
    """
    if target is None or not target.valid or len(target.box) != 4:
        return None
    fw, fh = target.width, target.height
    if not (fw > 0 and fh > 0):
        return None
    u, v, w, h = target.box
    if not (w > 0 and h > 0 and box_within_reach(u, v, w, h, fw, fh)):
        return None
    side = math.sqrt(w * h)  # 0 when w * h underflows: refused below, never divided by
    sigma = target.sigma_px if math.isfinite(target.sigma_px) and target.sigma_px > 0 and side > 0 else 0.0
    m = Measurement(fw / 2.0 - u, fh / 2.0 - v, side, w * h, fw, sigma / side if sigma else 0.0)
    return m if m.area_px2 > 0 and math.isfinite(m.norm_err) else None


def clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


def tilt_deg(state: VehicleState) -> float:
    """Angle between the body z axis and the vertical, deg."""
    return math.degrees(tilt_rad(state.roll, state.pitch))


class Controller:
    """The landing controller: ``update(target, state, t) -> (command, events)``.

    ``t`` is the simulation time of the target (s); ``state`` is the latest
    VehicleState or None (then no safety limits apply). ``phase`` of every
    command is the state name. ``reset()`` starts a new trial in ACQUIRE.

    ``admit(target)`` says whether a Target is to be answered at all: one of
    an ended trial, a duplicate or an out-of-order one (seq not newer than the
    last answered in its trial) is not, and ``counts`` counts it by kind
    (``ended_trial``, ``duplicate``, ``out_of_order``); the first of each kind
    is logged at WARNING, later ones at DEBUG.
    """

    def __init__(self, cfg: ControllerConfig = ControllerConfig()):
        self.cfg = cfg
        self._runs = {ACQUIRE: self._run_acquire, ALIGN: self._run_align, DESCEND: self._run_descend,
                      FINAL: self._run_final, LOST: self._run_lost, ABORT: self._run_abort}
        # The trial, the trials left behind, the last seq answered; Targets not answered, by kind (whole run).
        self.gate = TrialGate(log)
        self.counts = self.gate.counts
        self.fix = PadFix(cfg.pad_fix_tau_s)
        self.reset()

    @property
    def trial(self) -> str:
        return self.gate.trial

    def reset(self, trial: str = "") -> None:
        """Start ``trial`` in ACQUIRE with no memory of the previous one."""
        self.gate.start(trial)
        self._clear_trial()

    def _clear_trial(self) -> None:
        self.state = ACQUIRE
        self.state_entry_t: float | None = None  # set by the first update
        self.retries = 0
        self.transitions: list[tuple[float, str, str]] = []  # (t, from, to)
        self._t_prev: float | None = None
        self._events: list[Event] = []
        self._last_cmd: VelocityCommand | None = None  # repeated for an unseen Target (unseen_hold_frames)
        self._unseen_run = 0                           # unseen Targets in a row
        self._clear_loop()

    def is_ended_trial(self, trial: str) -> bool:
        """True for a trial this controller has left behind (its late Targets must not restart it)."""
        return self.gate.is_ended(trial)

    def admit(self, target: Target) -> bool:
        """Whether to answer ``target``: not if its trial has ended, nor if its seq
        is not newer than the last answered in its trial (a duplicate or
        out-of-order Target would command an old frame a second time; in lock-step
        the sim would see a duplicate command). A Target of a new trial is admitted:
        its trial starts with no seq answered."""
        if self.gate.is_ended(target.trial):
            self.gate.ignore("ended_trial", f"Target seq {target.seq} of the ended trial {target.trial!r} ignored")
            return False
        kind = self.gate.seq_fault(target.trial, target.seq)
        if kind is not None:
            self.gate.ignore(kind, f"Target seq {target.seq} of trial {target.trial!r} ignored: not newer than the "
                                   f"last answered seq {self.gate.last_seq}")
            return False
        return True

    def on_event(self, ev: Event) -> None:
        """A sim Event: ``reset`` starts its trial (once: not again if its Targets came first)."""
        if ev.kind != "reset":
            return
        if self.gate.on_reset_event(ev.trial):
            log.info("reset event: trial %r", ev.trial)
            self._clear_trial()

    def _clear_loop(self) -> None:
        """Forget the lateral loop's memory (integrators, held command, counters)."""
        self._ix = self._iy = 0.0     # integral terms, m/s (vy from e_x, vx from e_y)
        self._held = (0.0, 0.0)       # last lateral command (vx, vy), m/s
        self._last_valid_t: float | None = None
        self._last_size_frac = 0.0    # last box side / frame width
        self._valid_run = 0           # consecutive valid targets
        self._aligned_run = 0         # consecutive aligned targets
        self._blind = False           # FINAL: the pad filled the frame, lateral boxes ignored
        self.fix.clear()              # where trusted boxes put the pad on the ground

    # -- the step -----------------------------------------------------------

    def update(self, target: Target | None, state: VehicleState | None, t: float) -> tuple[VelocityCommand, list[Event]]:
        """One control step for one Target; returns the command and the events it raised.

        A Target of another trial than the current one first resets the controller.
        ``update`` answers whatever it is given: ask :meth:`admit` first.
        """
        if target is not None and self.gate.follow(target.trial):
            log.info("target of a new trial %r: reset", target.trial)
            self._clear_trial()
        if target is not None:
            self.gate.accept(target.seq)
        if self.state_entry_t is None:
            self.state_entry_t = t
            self._last_valid_t = t
        if self._flies_on(target):
            return self._repeat(target, state), []
        dt = 0.0 if self._t_prev is None else clip(t - self._t_prev, 0.0, self.cfg.max_dt_s)
        self._t_prev = t
        self._events = []
        self._state_now, self._t, self._dt = state, t, dt
        m = measure(target)
        self._note(m)
        if self._trusted(m):
            self.fix.observe(target, state, dt)
        vx, vy, vz = self._runs[self.state](m)
        vz = self._limit_descent(vz, state)
        cmd = VelocityCommand(vx=vx, vy=vy, vz=vz, yaw_rate=0.0, phase=self.state.value)
        cmd.t = t
        if target is not None:
            cmd.seq, cmd.trial, cmd.t = target.seq, target.trial, target.t
        for ev in self._events:
            ev.seq, ev.trial = cmd.seq, cmd.trial
        self._last_cmd = cmd
        return cmd, self._events

    def _flies_on(self, target: Target | None) -> bool:
        """An unseen Target within ``unseen_hold_frames`` of the last seen one, with a command to repeat."""
        if target is None or not target.unseen or self._last_cmd is None:
            self._unseen_run = 0
            return False
        self._unseen_run += 1
        if self._unseen_run > self.cfg.unseen_hold_frames:
            return False
        self.counts["unseen_flown_on"] += 1
        return True

    def _repeat(self, target: Target, state: VehicleState | None) -> VelocityCommand:
        """The last command again for an unseen frame, the safety limits applied to the new state. The loop's
        clocks do not advance: the next seen frame's step spans the gap."""
        last = self._last_cmd
        vz = self._limit_descent(last.vz, state)
        cmd = VelocityCommand(vx=last.vx, vy=last.vy, vz=vz, yaw_rate=last.yaw_rate, phase=last.phase)
        cmd.seq, cmd.trial, cmd.t = target.seq, target.trial, target.t
        return cmd

    def _note(self, m: Measurement | None) -> None:
        """Bookkeeping common to all states: valid-target runs and the loss clock."""
        if m is None:
            self._valid_run = 0
            return
        self._valid_run += 1
        self._last_valid_t = self._t
        self._last_size_frac = m.size_px / m.width_px

    def _lost_for(self) -> float:
        """Seconds since the last valid target (since entering the trial if none yet)."""
        return self._t - self._last_valid_t

    def _in_state_for(self) -> float:
        return self._t - self.state_entry_t

    # -- transitions -----------------------------------------------------------

    def _switch_to(self, new: Phase, why: str) -> None:
        old = self.state
        if new == LOST:
            self.retries += 1
            if self.retries > self.cfg.max_retries:
                new, why = ABORT, f"{why}; lost {self.retries} times, max_retries={self.cfg.max_retries}"
        if new not in TRANSITIONS[old]:
            raise RuntimeError(f"controller: no transition {old} -> {new} ({why})")
        log.info("%s -> %s at t=%.2f s after %.2f s (%s)", old, new, self._t, self._in_state_for(), why)
        self.transitions.append((self._t, old, new))
        self.state, self.state_entry_t = new, self._t
        self._aligned_run = 0
        if new in (LOST, ABORT, ACQUIRE):
            self._ix = self._iy = 0.0
            self._held = (0.0, 0.0)
        if new in (LOST, ABORT):
            self._events.append(self._event(new, why))

    def _event(self, kind: str, reason: str) -> Event:
        ev = Event(kind=kind, reason=reason, source="controller", t=self._t)
        s = self._state_now
        if s is not None:
            ev.x, ev.y, ev.z, ev.vz = s.x, s.y, s.z, s.vz
        return ev

    # -- states -----------------------------------------------------------------

    def _run_acquire(self, m: Measurement | None) -> tuple[float, float, float]:
        if self._valid_run >= self.cfg.acquire_frames:
            self._switch_to(ALIGN, f"target valid for {self._valid_run} frames")
        elif m is None and self._lost_for() > self.cfg.acquire_timeout_s:
            self._switch_to(LOST, f"no target for {self._lost_for():.1f} s")
        return 0.0, 0.0, 0.0

    def _run_align(self, m: Measurement | None) -> tuple[float, float, float]:
        if m is None:
            return self._gap()
        vx, vy = self._lateral(m)
        self._aligned_run = self._aligned_run + 1 if m.align_err(self.cfg.align_floor_frac) < self.cfg.align_tol else 0
        if self._aligned_run >= self.cfg.align_frames:
            self._switch_to(DESCEND, f"error < {self.cfg.align_tol} pad widths for {self.cfg.align_frames} frames")
        return vx, vy, 0.0

    def _run_descend(self, m: Measurement | None) -> tuple[float, float, float]:
        c = self.cfg
        if m is None:
            return self._gap()
        vx, vy = self._lateral(m)
        err = m.align_err(c.align_floor_frac)
        if err > c.realign_tol:
            self._switch_to(ALIGN, f"error {err:.2f} > {c.realign_tol} pad widths")
            return vx, vy, 0.0
        if m.area_px2 >= c.a_ref_px2:
            self._switch_to(FINAL, f"A = {m.area_px2:.0f} px^2 >= A_ref = {c.a_ref_px2:.0f}")
            return vx, vy, -c.final_descent_mps
        return vx, vy, -self.descent_rate(m.area_px2) * self._align_factor(err) * self._certainty(m)

    def _run_final(self, m: Measurement | None) -> tuple[float, float, float]:
        c = self.cfg
        s = self._state_now
        if s is not None and s.on_ground:
            return 0.0, 0.0, -c.final_descent_mps
        if m is not None and not self._trusted(m):
            # The pad is about to overflow the frame: its box no longer says where
            # the pad's centre is (clipped, or a close-up the detector guesses at).
            # From here on descend blind, steering onto the pad fix (_hold_fix).
            if not self._blind:
                log.info("final: box %.0f px >= %.0f%% of the frame; descending blind", m.size_px,
                         100 * c.final_trust_frac)
            self._blind = True
            m = None
        if m is not None:
            vx, vy = self._lateral(m)
            return vx, vy, (0.0 if m.norm_err > c.final_stop_tol else -c.final_descent_mps)
        if self._blind:
            vx, vy = self._hold_fix()
            return vx, vy, -c.final_descent_mps
        if self._last_size_frac < c.final_blind_frac and self._lost_for() > c.t_lost_s:
            self._switch_to(LOST, f"no target for {self._lost_for():.1f} s in final while the pad was small")
            return 0.0, 0.0, 0.0
        vx, vy = self._hold_fix()
        return vx, vy, -c.final_descent_mps

    def _run_lost(self, m: Measurement | None) -> tuple[float, float, float]:
        c = self.cfg
        if self._valid_run >= c.acquire_frames:
            self._switch_to(ALIGN, f"target reacquired ({self._valid_run} valid frames)")
            return 0.0, 0.0, 0.0
        if self._in_state_for() > c.lost_timeout_s:
            self._switch_to(ABORT, f"not reacquired within {c.lost_timeout_s:.0f} s")
            return 0.0, 0.0, 0.0
        climb = c.lost_climb_mps if self._in_state_for() >= c.lost_hover_s else 0.0
        return 0.0, 0.0, climb

    def _run_abort(self, m: Measurement | None) -> tuple[float, float, float]:
        return 0.0, 0.0, 0.0

    # -- pieces --------------------------------------------------------------------

    def _gap(self) -> tuple[float, float, float]:
        """No target in ALIGN/DESCEND: no descent, lateral decays; LOST after t_lost."""
        if self._lost_for() > self.cfg.t_lost_s:
            self._switch_to(LOST, f"no target for {self._lost_for():.1f} s")
            return 0.0, 0.0, 0.0
        vx, vy = self._decay_held(self.cfg.gap_hold_tau_s)
        return vx, vy, 0.0

    def _trusted(self, m: Measurement | None) -> bool:
        """A box that still locates the pad: not blind yet, and smaller than final_trust_frac of the frame."""
        return m is not None and not self._blind and m.size_px < self.cfg.final_trust_frac * m.width_px

    def _hold_fix(self) -> tuple[float, float]:
        """FINAL without a usable box: steer onto the pad fix, or (no fix, gain 0) let the last command decay."""
        c = self.cfg
        v = self.fix.velocity(self._state_now, c.final_hold_gain_per_s, c.max_lateral_mps) \
            if c.final_hold_gain_per_s > 0 else None
        if v is None:
            return self._decay_held(c.final_hold_tau_s)
        self._held = v
        return v

    def _decay_held(self, tau_s: float) -> tuple[float, float]:
        k = math.exp(-self._dt / tau_s) if tau_s > 0 else 0.0
        self._held = (self._held[0] * k, self._held[1] * k)
        return self._held

    def lateral_gain(self, size_px: float) -> float:
        """Effective gain, (m/s) per px of error: kp / s, capped (see module docstring)."""
        return min(self.cfg.kp_lat_mps / size_px, self.cfg.kpx_max_mps_per_px)

    def _lateral(self, m: Measurement) -> tuple[float, float]:
        """PI on the normalised error -> (vx, vy), m/s, clipped in norm; remembered as held."""
        c = self.cfg
        k = self.lateral_gain(m.size_px)
        # The integral acts on the error in pad widths, scaled by the same cap as the P term.
        ki = c.ki_lat_mps_s * (k * m.size_px / c.kp_lat_mps if c.kp_lat_mps > 0 else 1.0)
        nx, ny = m.ex_px / m.size_px, m.ey_px / m.size_px
        # Integrate only near the pad: the I term is for wind, and far-out errors
        # (the approach itself) would wind it up against the final correction.
        near = m.norm_err < c.realign_tol
        ix = clip(self._ix + ki * nx * self._dt * near, -c.int_lat_max_mps, c.int_lat_max_mps)
        iy = clip(self._iy + ki * ny * self._dt * near, -c.int_lat_max_mps, c.int_lat_max_mps)
        vy = k * m.ex_px + ix   # pad left (e_x > 0) -> go left (vy > 0)
        vx = k * m.ey_px + iy   # pad ahead (e_y > 0) -> go forward (vx > 0)
        norm = math.hypot(vx, vy)
        if norm > c.max_lateral_mps:
            vx, vy = vx * c.max_lateral_mps / norm, vy * c.max_lateral_mps / norm
        else:
            self._ix, self._iy = ix, iy  # integrate only when not saturated (anti-windup)
        self._held = (vx, vy)
        return vx, vy

    def descent_rate(self, area_px2: float) -> float:
        """Descent rate (positive, m/s) for box area A: fast high up, slow near A_ref."""
        c = self.cfg
        ratio = math.sqrt(c.a_ref_px2 / area_px2)  # = height / height_ref
        return clip(c.descent_min_mps + c.descent_gain_mps * (ratio - 1.0), c.descent_min_mps, c.max_descent_mps)

    def _certainty(self, m: Measurement) -> float:
        """1 while the box's relative uncertainty is below sigma_slow_rel, fading to 0 at sigma_stop_rel."""
        c = self.cfg
        if m.rel_sigma <= 0.0:
            return 1.0
        return clip((c.sigma_stop_rel - m.rel_sigma) / (c.sigma_stop_rel - c.sigma_slow_rel), 0.0, 1.0)

    def _align_factor(self, err: float) -> float:
        """1 below align_tol, fading linearly to 0 at realign_tol."""
        c = self.cfg
        return clip((c.realign_tol - err) / (c.realign_tol - c.align_tol), 0.0, 1.0)

    def _limit_descent(self, vz: float, state: VehicleState | None) -> float:
        """Safety: cap descent near the surface, stop it while tilted (climbs pass)."""
        c = self.cfg
        if vz >= 0.0 or state is None:
            return vz
        if tilt_deg(state) > c.max_tilt_descend_deg:
            return 0.0
        if math.isfinite(state.agl) and state.agl > 0.0:
            return max(vz, -max(c.final_descent_mps, c.agl_descent_gain * state.agl))
        return max(vz, -c.max_descent_mps)
