"""The benchmark runner's plan, run record and report, without flying (experiments.landing.benchmark,
experiments.analysis.benchmark_report); tests/live/test_benchmark.py flies it."""
from __future__ import annotations

import gzip
import json
import time
from pathlib import Path

import pytest

from experiments.analysis import benchmark_report, gating_report, robustness
from experiments.landing import benchmark
from experiments.landing.suite import parse_suite

SUITE = {"trials": 4, "models": ["dual", "dual:tracked"],
         "scenarios": {"nominal": {"models": ["dual", "near", "dual:tracked"]}, "night": {"weather": "night"},
                       "rt": {"clock": "realtime"}}}


def write_suite(tmp_path: Path, data=SUITE) -> Path:
    import yaml

    path = tmp_path / "suite.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_trials_and_models_options_narrow_the_plan(tmp_path):
    suite = parse_suite(SUITE)
    full = benchmark.plan(suite, None, None)
    assert [(sc.name, sc.models, sc.trials) for sc in full] == [
        ("nominal", ("dual", "near", "dual:tracked"), 4), ("night", ("dual", "dual:tracked"), 4),
        ("rt", ("dual", "dual:tracked"), 4)]
    near = benchmark.plan(suite, 2, "near")
    assert [(sc.name, sc.models, sc.trials) for sc in near] == [("nominal", ("near",), 2)]
    assert [(sc.name, sc.models) for sc in benchmark.plan(suite, None, "dual", "night,nominal")] == [
        ("nominal", ("dual",)), ("night", ("dual",))]  # the suite's order; the same trials as the full plan's
    rt = next(sc for sc in full if sc.name == "rt")
    argv = benchmark.scenario_argv(rt, tmp_path / "rt", parallel=4)
    assert argv[argv.index("--parallel") + 1] == "1"  # real time: one vehicle at a time
    assert "--resume" not in argv


@pytest.mark.parametrize("argv, phrase", [
    (["--models", "dual:oracle"], "--models"), (["--trials", "0"], "--trials"), (["--parallel", "x"], "--parallel"),
    (["--scenarios", "nominal,wind99"], "--scenarios"), (["--scenarios", ","], "--scenarios")])
def test_bad_options_are_one_line_naming_the_option(tmp_path, argv, phrase, capsys):
    with pytest.raises(SystemExit):
        benchmark.parse_args(["--suite", str(write_suite(tmp_path)), "--out", str(tmp_path / "o"), *argv])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert phrase in err


def test_a_bad_suite_is_refused_before_anything_flies(tmp_path, capsys):
    path = write_suite(tmp_path, {"scenarios": {"x": {"wind": -3}}})
    with pytest.raises(SystemExit):
        benchmark.parse_args(["--suite", str(path), "--out", str(tmp_path / "o")])
    assert "scenario 'x', key 'wind'" in capsys.readouterr().err


def test_the_run_record_refuses_another_plan_and_keeps_the_sessions(tmp_path, monkeypatch):
    monkeypatch.setattr(benchmark, "_commit", lambda: "c0ffee")  # git runs only in the live lane
    path = write_suite(tmp_path)
    out = tmp_path / "o"
    a = benchmark.parse_args(["--suite", str(path), "--out", str(out)])
    benchmark.open_run(a)
    with pytest.raises(SystemExit, match="--resume"):
        benchmark.open_run(a)  # a run is there, and no --resume
    again = benchmark.parse_args(["--suite", str(path), "--out", str(out), "--resume"])
    sessions = benchmark.open_run(again)["sessions"]
    assert len(sessions) == 2 and sessions[-1]["commit"] == "c0ffee"
    other = benchmark.parse_args(["--suite", str(path), "--out", str(out), "--resume", "--trials", "2"])
    with pytest.raises(SystemExit, match="scenario night"):
        benchmark.open_run(other)


def test_the_session_entry_is_kept_current_while_a_scenario_flies(tmp_path, monkeypatch):
    monkeypatch.setattr(benchmark, "_commit", lambda: "c0ffee")
    out = tmp_path / "o"
    a = benchmark.parse_args(["--suite", str(write_suite(tmp_path)), "--out", str(out)])
    record = benchmark.open_run(a)
    nominal = out / "scenarios" / "nominal"
    nominal.mkdir(parents=True)
    with benchmark.SessionClock(a, record, every_s=0.05):
        (nominal / "trials.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows("dual", ["touchdown"] * 3,
                                                                                          [0.1] * 3)))
        deadline = time.monotonic() + 10
        while json.loads((out / "run.json").read_text())["sessions"][-1]["trials_flown"] < 3:
            assert time.monotonic() < deadline, "run.json not brought up to date while the scenario flies"
            time.sleep(0.02)
    session = json.loads((out / "run.json").read_text())["sessions"][-1]
    assert session["trials_flown"] == 3 and session["wall_time_s"] > 0


def rows(model, outcomes, errors):
    return [{"trial": f"t{i:03d}", "model": model, "outcome": o, "success": o == "touchdown", "error_m": e,
             "sim_time_s": 40.0, "z0": 80.0, "scene_seed": i, "reason": f"why {i}"}
            for i, (o, e) in enumerate(zip(outcomes, errors))]


def test_the_report_names_the_goal_and_what_breaks(tmp_path):
    nominal = rows("dual", ["touchdown"] * 4, [0.1, 0.2, 0.1, 0.1])
    night = rows("dual", ["touchdown", "abort", "abort", "touchdown"], [0.2, 14.0, 3.0, 0.1])
    twin = rows("dual", ["decoy_landing", "touchdown", "touchdown", "touchdown"], [45.0, 0.1, 0.1, 0.2])
    diag = tmp_path / "scenarios" / "night" / "diagnosis"
    diag.mkdir(parents=True)
    (diag / "dual_t001.json").write_text(json.dumps({"hit": 10, "wrong_pick": 0, "miss": 60, "out_of_view": 0}))
    res = {"suite": "s.yaml", "wall_time_s": 7200.0, "sessions": 2, "failure_penalty_m": 10.0, "scenarios": {}}
    for name, rs, settings in (("nominal", nominal, {}), ("night", night, {"weather": "night"}),
                               ("twin", twin, {"twin_pad": True})):
        nums = robustness.scenario_numbers(rs, ["dual"])
        robustness.add_causes(nums, rs, tmp_path / "scenarios" / name, settings)
        res["scenarios"][name] = {"settings": settings, "models": nums["models"]}
    assert res["scenarios"]["night"]["models"]["dual"]["failure_causes"] == {"detector": 1, "unknown": 1}
    (diag / "dual_t002.json.gz").write_bytes(gzip.compress(json.dumps(  # a kept copy's file, gzipped
        {"hit": 10, "wrong_pick": 50, "miss": 5, "out_of_view": 0}).encode()))
    assert robustness.failure_cause(night[2], diag.parent, {"weather": "night"}) == "gate"
    benchmark_report.write(tmp_path, res, {"nominal": nominal, "night": night, "twin": twin})
    report = (tmp_path / "report.md").read_text()
    assert "| night | 50 % | 0.15 | 0 | NOT met |" in report
    assert "| nominal | 100 % | 0.12 | 0 | met |" in report
    assert "| twin | 75 % | 0.13 | 1 | met (excused from 95 %) |" in report
    assert "**night**: 2 of 4 failed (1 detector miss, 1 unknown)" in report
    assert report.index("t001 (z0 80 m, city 1): abort, 14.0 m off: why 1") < report.index("t002")  # worst first
    assert "2.0 h of wall time over 2 session(s)" in report
    assert (tmp_path / "heatmap.png").read_bytes()[:4] == b"\x89PNG"


def gate_rows(model, errors, agreement):
    out = rows(model, ["touchdown" if e < 10 else "abort" for e in errors], errors)
    for r in out:
        r.update(gate_agreement=agreement, gate_regret_px=round(1.0 - agreement, 3))
    return out


def test_the_gates_section_says_who_beats_the_paper_and_checks_the_targets():
    paper = [0.4, 0.5, 0.6, 0.5, 0.7, 0.4, 0.6, 0.5]
    scen = {"twin": ({"twin_pad": True}, {"dual": paper, "dual:prior": [e - 0.3 for e in paper],
                                          "dual:uncertainty": [e + 0.4 for e in paper],
                                          "dual:oracle": [0.1] * 8}),
            "night": ({"weather": "night"}, {"dual": [12.0] * 8, "dual:prior": [12.0] * 8,
                                             "dual:uncertainty": [12.0] * 8, "dual:oracle": [12.0] * 8})}
    res = {"scenarios": {}}
    for name, (settings, by_model) in scen.items():
        rs = [r for m, errs in by_model.items() for r in gate_rows(m, errs, 0.9 if m == "dual:prior" else 0.5)]
        nums = robustness.scenario_numbers(rs, list(by_model))
        res["scenarios"][name] = {"settings": settings, **nums}
    twin = res["scenarios"]["twin"]
    assert twin["models"]["dual:prior"]["gate_agreement"] == 0.9  # the frame-level means reach results.json
    assert gating_report.verdict(twin, "dual:prior") == "better"
    assert gating_report.verdict(twin, "dual:uncertainty") == "worse"
    assert gating_report.verdict(res["scenarios"]["night"], "dual:prior") == "same"  # all failed alike: p = 1
    models = ["dual", "dual:prior", "dual:uncertainty", "dual:oracle"]
    assert gating_report.best_deployable(res, models) == "dual:prior"
    text = "\n".join(gating_report.lines(res, models))
    assert "(night or rain, twin pad): NOT met; wins: twin pad: twin (dual:prior)" in text  # night won nowhere
    assert "significantly worse: twin (dual:uncertainty)" in text
    assert "- The bound: `dual:oracle` beats the paper's gate (p < 0.05) in twin pad (night or rain: night p 1.000 | " \
           "twin pad: twin p 0.008, better)." in text  # the night was lost by every gate, the oracle too
    assert "`dual:prior` lands on the right pad in >= 95% of twin-pad trials: 8/8, met." in text
    assert ("`dual:prior`, is within 25% of the oracle's mean error in every scenario: "
            "NOT met: twin (0.23 against 0.10 m)") in text
    assert "| twin | 0.90 / 0.1 |" not in text and "0.90 / 0.1" in text  # the prior's agreement / regret column
    assert "with 8 paired trials" in text and "only if it lands at least 6 of them" in text


def test_the_fewest_decisive_wins_are_those_of_an_exact_sign_test():
    # two-sided: 2 * 0.5**k; 5 wins give 0.0625, 6 give 0.031
    assert gating_report.fewest_decisive_wins(10) == 6
    assert gating_report.fewest_decisive_wins(5) is None  # even 5 of 5 give 0.0625
    assert gating_report.fewest_decisive_wins(10, alpha=0.01) == 8  # 2 / 256 = 0.0078


def test_report_only_rebuilds_the_outputs_from_out_without_a_session(tmp_path, monkeypatch):
    monkeypatch.setattr(benchmark, "_commit", lambda: "c0ffee")
    out = tmp_path / "o"
    args = ["--suite", str(write_suite(tmp_path)), "--out", str(out)]
    with pytest.raises(SystemExit, match="run.json not found"):
        benchmark.main(benchmark.parse_args([*args, "--report-only"]))
    benchmark.open_run(benchmark.parse_args(args))
    nominal = out / "scenarios" / "nominal"
    nominal.mkdir(parents=True)
    (nominal / "trials.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows("dual", ["touchdown"] * 2,
                                                                                      [0.1, 0.3])))
    before = (out / "run.json").read_text()
    res = benchmark.main(benchmark.parse_args([*args, "--report-only"]))
    assert res["scenarios"]["nominal"]["models"]["dual"]["n"] == 2
    assert (out / "report.md").is_file() and (out / "run.json").read_text() == before  # no session added
    with pytest.raises(SystemExit, match="scenario"):
        benchmark.main(benchmark.parse_args([*args, "--report-only", "--trials", "2"]))
