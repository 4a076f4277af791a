"""The benchmark runner's plan, run record and report, without flying (experiments.landing.benchmark,
experiments.analysis.benchmark_report); tests/live/test_benchmark.py flies it."""
from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from experiments.analysis import benchmark_report, robustness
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
    benchmark_report.write(tmp_path, res, {"nominal": nominal, "night": night, "twin": twin})
    report = (tmp_path / "report.md").read_text()
    assert "| night | 50 % | 0.15 | 0 | NOT met |" in report
    assert "| nominal | 100 % | 0.12 | 0 | met |" in report
    assert "| twin | 75 % | 0.13 | 1 | met (excused from 95 %) |" in report
    assert "**night**: 2 of 4 failed (1 detector miss, 1 unknown)" in report
    assert report.index("t001 (z0 80 m, city 1): abort, 14.0 m off: why 1") < report.index("t002")  # worst first
    assert "2.0 h of wall time over 2 session(s)" in report
    assert (tmp_path / "heatmap.png").read_bytes()[:4] == b"\x89PNG"
