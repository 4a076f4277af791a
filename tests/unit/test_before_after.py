"""experiments.before_after: paired trials of two benchmark runs, per scenario."""
from __future__ import annotations

import json

import pytest

from experiments.analysis import before_after


def write(run, scenario, rows):
    d = run / "scenarios" / scenario
    d.mkdir(parents=True, exist_ok=True)
    (d / "trials.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def row(trial, error, model="dual", success=True):
    return {"trial": trial, "model": model, "outcome": "touchdown" if success else "abort", "success": success,
            "error_m": error}


def test_trials_are_paired_by_name_and_only_scenarios_of_both_runs_count(tmp_path, capsys):
    before, after = tmp_path / "before", tmp_path / "after"
    write(before, "wind8", [row(f"t{i:03d}", 1.0 + i) for i in range(10)] + [row("t000", 9.0, model="near")])
    write(before, "night", [row("t000", 12.0, success=False)])
    write(after, "wind8", [row(f"t{i:03d}", 0.2) for i in range(8)])  # two trials not flown again
    result = before_after.main(before_after.parse_args(["--before", str(before), "--after", str(after)]))
    assert list(result) == ["wind8"]
    w = result["wind8"]
    assert w["n"] == 8 and w["before"]["mean_error_m"] == pytest.approx(4.5) and w["after"]["max_error_m"] == 0.2
    assert w["wilcoxon_p"] == pytest.approx(2 / 2 ** 8)  # eight same-sign differences, exact
    assert json.loads((after / "before_after.json").read_text())["scenarios"]["wind8"]["n"] == 8
    assert "| wind8 | 8 | 8 / 8 | 4.50 / 0.20 |" in capsys.readouterr().out


def test_a_folder_that_is_no_benchmark_run_is_named(tmp_path, capsys):
    with pytest.raises(SystemExit):
        before_after.parse_args(["--before", str(tmp_path), "--after", str(tmp_path)])
    assert "not a benchmark output folder" in capsys.readouterr().err


def test_a_copy_with_the_scenarios_at_the_top_reads_as_the_run(tmp_path):
    run, copy = tmp_path / "run", tmp_path / "copy"
    write(run, "wind4", [row("t000", 0.3)])
    (copy / "wind4").mkdir(parents=True)
    (copy / "wind4" / "trials.jsonl").write_text((run / "scenarios" / "wind4" / "trials.jsonl").read_text())
    result = before_after.main(before_after.parse_args(["--before", str(copy), "--after", str(run),
                                                        "--out", str(tmp_path / "o")]))
    assert result["wind4"]["n"] == 1 and result["wind4"]["wilcoxon_p"] == 1.0


def test_expert_cpu_seconds_and_the_before_runs_intervals(tmp_path, capsys):
    before, after = tmp_path / "before", tmp_path / "after"

    def cpu_row(trial, error, far, near, success=True):
        return {**row(trial, error, success=success), "expert_cpu_s": {"far": far, "near": near}}

    write(before, "nominal", [cpu_row(f"t{i:03d}", 0.05 + 0.01 * i, 30.0, 10.0) for i in range(10)])
    write(after, "nominal", [cpu_row(f"t{i:03d}", 0.05 + 0.01 * (9 - i), 10.0, 10.0) for i in range(10)])
    write(before, "night", [cpu_row(f"t{i:03d}", 0.1, 20.0, 20.0) for i in range(10)])
    write(after, "night", [cpu_row(f"t{i:03d}", 14.0, 20.0, 20.0, success=False) for i in range(10)])
    result = before_after.main(before_after.parse_args(["--before", str(before), "--after", str(after)]))
    assert result["nominal"]["before"]["expert_cpu_s"] == 40.0 and result["nominal"]["after"]["expert_cpu_s"] == 20.0
    assert result["nominal"]["inside_before_ci95"]  # the same errors in another order: inside both intervals
    assert not result["night"]["inside_before_ci95"]  # 0 of 10 landed where 10 of 10 did
    # 800 -> 600 CPU seconds over the 20 paired landings
    assert before_after.cpu_change_pct(result) == pytest.approx(-25.0)
    out = capsys.readouterr().out
    assert out.rstrip().splitlines()[-1] == "within_ci=1/2 expert_cpu_change_pct=-25.0"
    assert "| yes | 40.00 / 20.00 |" in out and "| no: worse | 40.00 / 40.00 |" in out


def test_outside_the_before_runs_intervals_says_on_which_side(tmp_path):
    before, after = tmp_path / "before", tmp_path / "after"
    write(before, "twin", [row(f"t{i:03d}", 0.1 if i < 5 else 20.0, success=i < 5) for i in range(10)])
    write(after, "twin", [row(f"t{i:03d}", 0.1) for i in range(10)])  # every landing where half landed
    result = before_after.main(before_after.parse_args(["--before", str(before), "--after", str(after)]))
    assert not result["twin"]["inside_before_ci95"] and before_after.outside_side(result["twin"]) == "no: better"
    swapped = before_after.main(before_after.parse_args(["--before", str(after), "--after", str(before),
                                                         "--out", str(tmp_path / "o")]))
    assert before_after.outside_side(swapped["twin"]) == "no: worse"


def test_rows_without_cpu_seconds_give_no_change():
    rows = [row("t000", 0.1)]
    side = before_after._side(rows)
    assert side["expert_cpu_s"] is None
    assert before_after.cpu_change_pct({"s": {"n": 1, "before": side, "after": side}}) is None
