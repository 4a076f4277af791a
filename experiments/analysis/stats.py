"""Touchdown-error statistics of landing trials, as in the paper's Results.

Input rows are the per-(trial, model) records of ``trials.jsonl`` (see
``experiments/trials.py``). Each row contributes one *statistical error*
(:func:`stat_error`, metres):

- a success (``success`` true, outcome ``touchdown``) enters with its
  horizontal touchdown error ``error_m``;
- a failure (any other outcome: crash, timeout, abort, hang, or a touchdown
  the harness did not count as a success) enters as
  ``max(error_m, FAILURE_PENALTY_M)``, or as ``FAILURE_PENALTY_M`` when
  ``error_m`` is missing or not finite.

This follows the paper: "the trial was treated as a large-error failure case
and included in the statistical analysis to reflect true operational
performance". The paper does not give the value it used; 10 m is our choice
(about twice the worst single-expert mean in its Table 1), and a failure that
ended farther than that from the pad keeps its larger real error.

Per model :func:`summarize` reports mean, sample std (ddof=1), median, max,
success rate, a seeded percentile-bootstrap 95 % CI of the mean, failure
counts by outcome and the same split by start altitude; between every pair
of models a two-sided Wilcoxon signed-rank test on errors paired by trial
(the paper's test, scipy's defaults, so n = 10 uses the exact distribution).
"""
from __future__ import annotations

import itertools
import json
import logging
import math
from collections import Counter
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
from scipy import stats as sps

log = logging.getLogger("stats")

FAILURE_PENALTY_M = 10.0  # error charged to a failed trial, m (floor; a larger real error is kept)
CI_LEVEL = 0.95  # confidence level of the bootstrap interval of the mean
BOOT_CHUNK = 1000  # bootstrap resamples drawn per batch, bounds memory to BOOT_CHUNK x n floats

# The paper's Table 1 (touchdown error over ten trials, m) and its Wilcoxon p-values.
PAPER = {
    "dual": {"mean": 2.53, "std": 1.03},
    "near": {"mean": 5.53, "std": 5.57},
    "far": {"mean": 5.60, "std": 3.82},
    "wilcoxon": {"dual_vs_far": 0.0019, "dual_vs_near": 0.5566},
    "n": 10,  # trials per model
    "alpha": 0.05,  # its threshold for dual vs near ("p = 0.5566 > 0.05")
    "alpha_strong": 0.01,  # its threshold for dual vs far ("p = 0.0019 < 0.01")
    "far_failures": 1,  # far-expert failures in its 10 trials (a second helipad-like rooftop)
    "near_high_lost": (4, 4),  # near-expert losses of the highest starts: lost, of
}


def _finite(value) -> float | None:
    """``value`` as a float if it is a finite number, else None (covers None, NaN, inf, strings)."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def is_success(row: dict) -> bool:
    """True when the harness counted the row as a landing (only touchdowns can be)."""
    return bool(row.get("success")) and row.get("outcome", "touchdown") == "touchdown"


def stat_error(row: dict) -> float:
    """Error of one row as it enters the statistics, m (rule in the module docstring)."""
    err = _finite(row.get("error_m"))
    if is_success(row):
        if err is not None:
            return err
        # A success without a measured error is a harness bug; charge the penalty rather than drop it,
        # so the row still counts and the statistics stay finite.
        log.warning("trial %s model %s: success without a finite error_m, charged %.1f m",
                    row.get("trial"), row.get("model"), FAILURE_PENALTY_M)
        return FAILURE_PENALTY_M
    return FAILURE_PENALTY_M if err is None else max(err, FAILURE_PENALTY_M)


def altitude_key(z0) -> str:
    """Start altitude as the integer string used to key ``by_altitude`` ("70", "110"); "?" if unknown."""
    z = _finite(z0)
    return "?" if z is None else str(int(round(z)))


def rows_to_resume(path: Path, resume: bool) -> list[dict]:
    """The rows a run continues: ``path``'s with ``--resume``, none for a new one; refuses to overwrite.

    Raises SystemExit (one line) when ``path`` exists without ``resume``.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists() and not resume:
        raise SystemExit(f"--out: {path} exists; pass --resume to continue it or choose another --out")
    return load_rows(path) if path.exists() else []


def load_rows(path: str | Path) -> list[dict]:
    """Rows of a ``trials.jsonl``; lines that are not JSON objects are logged and skipped."""
    rows = []
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as e:
            log.warning("%s:%d: not JSON (%s), skipped", path, n, e)
            continue
        if isinstance(row, dict):
            rows.append(row)
        else:
            log.warning("%s:%d: not a JSON object, skipped", path, n)
    return rows


def rows_by_model(rows: Iterable[dict], models: Sequence[str]) -> dict[str, dict[str, dict]]:
    """``{model: {trial: row}}`` for the given models, in trial order; a repeated (trial, model) keeps the last row."""
    out: dict[str, dict[str, dict]] = {m: {} for m in models}
    for row in rows:
        m, trial = row.get("model"), str(row.get("trial"))
        if m not in out:
            continue
        if trial in out[m]:
            log.warning("trial %s model %s appears twice, keeping the last row", trial, m)
        out[m][trial] = row
    # Trial order, not file order: --parallel appends rows as trials end, and
    # the bootstrap must see the same sequence whatever the order of arrival.
    return {m: dict(sorted(d.items(), key=lambda kv: (kv[1].get("index", 0), kv[0]))) for m, d in out.items()}


def bootstrap_ci_mean(values: Sequence[float], *, n_boot: int = 10000, seed: int = 0,
                      level: float = CI_LEVEL) -> list[float] | None:
    """Percentile-bootstrap interval ``[lo, hi]`` of the mean; None for no values.

    Seeded, so the same values and seed give the same interval on any machine.
    """
    x = np.asarray(values, dtype=float)
    if x.size == 0:
        return None
    if x.size == 1 or n_boot < 1:
        return [float(x.mean()), float(x.mean())]
    rng = np.random.default_rng(seed)
    means = np.empty(n_boot)
    for start in range(0, n_boot, BOOT_CHUNK):
        k = min(BOOT_CHUNK, n_boot - start)
        means[start:start + k] = x[rng.integers(0, x.size, size=(k, x.size))].mean(axis=1)
    tail = 100.0 * (1.0 - level) / 2.0
    lo, hi = np.percentile(means, [tail, 100.0 - tail])
    return [float(lo), float(hi)]


def _std(x: np.ndarray) -> float:
    """Sample standard deviation (ddof=1), 0 for a single value, as the paper's small-n table."""
    return float(x.std(ddof=1)) if x.size > 1 else 0.0


def _group_stats(group: list[dict]) -> dict:
    """Mean, std, success rate and count of one altitude's rows."""
    e = np.array([stat_error(r) for r in group])
    return {"mean_error_m": float(e.mean()), "std_error_m": _std(e),
            "success_rate": float(np.mean([is_success(r) for r in group])), "n": len(group)}


def by_altitude(rows: Sequence[dict]) -> dict[str, dict]:
    """:func:`_group_stats` per start altitude, keyed "70", "80", ... in increasing altitude."""
    groups: dict[str, list[dict]] = {}
    for r in rows:
        groups.setdefault(altitude_key(r.get("z0")), []).append(r)
    order = sorted(groups, key=lambda k: (k == "?", float(k) if k != "?" else 0.0))
    return {k: _group_stats(groups[k]) for k in order}


def model_summary(rows: Sequence[dict], *, n_boot: int = 10000, seed: int = 0) -> dict:
    """Statistics of one model's rows (keys in :func:`summarize`); values None when there are no rows."""
    if not rows:
        return {"n": 0, "mean_error_m": None, "std_error_m": None, "median_error_m": None, "max_error_m": None,
                "success_rate": None, "mean_error_success_only_m": None, "ci95_mean_m": None,
                "failures": {}, "by_altitude": {}}
    e = np.array([stat_error(r) for r in rows])
    ok = [stat_error(r) for r in rows if is_success(r)]
    failures = Counter(str(r.get("outcome", "?")) for r in rows if not is_success(r))
    return {
        "n": len(rows),
        "mean_error_m": float(e.mean()),
        "std_error_m": _std(e),
        "median_error_m": float(np.median(e)),
        "max_error_m": float(e.max()),
        "success_rate": len(ok) / len(rows),
        "mean_error_success_only_m": float(np.mean(ok)) if ok else None,
        "ci95_mean_m": bootstrap_ci_mean(e, n_boot=n_boot, seed=seed),
        "failures": dict(sorted(failures.items())),
        "by_altitude": by_altitude(rows),
    }


def paired_errors(a: dict[str, dict], b: dict[str, dict]) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Trials both models flew (sorted ids) and their statistical errors, paired by trial."""
    trials = sorted(set(a) & set(b))
    return (trials, np.array([stat_error(a[t]) for t in trials]),
            np.array([stat_error(b[t]) for t in trials]))


def wilcoxon_p(x: np.ndarray, y: np.ndarray) -> float | None:
    """Two-sided Wilcoxon signed-rank p of paired errors; 1.0 if all differences are 0, None if no pairs.

    scipy's defaults (zero_method "wilcox", exact distribution for small n),
    which give p = 2/1024 = 0.00195 for ten same-sign differences: the
    paper's dual-vs-far 0.0019.
    """
    if len(x) < 1:
        return None
    if np.all(x - y == 0):
        # scipy returns NaN (with a warning) here; identical errors are no evidence of a difference.
        return 1.0
    return float(sps.wilcoxon(x, y, alternative="two-sided").pvalue)


def summarize(rows: Iterable[dict], models: Sequence[str], *, n_boot: int = 10000, seed: int = 0) -> dict:
    """Per-model statistics and pairwise Wilcoxon tests of landing-trial rows.

    Returns a JSON-ready dict::

        {"models": {model: {"n", "mean_error_m", "std_error_m", "median_error_m", "max_error_m",
                            "success_rate", "mean_error_success_only_m", "ci95_mean_m": [lo, hi],
                            "failures": {outcome: count},
                            "by_altitude": {"70": {"mean_error_m", "std_error_m", "success_rate", "n"}, ...}}},
         "wilcoxon": {"<a>_vs_<b>": p or None}, "paired_n": {"<a>_vs_<b>": n},
         "failure_penalty_m": FAILURE_PENALTY_M, "n_boot": n_boot, "seed": seed}

    Errors in metres. Pairs follow the order of ``models`` (a before b). The
    bootstrap of every model uses ``seed``, so the result is reproducible.
    """
    models = list(models)
    per = rows_by_model(rows, models)
    out = {"models": {}, "wilcoxon": {}, "paired_n": {}, "failure_penalty_m": FAILURE_PENALTY_M,
           "n_boot": n_boot, "seed": seed}
    for m in models:
        out["models"][m] = model_summary(list(per[m].values()), n_boot=n_boot, seed=seed)
    for a, b in itertools.combinations(models, 2):
        trials, x, y = paired_errors(per[a], per[b])
        key = f"{a}_vs_{b}"
        out["wilcoxon"][key] = wilcoxon_p(x, y)
        out["paired_n"][key] = len(trials)
    return out


def paper_wilcoxon(a: str, b: str) -> float | None:
    """The paper's p-value for models a and b in either order, None if the paper has none."""
    w = PAPER["wilcoxon"]
    return w.get(f"{a}_vs_{b}", w.get(f"{b}_vs_{a}"))
