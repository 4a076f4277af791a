"""Expert gates: which box, of which expert, is the helipad on this frame.

Pure functions and one small Kalman track; no Zenoh, no clock.

Boxes are ``(u, v, w, h)`` in camera-frame pixels, ``(u, v)`` the centre,
``(c_x, c_y)`` the image centre (224, 224 for the paper's 448x448 frame).

| gate         | rule                                                              |
|--------------|-------------------------------------------------------------------|
| ``paper``    | each expert's best (highest-confidence) box is its candidate;     |
|              | ``D_k = |u_k - c_x| + |v_k - c_y|``, ``k* = argmin_k D_k``        |
| ``confidence`` | the candidate with the highest confidence (beyond the paper)    |
| ``uncertainty`` | each expert's box of highest *calibrated* confidence; when    |
|              | both experts' boxes agree within a chi-square bound on their      |
|              | centre sigmas they are fused by inverse variance, else the one    |
|              | more likely to be the pad wins (a confidently wrong expert at the |
|              | edge of its scale loses to a calibrated one)                      |
| ``learned``  | a logistic regression over each box's confidences, sigma, size,   |
|              | D_k, the other expert's agreement and the previous pick, trained  |
|              | on recorded flights (:mod:`services.fusion.learned`)              |
| ``tracked``  | a constant-velocity Kalman track of the pad in the image; every   |
|              | box of every expert in use is a candidate, accepted only inside a |
|              | chi-square gate on the innovation (beyond the paper)              |
| ``prior``    | ``tracked``, but a track starts only on the box nearest where the |
|              | mission's prior of the pad (surveyed position, sigma) projects    |
|              | into the image, within ``k`` sigma: a twin pad or decoy elsewhere |
|              | is never locked on; once locked the track follows the pad         |
| ``oracle``   | of every box of every expert, the one nearest the true pad centre |
|              | (the sim's Truth): the upper bound of any gate.                   |
|              | Harness only: nothing deployed has the truth                      |
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from common.params import check, param

GATES = ("paper", "confidence", "uncertainty", "learned", "tracked", "prior", "oracle")
HARNESS_ONLY = ("oracle",)  # gates that read the sim's truth: refused outside the trials harness
HARNESS_ENV = "AAV_HARNESS"  # "1" in the services the trials harness starts (experiments.landing.runner)

# Chi-square quantiles: the innovation gate, 4 degrees of freedom (u, v, w/h, h); the experts' agreement, 2 (u, v).
CHI2_4DOF_99 = 13.277
CHI2_2DOF_99 = 9.210


@dataclass(frozen=True)
class Candidate:
    """One box of one expert: centre (u, v), size (w, h), px; conf 0..1."""

    expert: str
    u: float
    v: float
    w: float
    h: float
    conf: float
    sigma: float = 0.0  # the centre's standard deviation from the expert's DFL head, px (0 = unknown)
    conf_cal: float = -1.0  # calibrated confidence 0..1, the probability that it is the pad (-1 = not sent)

    @classmethod
    def from_row(cls, expert: str, row: Sequence[float], sigma: float = 0.0, conf_cal: float = -1.0) -> "Candidate":
        """From a Detections row ``[u, v, w, h, conf]`` (and its sigma_px and conf_cal)."""
        return cls(expert, float(row[0]), float(row[1]), float(row[2]), float(row[3]), float(row[4]), float(sigma),
                   float(conf_cal))

    @property
    def p(self) -> float:
        """The calibrated confidence, or the raw one where the expert sent none."""
        return self.conf_cal if self.conf_cal >= 0.0 else self.conf

    @property
    def box(self) -> list[float]:
        return [self.u, self.v, self.w, self.h]


def l1_distance(c: Candidate, cx: float, cy: float) -> float:
    """The paper's D_k: L1 distance of the box centre to (cx, cy), px."""
    return abs(c.u - cx) + abs(c.v - cy)


def paper_gate(cands: Mapping[str, Candidate], cx: float, cy: float) -> Candidate | None:
    """``argmin_k D_k`` over the experts' candidates (None if there is none).

    Ties go to the expert listed first in ``cands`` (the caller passes them
    in a fixed order, so the choice is deterministic).
    """
    best: Candidate | None = None
    best_d = math.inf
    for c in cands.values():
        d = l1_distance(c, cx, cy)
        if d < best_d:
            best, best_d = c, d
    return best


def oracle_gate(cands: Sequence[Candidate], pad_box: Sequence[float]) -> Candidate | None:
    """Of ``cands`` (every box of every expert), the one whose centre lies nearest the true pad centre
    ``pad_box[:2]`` (px); None when the pad is out of view (every box is then a false one) or there is no
    candidate. Ties: the first listed."""
    if len(pad_box) < 2:
        return None
    best: Candidate | None = None
    best_d = math.inf
    for c in cands:
        d = math.hypot(c.u - pad_box[0], c.v - pad_box[1])
        if d < best_d:
            best, best_d = c, d
    return best


def prior_pick(cands: Sequence[Candidate], u: float, v: float, radius_px: float) -> Candidate | None:
    """The candidate whose centre lies nearest (u, v), if within ``radius_px`` plus half its own size (px)."""
    best: Candidate | None = None
    best_d = math.inf
    for c in cands:
        d = math.hypot(c.u - u, c.v - v)
        if d <= radius_px + max(c.w, c.h) / 2 and d < best_d:
            best, best_d = c, d
    return best


def confidence_gate(cands: Mapping[str, Candidate]) -> Candidate | None:
    """The candidate with the highest confidence (None if there is none)."""
    best: Candidate | None = None
    for c in cands.values():
        if best is None or c.conf > best.conf:
            best = c
    return best


@dataclass(frozen=True)
class UncertaintyParams:
    """The ``uncertainty`` gate's bounds. Units per field."""

    min_p: float = param(0.5, "a box less likely than this to be the pad (calibrated confidence) is ignored", lo=0.0,
                         hi=1.0)
    agree_chi2: float = param(CHI2_2DOF_99, "the experts agree when the squared centre distance over the sum of their "
                                            "variances is below this (2 dof; 99 % = 9.21)", above=0.0)
    sigma_floor_px: float = param(1.0, "least centre sigma a box is given (a DFL sigma of 0 would claim certainty)",
                                  "px", above=0.0)

    def __post_init__(self) -> None:
        check(self)


def agreement_chi2(a: Candidate, b: Candidate, floor_px: float) -> float:
    """Squared distance of two box centres over the sum of their centre variances (both axes, 2 dof);
    inf when either sigma is unknown (no evidence that they agree)."""
    if a.sigma <= 0.0 or b.sigma <= 0.0:
        return math.inf
    var = max(a.sigma, floor_px) ** 2 + max(b.sigma, floor_px) ** 2
    return ((a.u - b.u) ** 2 + (a.v - b.v) ** 2) / var


def inverse_variance(a: Candidate, b: Candidate, floor_px: float) -> Candidate:
    """The two boxes fused, each coordinate weighted by 1 / sigma^2; named after the heavier expert, its
    sigma that of the fused centre, its confidences the higher of the two."""
    wa, wb = 1.0 / max(a.sigma, floor_px) ** 2, 1.0 / max(b.sigma, floor_px) ** 2
    mix = [(x * wa + y * wb) / (wa + wb) for x, y in zip(a.box, b.box)]
    return Candidate(a.expert if wa >= wb else b.expert, *mix, conf=max(a.conf, b.conf),
                     sigma=1.0 / math.sqrt(wa + wb), conf_cal=max(a.p, b.p))


def uncertainty_gate(every: Sequence[Candidate], params: UncertaintyParams) -> Candidate | None:
    """The ``uncertainty`` gate: of ``every`` box, each expert's most likely (calibrated confidence, at least
    ``params.min_p``); two that agree (:func:`agreement_chi2` under ``params.agree_chi2``) are fused
    (:func:`inverse_variance`), else the more likely wins (ties: the one listed first)."""
    best: dict[str, Candidate] = {}
    for c in every:
        if c.p >= params.min_p and (c.expert not in best or c.p > best[c.expert].p):
            best[c.expert] = c
    if len(best) < 2:
        return next(iter(best.values()), None)
    a, b = best.values()
    if agreement_chi2(a, b, params.sigma_floor_px) <= params.agree_chi2:
        return inverse_variance(a, b, params.sigma_floor_px)
    return a if a.p >= b.p else b


@dataclass(frozen=True)
class TrackParams:
    """Noise model and gate of :class:`BoxTrack`. Units per field.

    The measurement is ``z = (u, v, w/h, h)``; the state adds their rates.
    Measurement noise grows with the box (a large box's centre is less
    certain in pixels), as PX4's landing-target estimator grows it with
    altitude.
    """

    gate_chi2: float = param(CHI2_4DOF_99, "innovation gate: squared Mahalanobis distance, 4 dof (99 % = 13.28)",
                             above=0.0)
    pos_std_px: float = param(3.0, "centre measurement noise floor (typically 1..10)", "px", above=0.0)
    pos_std_frac: float = param(0.05, "centre noise growth per px of box height (typically 0..0.2)", "px/px", lo=0.0)
    aspect_std: float = param(0.1, "aspect-ratio (w/h) measurement noise (typically 0.02..0.5)", above=0.0)
    size_std_px: float = param(3.0, "box-height measurement noise floor (typically 1..10)", "px", above=0.0)
    size_std_frac: float = param(0.08, "box-height noise growth per px of height (typically 0..0.3)", "px/px", lo=0.0)
    accel_std_px_s2: float = param(150.0, "centre acceleration, white-noise model (tilting moves the image fast)",
                                   "px/s^2", above=0.0)
    aspect_accel_std_s2: float = param(0.5, "aspect-ratio acceleration", "1/s^2", above=0.0)
    size_accel_std_px_s2: float = param(60.0, "box-height acceleration", "px/s^2", above=0.0)
    init_vel_std_px_s: float = param(60.0, "initial uncertainty of the centre and height rates", "px/s", above=0.0)
    init_aspect_rate_std_s: float = param(0.5, "initial uncertainty of the aspect rate", "1/s", above=0.0)
    timeout_s: float = param(1.0, "coasting (no accepted box) longer than this drops the track (typically 0.2..5)",
                             "s", above=0.0)

    def __post_init__(self) -> None:
        check(self)


class BoxTrack:
    """Constant-velocity Kalman track of the pad's box in the image.

    State ``x = (u, v, a, h, du, dv, da, dh)`` with ``a = w/h``; px, px/s,
    1/s. One step per frame: :meth:`predict`, then :meth:`mahalanobis2` of
    each candidate, then :meth:`update` with the accepted one (or none).
    """

    N = 4  # measured components

    def __init__(self, params: TrackParams, c: Candidate, t: float):
        self.p = params
        a = c.w / c.h if c.h > 0 else 1.0
        self.x = np.array([c.u, c.v, a, c.h, 0.0, 0.0, 0.0, 0.0])
        r = self._meas_cov(c.h)
        vel = [params.init_vel_std_px_s ** 2] * 2 + [params.init_aspect_rate_std_s ** 2, params.init_vel_std_px_s ** 2]
        self.P = np.diag(np.concatenate([r, vel]))
        self.last_update_t = t
        self._S_inv: np.ndarray | None = None

    # -- model ---------------------------------------------------------------

    def _meas_cov(self, h: float) -> np.ndarray:
        """Diagonal of R for a box of height ``h`` px."""
        p = self.p
        pos = p.pos_std_px + p.pos_std_frac * abs(h)
        size = p.size_std_px + p.size_std_frac * abs(h)
        return np.array([pos ** 2, pos ** 2, p.aspect_std ** 2, size ** 2])

    def _process_cov(self, dt: float) -> np.ndarray:
        """Discrete white-noise-acceleration Q for a step of ``dt`` s."""
        p = self.p
        q = np.array([p.accel_std_px_s2, p.accel_std_px_s2, p.aspect_accel_std_s2, p.size_accel_std_px_s2]) ** 2
        n = self.N
        Q = np.zeros((2 * n, 2 * n))
        Q[:n, :n] = np.diag(q * dt ** 4 / 4.0)
        Q[:n, n:] = Q[n:, :n] = np.diag(q * dt ** 3 / 2.0)
        Q[n:, n:] = np.diag(q * dt ** 2)
        return Q

    # -- one frame -------------------------------------------------------------

    def predict(self, dt: float) -> None:
        """Advance the state ``dt`` s (constant velocity)."""
        n = self.N
        F = np.eye(2 * n)
        F[:n, n:] = np.eye(n) * dt
        self.x = F @ self.x
        self.P = F @ self.P @ F.T + self._process_cov(dt)
        self._S_inv = None

    @staticmethod
    def measurement(c: Candidate) -> np.ndarray | None:
        """``z = (u, v, w/h, h)``, or None for a degenerate (zero-height) box."""
        if c.h <= 0:
            return None
        return np.array([c.u, c.v, c.w / c.h, c.h])

    def _innovation_cov(self) -> np.ndarray:
        if self._S_inv is None:
            n = self.N
            S = self.P[:n, :n] + np.diag(self._meas_cov(self.x[3]))
            self._S_inv = np.linalg.inv(S)
        return self._S_inv

    def mahalanobis2(self, c: Candidate) -> float:
        """Squared Mahalanobis distance of a candidate's innovation (inf if degenerate)."""
        z = self.measurement(c)
        if z is None:
            return math.inf
        y = z - self.x[: self.N]
        return float(y @ self._innovation_cov() @ y)

    def update(self, c: Candidate, t: float) -> None:
        """Kalman update with an accepted candidate."""
        n = self.N
        z = self.measurement(c)
        y = z - self.x[:n]
        H = np.zeros((n, 2 * n))
        H[:, :n] = np.eye(n)
        S_inv = self._innovation_cov()
        K = self.P @ H.T @ S_inv
        self.x = self.x + K @ y
        self.P = (np.eye(2 * n) - K @ H) @ self.P
        self.P = 0.5 * (self.P + self.P.T)  # keep it symmetric against round-off
        self.last_update_t = t
        self._S_inv = None

    def coasted_s(self, t: float) -> float:
        """Time since the last accepted candidate, s."""
        return t - self.last_update_t

    @property
    def box(self) -> list[float]:
        """Track estimate as ``[u, v, w, h]``, px."""
        u, v, a, h = self.x[: self.N]
        return [float(u), float(v), float(a * h), float(h)]


class TrackedGate:
    """The ``tracked`` gate: follow one pad, ignore look-alikes elsewhere.

    Per frame: predict the track; every box of every expert in use is a
    candidate; those with squared Mahalanobis distance under
    ``params.gate_chi2`` are accepted, the nearest updates the track and is
    the choice. With no track, the paper's gate picks a box and starts one.
    A track that coasts longer than ``params.timeout_s`` is dropped.
    """

    def __init__(self, params: TrackParams = TrackParams()):
        self.params = params
        self.track: BoxTrack | None = None
        self.rejected = 0   # candidates outside the gate, summed over frames
        self.drops = 0      # tracks dropped after coasting too long

    def reset(self) -> None:
        self.track = None

    def step(self, all_cands: Sequence[Candidate], best: Mapping[str, Candidate],
             dt: float, t: float, cx: float, cy: float, starter=None) -> Candidate | None:
        """Choose this frame's box (or None) and update the track.

        ``all_cands``: every box of the experts in use; ``best``: their best
        boxes (for the paper's gate when starting a track); ``dt``: s since
        the previous frame; ``t``: frame time, s; ``starter()``: the box to
        start a track on (default: the paper's gate on ``best``).
        """
        if self.track is not None:
            self.track.predict(dt)
            chosen = self._associate(all_cands, t)
            if chosen is not None:
                return chosen
            if self.track.coasted_s(t) <= self.params.timeout_s:
                return None
            self.track = None
            self.drops += 1
        start = starter() if starter is not None else paper_gate(best, cx, cy)
        if start is not None and start.h > 0:
            self.track = BoxTrack(self.params, start, t)
        return start

    def _associate(self, cands: Sequence[Candidate], t: float) -> Candidate | None:
        best, best_d2 = None, math.inf
        for c in cands:
            d2 = self.track.mahalanobis2(c)
            if d2 > self.params.gate_chi2:
                self.rejected += 1
            elif d2 < best_d2:
                best, best_d2 = c, d2
        if best is not None:
            self.track.update(best, t)
        return best
