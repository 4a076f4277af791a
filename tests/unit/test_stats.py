"""Touchdown-error statistics: numbers against numpy and scipy called directly,
the failure rule, the seeded bootstrap, pairing by trial, degenerate tests."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats as sps

from experiments.analysis.stats import (FAILURE_PENALTY_M, PAPER, bootstrap_ci_mean, paper_wilcoxon, stat_error,
                               summarize, wilcoxon_p)

Z0 = [70, 80, 90, 110, 70, 80, 90, 110, 80, 90]
DUAL = [2.1, 1.4, 3.0, 2.6, 0.9, 3.8, 2.2, 4.1, 1.7, 3.5]
FAR = [4.0, 6.5, 2.9, 7.7, 3.3, 5.1, 8.4, 12.0, 2.5, 6.2]


def row(trial: int, model: str, error, outcome: str = "touchdown", z0: float = 80.0) -> dict:
    return {"trial": f"t{trial:03d}", "index": trial, "model": model, "z0": z0, "outcome": outcome,
            "success": outcome == "touchdown", "error_m": error, "reason": "" if outcome == "touchdown" else "lost"}


def rows_of(model: str, errors, outcomes=None) -> list[dict]:
    outcomes = outcomes or ["touchdown"] * len(errors)
    return [row(i, model, e, o, Z0[i]) for i, (e, o) in enumerate(zip(errors, outcomes))]


# -- the failure rule --------------------------------------------------------------


def test_success_enters_with_its_error():
    assert stat_error(row(0, "dual", 0.3)) == 0.3
    assert stat_error(row(0, "dual", 14.0)) == 14.0  # a bad landing is still a landing


@pytest.mark.parametrize("error, expected", [(3.0, FAILURE_PENALTY_M), (25.0, 25.0), (None, FAILURE_PENALTY_M),
                                             (math.nan, FAILURE_PENALTY_M), (math.inf, FAILURE_PENALTY_M)])
@pytest.mark.parametrize("outcome", ["crash", "timeout", "abort", "hang"])
def test_failure_enters_as_at_least_the_penalty(outcome, error, expected):
    assert stat_error(row(0, "near", error, outcome)) == expected


def test_touchdown_not_counted_as_success_is_a_failure():
    r = row(0, "far", 1.0) | {"success": False}
    assert stat_error(r) == FAILURE_PENALTY_M


# -- per-model numbers ---------------------------------------------------------------


def test_summary_numbers_agree_with_numpy():
    s = summarize(rows_of("dual", DUAL), ["dual"], n_boot=500)["models"]["dual"]
    x = np.array(DUAL)
    assert s["n"] == 10
    assert s["mean_error_m"] == pytest.approx(x.mean())
    assert s["std_error_m"] == pytest.approx(x.std(ddof=1))
    assert s["median_error_m"] == pytest.approx(np.median(x))
    assert s["max_error_m"] == pytest.approx(x.max())
    assert s["success_rate"] == 1.0 and s["failures"] == {}
    assert s["mean_error_success_only_m"] == pytest.approx(x.mean())


def test_summary_does_not_depend_on_the_order_rows_arrive_in():
    # --parallel appends rows as trials end; the bootstrap must not see that order.
    rows = rows_of("dual", DUAL) + rows_of("far", FAR)
    shuffled = [rows[i] for i in np.random.default_rng(3).permutation(len(rows))]
    assert summarize(shuffled, ["dual", "far"], n_boot=500) == summarize(rows, ["dual", "far"], n_boot=500)


def test_failures_counted_and_penalised_in_summary():
    outcomes = ["touchdown"] * 6 + ["timeout", "crash", "timeout", "touchdown"]
    errors = [1.0, 2.0, 1.5, 0.5, 2.5, 1.0, None, 30.0, 4.0, 2.0]
    s = summarize(rows_of("near", errors, outcomes), ["near"], n_boot=200)["models"]["near"]
    counted = np.array([1.0, 2.0, 1.5, 0.5, 2.5, 1.0, FAILURE_PENALTY_M, 30.0, FAILURE_PENALTY_M, 2.0])
    assert s["mean_error_m"] == pytest.approx(counted.mean())
    assert s["std_error_m"] == pytest.approx(counted.std(ddof=1))
    assert s["max_error_m"] == 30.0
    assert s["success_rate"] == pytest.approx(0.7)
    assert s["mean_error_success_only_m"] == pytest.approx(np.mean([1.0, 2.0, 1.5, 0.5, 2.5, 1.0, 2.0]))
    assert s["failures"] == {"crash": 1, "timeout": 2}


def test_by_altitude_keys_and_numbers():
    s = summarize(rows_of("far", FAR), ["far"], n_boot=100)["models"]["far"]
    assert list(s["by_altitude"]) == ["70", "80", "90", "110"]
    x110 = np.array([FAR[i] for i, z in enumerate(Z0) if z == 110])
    g = s["by_altitude"]["110"]
    assert g["n"] == 2 and g["success_rate"] == 1.0
    assert g["mean_error_m"] == pytest.approx(x110.mean())
    assert g["std_error_m"] == pytest.approx(x110.std(ddof=1))


def test_single_trial_std_is_zero_and_missing_model_is_empty():
    res = summarize([row(0, "dual", 1.2)], ["dual", "near"], n_boot=100)
    assert res["models"]["dual"]["std_error_m"] == 0.0
    assert res["models"]["dual"]["ci95_mean_m"] == [1.2, 1.2]
    assert res["models"]["near"]["n"] == 0 and res["models"]["near"]["mean_error_m"] is None
    assert res["wilcoxon"]["dual_vs_near"] is None and res["paired_n"]["dual_vs_near"] == 0


def test_no_success_gives_null_success_only_mean():
    s = summarize(rows_of("near", [None, None], ["timeout", "hang"]), ["near"], n_boot=100)["models"]["near"]
    assert s["mean_error_success_only_m"] is None and s["mean_error_m"] == FAILURE_PENALTY_M


# -- bootstrap -------------------------------------------------------------------------


def test_bootstrap_ci_contains_mean_and_is_reproducible():
    lo, hi = bootstrap_ci_mean(DUAL, n_boot=2000, seed=7)
    assert lo < np.mean(DUAL) < hi
    assert bootstrap_ci_mean(DUAL, n_boot=2000, seed=7) == [lo, hi]
    assert bootstrap_ci_mean(DUAL, n_boot=2000, seed=8) != [lo, hi]
    a = summarize(rows_of("dual", DUAL), ["dual"], n_boot=1500, seed=3)
    b = summarize(rows_of("dual", DUAL), ["dual"], n_boot=1500, seed=3)
    assert a == b


def test_bootstrap_ci_narrows_with_more_data():
    rng = np.random.default_rng(1)
    small, large = rng.normal(3, 1, 10), rng.normal(3, 1, 400)
    w_small = np.diff(bootstrap_ci_mean(small, n_boot=1000))[0]
    w_large = np.diff(bootstrap_ci_mean(large, n_boot=1000))[0]
    assert w_large < w_small


# -- Wilcoxon ----------------------------------------------------------------------------


def test_wilcoxon_agrees_with_scipy():
    rows = rows_of("dual", DUAL) + rows_of("far", FAR)
    res = summarize(rows, ["dual", "far"], n_boot=100)
    assert res["paired_n"]["dual_vs_far"] == 10
    assert res["wilcoxon"]["dual_vs_far"] == pytest.approx(sps.wilcoxon(DUAL, FAR).pvalue)


def test_wilcoxon_pairs_by_trial_and_uses_stat_errors():
    far = rows_of("far", FAR)
    far[3] = row(3, "far", 2.0, "timeout", 110)  # counted as the penalty, 10 m
    rows = rows_of("dual", DUAL) + [r for r in far if r["trial"] != "t005"]  # far never flew t005
    res = summarize(rows, ["dual", "far"], n_boot=100)
    keep = [i for i in range(10) if i != 5]
    far_counted = [FAILURE_PENALTY_M if i == 3 else FAR[i] for i in keep]
    assert res["paired_n"]["dual_vs_far"] == 9
    assert res["wilcoxon"]["dual_vs_far"] == pytest.approx(sps.wilcoxon([DUAL[i] for i in keep], far_counted).pvalue)


def test_ten_same_sign_differences_give_the_papers_p():
    # All ten far errors above the dual ones: the exact two-sided p is 2/1024 = 0.00195, which the
    # paper reports (truncated) as 0.0019.
    p = wilcoxon_p(np.array(DUAL), np.array(DUAL) + 1 + np.arange(10))
    assert p == pytest.approx(2 / 1024)
    assert abs(p - PAPER["wilcoxon"]["dual_vs_far"]) < 1e-4


def test_all_zero_differences_give_p_one():
    rows = rows_of("dual", DUAL) + rows_of("near", DUAL)
    assert summarize(rows, ["dual", "near"], n_boot=100)["wilcoxon"]["dual_vs_near"] == 1.0
    # Two failures charged the same penalty are a zero difference too.
    assert wilcoxon_p(np.array([FAILURE_PENALTY_M]), np.array([FAILURE_PENALTY_M])) == 1.0


def test_every_pair_of_models_is_tested_in_order():
    rows = rows_of("dual", DUAL) + rows_of("near", FAR) + rows_of("far", FAR[::-1])
    res = summarize(rows, ["dual", "near", "far"], n_boot=100)
    assert list(res["wilcoxon"]) == ["dual_vs_near", "dual_vs_far", "near_vs_far"]
    assert paper_wilcoxon("far", "dual") == PAPER["wilcoxon"]["dual_vs_far"]
    assert paper_wilcoxon("near", "far") is None


def test_repeated_trial_keeps_last_row():
    rows = [row(0, "dual", 1.0), row(0, "dual", 3.0)]
    s = summarize(rows, ["dual"], n_boot=100)["models"]["dual"]
    assert s["n"] == 1 and s["mean_error_m"] == 3.0
