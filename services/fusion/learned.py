"""The ``learned`` gate: a logistic regression (or a one-hidden-layer MLP) that scores every box as "this is the
pad".

Each box of each expert (its first ``BOXES_SCORED`` by confidence) gets the
features below; the model, fitted offline on recorded flights over
validation cities (``python -m experiments.train_gate``), gives the
probability that its centre lies on the pad. The gate picks the most
probable box, or none when no box reaches ``min_p``. The temporal context
is the gate's own previous pick (the training uses the flown gate's previous
pick, its mistakes included: what a gate really has to go on).

| feature       | meaning                                                               |
|---------------|-----------------------------------------------------------------------|
| is_far        | 1 for the far expert's boxes, 0 for the near expert's                 |
| conf          | raw confidence                                                        |
| p             | calibrated confidence (the raw one where none was sent)               |
| log_side      | log2 of the box side sqrt(w h) / 32 px                                |
| far_x_size    | is_far * log_side: each expert's regime is a range of sizes           |
| rel_sigma     | centre sigma / side (0 where unknown), at most 1                      |
| d_centre      | the paper's D_k over the frame width                                   |
| rank          | 0 for the expert's most confident box, 1, 2, ...                      |
| other_dist    | distance to the nearest box of the other expert / the larger side, <= 3 (3: none) |
| other_present | 1 when the other expert has a box                                      |
| has_prev      | 1 when the gate picked a box on the previous frame                    |
| prev_dist     | distance to that pick / the larger side, <= 3 (0 without one: has_prev says so) |

The model file (JSON, beside the weights: ``weights/gate.json``) holds the
feature names, their standardisation, the coefficients, ``min_p``, and how
it was trained (the command, the flights, the held-out numbers). Version 1
is the logistic regression; version 2 adds a hidden tanh layer (``hidden``:
its weights and biases; ``coef`` then weighs the hidden units), for the
interactions a linear score cannot express (an expert trusted in one size
range and not another, agreement that matters only when both report).
Scoring is numpy only; fitting the MLP uses scipy's L-BFGS.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from detector.calibration import logistic_map

FORMAT = "dual-expert-landing/learned-gate"
VERSION = 1         # the logistic regression
VERSION_MLP = 2     # with a hidden layer
FEATURES = ("is_far", "conf", "p", "log_side", "far_x_size", "rel_sigma", "d_centre", "rank", "other_dist",
            "other_present", "has_prev", "prev_dist")
BOXES_SCORED = 5  # boxes per expert and frame the gate scores, highest confidence first
FAR_CLIP = 3.0    # distances in box sides beyond this all mean "elsewhere"


def _side(w: float, h: float) -> float:
    return max(math.sqrt(max(w, 0.0) * max(h, 0.0)), 1.0)


def _dist(a: Sequence[float], b: Sequence[float]) -> float:
    """Centre distance of boxes ``[u, v, w, h, ...]`` in units of the larger side, at most FAR_CLIP."""
    d = math.hypot(a[0] - b[0], a[1] - b[1]) / max(_side(a[2], a[3]), _side(b[2], b[3]))
    return min(d, FAR_CLIP)


def features(boxes: Mapping[str, Sequence[Sequence[float]]], prev: Sequence[float] | None,
             width: float, height: float) -> tuple[list[tuple[str, list[float]]], np.ndarray]:
    """Every scored box as ``(expert, row)`` and its feature matrix ``(n, len(FEATURES))``.

    ``boxes``: per expert, rows ``[u, v, w, h, conf, sigma_px, conf_cal]`` (sigma 0 / conf_cal -1 or absent:
    unknown), any order; ``prev``: the previous pick ``[u, v, w, h]`` or None; frame size, px.
    """
    ranked = {e: sorted(rows, key=lambda r: -r[4])[:BOXES_SCORED] for e, rows in boxes.items()}
    out, feats = [], []
    for e, rows in ranked.items():
        others = [r for o, rs in ranked.items() if o != e for r in rs]
        for rank, r in enumerate(rows):
            side = _side(r[2], r[3])
            sigma = r[5] if len(r) > 5 else 0.0
            p = r[6] if len(r) > 6 and r[6] >= 0 else r[4]
            is_far = 1.0 if e == "far" else 0.0
            log_side = math.log2(side / 32.0)
            feats.append([is_far, r[4], p, log_side, is_far * log_side, min(sigma / side, 1.0),
                          (abs(r[0] - width / 2) + abs(r[1] - height / 2)) / width, float(rank),
                          min((_dist(r, o) for o in others), default=FAR_CLIP), 1.0 if others else 0.0,
                          1.0 if prev else 0.0, _dist(r, prev) if prev else 0.0])
            out.append((e, list(r)))
    return out, np.asarray(feats, dtype=np.float64).reshape(len(feats), len(FEATURES))


@dataclass(frozen=True)
class GateModel:
    """Standardisation, coefficients and threshold of the learned gate."""

    mean: tuple[float, ...]
    std: tuple[float, ...]
    coef: tuple[float, ...]
    intercept: float
    min_p: float = 0.5
    info: dict | None = None  # how it was trained (kept in the file, not used to score)
    hidden_w: tuple[tuple[float, ...], ...] = ()  # (features, units) of the hidden layer; () = logistic regression
    hidden_b: tuple[float, ...] = ()

    @property
    def kind(self) -> str:
        return f"MLP ({len(self.hidden_b)} tanh units)" if self.hidden_b else "logistic regression"

    def prob(self, x: np.ndarray) -> np.ndarray:
        """P(on the pad) of each feature row."""
        h = (x - np.asarray(self.mean)) / np.asarray(self.std)
        if self.hidden_b:
            h = np.tanh(h @ np.asarray(self.hidden_w).reshape(len(FEATURES), -1) + np.asarray(self.hidden_b))
        z = h @ np.asarray(self.coef) + self.intercept
        return 0.5 * (1.0 + np.tanh(0.5 * z))

    def pick(self, boxes: Mapping[str, Sequence[Sequence[float]]], prev: Sequence[float] | None,
             width: float, height: float) -> tuple[str, list[float], float] | None:
        """``(expert, row, probability)`` of the most probable box, or None when none reaches ``min_p``."""
        rows, x = features(boxes, prev, width, height)
        if not rows:
            return None
        p = self.prob(x)
        i = int(np.argmax(p))
        return (*rows[i], float(p[i])) if p[i] >= self.min_p else None

    # -- storage -------------------------------------------------------------------

    def to_json(self) -> str:
        d = {"format": FORMAT, "version": VERSION_MLP if self.hidden_b else VERSION, "features": list(FEATURES),
             "mean": list(self.mean), "std": list(self.std), "coef": list(self.coef), "intercept": self.intercept,
             "min_p": self.min_p, "trained": self.info or {}}
        if self.hidden_b:
            d["hidden"] = {"w": [list(r) for r in self.hidden_w], "b": list(self.hidden_b)}
        return json.dumps(d, indent=1) + "\n"

    @classmethod
    def load(cls, path) -> "GateModel":
        """Read a model file; ValueError naming the file and what is wrong (missing, not JSON, another format,
        other features, bad numbers)."""
        path = Path(path)
        try:
            d = json.loads(path.read_text())
        except FileNotFoundError:
            raise ValueError(f"{path}: learned gate model not found (python -m experiments.train_gate)") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ValueError(f"{path}: not a readable learned gate model ({type(e).__name__}: {e})") from None
        if not isinstance(d, dict) or d.get("format") != FORMAT or d.get("version") not in (VERSION, VERSION_MLP):
            raise ValueError(f"{path}: not a learned gate model of format {FORMAT!r} version {VERSION} or "
                             f"{VERSION_MLP}")
        if d.get("features") != list(FEATURES):
            raise ValueError(f"{path}: its features {d.get('features')} are not this code's {list(FEATURES)}")
        try:
            vals = [tuple(float(v) for v in d[k]) for k in ("mean", "std", "coef")]
            hidden = d["hidden"] if d["version"] == VERSION_MLP else {"w": [], "b": []}
            hw = tuple(tuple(float(v) for v in r) for r in hidden["w"])
            hb = tuple(float(v) for v in hidden["b"])
            model = cls(*vals, float(d["intercept"]), float(d.get("min_p", 0.5)), d.get("trained"), hw, hb)
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{path}: malformed learned gate model ({type(e).__name__}: {e})") from None
        n, units = len(FEATURES), len(hb)
        lengths_ok = len(vals[0]) == len(vals[1]) == n and len(vals[2]) == (units or n) and \
            (not units or (len(hw) == n and all(len(r) == units for r in hw)))
        numbers = [x for v in (*vals, hb, *hw) for x in v]
        if not lengths_ok or not all(math.isfinite(x) for x in numbers) or min(model.std) <= 0 or \
                not 0.0 <= model.min_p <= 1.0 or not math.isfinite(model.intercept):
            raise ValueError(f"{path}: malformed learned gate model (lengths, std > 0, min_p in 0..1, finite)")
        return model


def fit(x: np.ndarray, y: np.ndarray, l2: float = 1.0, hidden: int = 0, seed: int = 0) -> GateModel:
    """Logistic regression on standardised features, an L2 penalty ``l2`` on the coefficients (not the
    intercept); with ``hidden`` > 0, an MLP with that many tanh units instead (:func:`fit_mlp`)."""
    mean, std = x.mean(0), x.std(0)
    std = np.where(std > 1e-9, std, 1.0)
    if hidden:
        return fit_mlp((x - mean) / std, y, tuple(mean), tuple(std), hidden, l2, seed)
    xs = np.hstack([(x - mean) / std, np.ones((len(x), 1))])
    penalty = np.full(xs.shape[1], l2)
    penalty[-1] = 0.0
    theta = logistic_map(xs, y, np.zeros(xs.shape[1]), penalty)
    return GateModel(tuple(mean), tuple(std), tuple(theta[:-1]), float(theta[-1]))


def fit_mlp(xs: np.ndarray, y: np.ndarray, mean: tuple, std: tuple, hidden: int, l2: float, seed: int) -> GateModel:
    """One tanh layer of ``hidden`` units and a logistic output on standardised features ``xs``: the mean
    log-loss plus ``l2`` / n times half the squared weights (biases free, as in :func:`fit`), by L-BFGS from a
    seeded start (the same data and seed give the same model)."""
    from scipy.optimize import minimize  # fitting only: fusion scores with numpy

    n, f = xs.shape
    y = np.asarray(y, dtype=np.float64)
    rng = np.random.default_rng(seed)
    sizes = (f * hidden, hidden, hidden, 1)

    def unpack(t):
        w1, b1, w2, b2 = np.split(t, np.cumsum(sizes)[:-1])
        return w1.reshape(f, hidden), b1, w2, b2[0]

    def loss(t):
        w1, b1, w2, b2 = unpack(t)
        h = np.tanh(xs @ w1 + b1)
        s = h @ w2 + b2
        p = 0.5 * (1.0 + np.tanh(0.5 * s))
        value = np.sum(np.logaddexp(0.0, s) - y * s) + 0.5 * l2 * (np.sum(w1 ** 2) + np.sum(w2 ** 2))
        ds = p - y
        dh = np.outer(ds, w2) * (1.0 - h ** 2)
        grad = np.concatenate([(xs.T @ dh + l2 * w1).ravel(), dh.sum(0), h.T @ ds + l2 * w2, [ds.sum()]])
        return value / n, grad / n

    t0 = np.concatenate([rng.normal(0, 1 / math.sqrt(f), f * hidden), np.zeros(hidden),
                         rng.normal(0, 1 / math.sqrt(hidden), hidden), [0.0]])
    t = minimize(loss, t0, jac=True, method="L-BFGS-B", options={"maxiter": 2000}).x
    w1, b1, w2, b2 = unpack(t)
    return GateModel(mean, std, tuple(float(v) for v in w2), float(b2),
                     hidden_w=tuple(tuple(float(v) for v in r) for r in w1), hidden_b=tuple(float(v) for v in b1))
