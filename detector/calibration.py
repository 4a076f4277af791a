"""Calibrated confidence per box: Platt scaling by box-size bin, fitted on validation frames.

A detector's confidence is a score, not a probability: an expert far outside
its regime (the far expert on a frame-filling pad, the near expert on a pad of
20 px) can be confidently wrong. Mixing two experts by their scores is then
unsound (MoCaE, arXiv 2309.14976). Here each expert's confidence ``c`` of a box
of side ``s = sqrt(w h)`` px becomes the probability that the box is the pad
(IoU >= 0.5 with its true box), fitted per size bin ``k``:

    p = sigmoid(a_k * logit(c) + b_k)

(temperature scaling is ``b_k = 0``; the bias lets a bin be less reliable
overall). The fit is the maximum a posteriori logistic regression with a
Gaussian prior of weight ``PRIOR_WEIGHT`` around the identity ``a = 1, b = 0``,
so a bin with few boxes stays near the raw score. Fitted by
``python -m experiments.calibrate`` and stored in the weights file's
``meta["calibration"]`` (and copied into the exported file's metadata); a
weights file without one gets the identity, said in the log.

numpy only: the torch-free backends apply it too.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)

SIZE_EDGES_PX = (24.0, 48.0, 96.0, 192.0)  # box side sqrt(w h) bin edges, frame px (448 px frame): 5 bins
PRIOR_WEIGHT = 2.0  # strength of the pull towards the identity, in units of boxes' log-likelihood
ECE_BINS = 10       # equal-width confidence bins of the expected calibration error
_EPS = 1e-6


def _logit(p: np.ndarray) -> np.ndarray:
    p = np.clip(np.asarray(p, dtype=np.float64), _EPS, 1.0 - _EPS)
    return np.log(p / (1.0 - p))


def _sigmoid(z: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * np.asarray(z)))  # = 1 / (1 + exp(-z)), without overflow


@dataclass(frozen=True)
class Calibration:
    """Per size bin Platt parameters; ``edges_px`` split the box side into ``len(edges_px) + 1`` bins."""

    edges_px: tuple[float, ...] = SIZE_EDGES_PX
    a: tuple[float, ...] = (1.0,) * (len(SIZE_EDGES_PX) + 1)
    b: tuple[float, ...] = (0.0,) * (len(SIZE_EDGES_PX) + 1)
    identity: bool = True  # no fit: apply() returns the raw confidence

    def __post_init__(self) -> None:
        n = len(self.edges_px) + 1
        if len(self.a) != n or len(self.b) != n:
            raise ValueError(f"calibration: {len(self.a)} slopes and {len(self.b)} biases for {n} size bins")
        if list(self.edges_px) != sorted(self.edges_px) or not all(math.isfinite(v) for v in
                                                                   (*self.edges_px, *self.a, *self.b)):
            raise ValueError("calibration: size edges must be increasing and every parameter finite")
        if any(v <= 0 for v in self.a):
            raise ValueError("calibration: every slope a must be positive (a higher score never means less)")

    def bin_of(self, w, h) -> np.ndarray:
        """Size bin index of boxes of width ``w`` and height ``h``, px."""
        side = np.sqrt(np.maximum(np.asarray(w, np.float64), 0.0) * np.maximum(np.asarray(h, np.float64), 0.0))
        return np.searchsorted(np.asarray(self.edges_px), side, side="right")

    def apply(self, conf, w, h) -> np.ndarray:
        """Calibrated confidences, float64 0..1, of boxes with raw ``conf`` and size ``w`` x ``h`` px."""
        conf = np.asarray(conf, dtype=np.float64)
        if self.identity:
            return conf.copy()
        k = self.bin_of(w, h)
        return _sigmoid(np.asarray(self.a)[k] * _logit(conf) + np.asarray(self.b)[k])

    # -- storage ---------------------------------------------------------------

    def to_meta(self, **extra) -> dict:
        """Plain data for a weights file's meta (``extra``: how it was fitted, ECE before/after, ...)."""
        return {"method": "platt-by-size", "edges_px": list(self.edges_px), "a": list(self.a), "b": list(self.b),
                **extra}

    @classmethod
    def from_meta(cls, meta: dict | None, source: str = "weights") -> "Calibration":
        """From a weights file's ``meta["calibration"]``; None (an older file) is the identity, logged.

        Raises ValueError, one line naming ``source``, for a malformed entry.
        """
        if not meta:
            log.info("%s: no confidence calibration in the file; published conf_cal is the raw confidence", source)
            return cls()
        try:
            if meta.get("method") != "platt-by-size":
                raise ValueError(f"unknown method {meta.get('method')!r}")
            return cls(tuple(float(v) for v in meta["edges_px"]), tuple(float(v) for v in meta["a"]),
                       tuple(float(v) for v in meta["b"]), identity=False)
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise ValueError(f"{source}: malformed confidence calibration: {e}") from None


# -- fitting ---------------------------------------------------------------------


def logistic_map(xs: np.ndarray, y: np.ndarray, prior: np.ndarray, penalty: np.ndarray,
                 iters: int = 100) -> np.ndarray:
    """Maximum a posteriori logistic regression: the ``theta`` minimising
    ``sum(log(1 + e^s) - y s) + 1/2 sum(penalty (theta - prior)^2)``, ``s = xs @ theta``. Newton steps,
    each halved until the loss falls (plain Newton overshoots on scores piled near 1)."""
    y = np.asarray(y, dtype=np.float64)
    prior, penalty = np.asarray(prior, np.float64), np.asarray(penalty, np.float64)

    def loss(t: np.ndarray) -> float:
        s = xs @ t
        return float(np.sum(np.logaddexp(0.0, s) - y * s) + 0.5 * np.sum(penalty * (t - prior) ** 2))

    theta = prior.copy()
    current = loss(theta)
    for _ in range(iters):
        p = _sigmoid(xs @ theta)
        grad = xs.T @ (p - y) + penalty * (theta - prior)
        hess = (xs * (p * (1.0 - p))[:, None]).T @ xs + np.diag(penalty + 1e-9)
        step = np.linalg.solve(hess, grad)
        for _ in range(40):
            if loss(theta - step) <= current:
                break
            step = step / 2
        else:
            break
        theta = theta - step
        current = loss(theta)
        if np.abs(step).max() < 1e-9:
            break
    return theta


def fit_platt(conf: np.ndarray, correct: np.ndarray, prior_weight: float = PRIOR_WEIGHT) -> tuple[float, float]:
    """``(a, b)`` of sigmoid(a logit(conf) + b) for boxes labelled ``correct``, pulled towards the identity
    with weight ``prior_weight`` (:func:`logistic_map`); a is kept positive."""
    z = _logit(conf)
    xs = np.stack([z, np.ones_like(z)], 1)
    a, b = logistic_map(xs, correct, np.array([1.0, 0.0]), np.full(2, prior_weight))
    return max(float(a), 1e-3), float(b)


def fit(conf, w, h, correct, edges_px: tuple[float, ...] = SIZE_EDGES_PX,
        prior_weight: float = PRIOR_WEIGHT) -> Calibration:
    """The calibration of boxes (raw ``conf``, size ``w`` x ``h`` px) labelled ``correct`` (True = the pad)."""
    probe = Calibration(edges_px, (1.0,) * (len(edges_px) + 1), (0.0,) * (len(edges_px) + 1))
    k = probe.bin_of(w, h)
    conf, correct = np.asarray(conf), np.asarray(correct)
    a, b = [], []
    for i in range(len(edges_px) + 1):
        m = k == i
        ai, bi = fit_platt(conf[m], correct[m], prior_weight) if m.any() else (1.0, 0.0)
        a.append(ai)
        b.append(bi)
    return Calibration(tuple(edges_px), tuple(a), tuple(b), identity=False)


def reliability(conf, correct, n_bins: int = ECE_BINS) -> dict:
    """Per equal-width confidence bin: count, mean confidence, accuracy; and the ECE (count-weighted
    mean |accuracy - confidence|) over all boxes."""
    conf = np.asarray(conf, dtype=np.float64)
    correct = np.asarray(correct, dtype=np.float64)
    idx = np.minimum((conf * n_bins).astype(int), n_bins - 1)
    bins, ece = [], 0.0
    for i in range(n_bins):
        m = idx == i
        n = int(m.sum())
        if n == 0:
            bins.append({"lo": i / n_bins, "n": 0, "conf": None, "acc": None})
            continue
        c, acc = float(conf[m].mean()), float(correct[m].mean())
        ece += n * abs(acc - c)
        bins.append({"lo": i / n_bins, "n": n, "conf": round(c, 4), "acc": round(acc, 4)})
    return {"ece": round(ece / max(len(conf), 1), 4), "n": int(len(conf)), "bins": bins}
