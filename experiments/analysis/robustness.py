"""Benchmark statistics: one scenario's trial rows -> each model's numbers, and each model against dual.

Per model (the keys of results.json's ``scenarios.NAME.models.MODEL``):

| key | meaning |
|---|---|
| ``n`` | trials flown |
| ``success_rate``, ``success_ci95`` | share of successes and its Wilson 95 % interval |
| ``mean_error_m`` | mean of the statistical errors (a failure counts max(error, 10 m): the paper's rule) |
| ``mean_success_error_m`` | mean touchdown error of the successes alone (None without any) |
| ``median_error_m``, ``p95_error_m``, ``max_error_m`` | of the statistical errors |
| ``decoy_landings`` | touchdowns on or within the radius of a second pad (outcome ``decoy_landing``) |
| ``aborts``, ``timeouts``, ``crashes`` | failures by outcome (``hang`` counts as a timeout) |
| ``mean_time_to_land_s`` | mean sim time of the successes, s (None without any) |
| ``gate_agreement`` | mean over the trials of the share of frames where the gate picked the oracle's expert |
| ``gate_regret_px`` | mean over the trials of the chosen box's centre error minus the oracle box's, px |
| ``failure_causes`` | failed trials by cause (:mod:`experiments.landing.diagnosis`), from :func:`add_causes` |

Against dual: the paired two-sided Wilcoxon signed-rank p of the statistical
errors (:func:`experiments.analysis.stats.wilcoxon_p`), by trial.
"""
from __future__ import annotations

import gzip
import json
import math
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from experiments.analysis import stats

Z95 = 1.959963984540054  # the standard normal's 97.5 % quantile


def wilson_ci(successes: int, n: int, z: float = Z95) -> list[float]:
    """Wilson score interval of a binomial proportion, [lo, hi]; [0, 1] when n = 0."""
    if n <= 0:
        return [0.0, 1.0]
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return [max(0.0, centre - half), min(1.0, centre + half)]


def _mean(values: list[float]) -> float | None:
    return float(np.mean(values)) if values else None


def model_numbers(rows: Sequence[dict]) -> dict:
    """The table's numbers of one model's rows in one scenario (keys in the module docstring)."""
    errors = [stats.stat_error(r) for r in rows]
    wins = [r for r in rows if stats.is_success(r)]
    outcome = [r.get("outcome") for r in rows]
    return {
        "n": len(rows),
        "success_rate": len(wins) / len(rows) if rows else 0.0,
        "success_ci95": wilson_ci(len(wins), len(rows)),
        "mean_error_m": _mean(errors),
        "mean_success_error_m": _mean([float(r["error_m"]) for r in wins]),
        "median_error_m": float(np.median(errors)) if errors else None,
        "p95_error_m": float(np.percentile(errors, 95)) if errors else None,
        "max_error_m": max(errors) if errors else None,
        "decoy_landings": outcome.count("decoy_landing"),
        "aborts": outcome.count("abort"),
        "timeouts": outcome.count("timeout") + outcome.count("hang"),
        "crashes": outcome.count("crash"),
        "mean_time_to_land_s": _mean([float(r["sim_time_s"]) for r in wins if r.get("sim_time_s") is not None]),
        "gate_agreement": _mean([float(r["gate_agreement"]) for r in rows if r.get("gate_agreement") is not None]),
        "gate_regret_px": _mean([float(r["gate_regret_px"]) for r in rows if r.get("gate_regret_px") is not None]),
    }


def scenario_numbers(rows: Iterable[dict], models: Sequence[str], baseline: str = "dual") -> dict:
    """``{"models": {MODEL: numbers}, "wilcoxon_vs_dual": {MODEL: p}}`` of one scenario's rows."""
    by = stats.rows_by_model(rows, models)
    out = {"models": {m: model_numbers(list(by[m].values())) for m in models}, "wilcoxon_vs_dual": {}}
    if baseline in by:
        for m in models:
            if m != baseline:
                _, x, y = stats.paired_errors(by[baseline], by[m])
                out["wilcoxon_vs_dual"][m] = stats.wilcoxon_p(x, y)
    return out


def failure_cause(row: dict, scenario_dir: Path, settings: dict) -> str:
    """The cause (:data:`experiments.landing.diagnosis.CAUSES` key) of one failed trial, from its diagnosis file;
    ``unknown`` when the trial has none (flown before the sim published its truth). The file may be gzipped
    (``.json.gz``, as docs/results/benchmark/scenarios keeps them)."""
    from experiments.landing.diagnosis import cause
    from experiments.landing.trials import slug

    path = scenario_dir / "diagnosis" / f"{slug(row['model'])}_{row['trial']}.json"
    if path.exists():
        diagnosis = json.loads(path.read_text())
    elif path.with_suffix(".json.gz").exists():
        diagnosis = json.loads(gzip.decompress(path.with_suffix(".json.gz").read_bytes()))
    else:
        return "unknown"
    latency = float(settings.get("camera_latency_ms", 0) or 0) > 0 or settings.get("clock") == "realtime"
    return cause(row.get("outcome", ""), diagnosis, latency)


def add_causes(numbers: dict, rows: Iterable[dict], scenario_dir: Path, settings: dict) -> None:
    """Add ``failure_causes`` ({cause: count}) to each model's numbers of one scenario."""
    for m, nums in numbers["models"].items():
        causes: dict[str, int] = {}
        for r in rows:
            if r["model"] == m and not stats.is_success(r):
                c = failure_cause(r, scenario_dir, settings)
                causes[c] = causes.get(c, 0) + 1
        nums["failure_causes"] = dict(sorted(causes.items()))
