"""Benchmark suites (experiments.landing.suite) and their statistics (experiments.analysis.robustness)."""
from __future__ import annotations

import pytest

from experiments.analysis.robustness import model_numbers, scenario_numbers, wilson_ci
from experiments.landing.suite import SuiteError, load_suite, parse_suite


def test_a_scenario_becomes_the_trials_options_it_names():
    s = parse_suite({"trials": 3, "seed": 4, "models": ["dual", "dual:tracked"],
                     "scenarios": {"nominal": {"models": ["dual", "near"]}, "wind8": {"wind": 8, "gust": 2.0},
                                   "high": {"z0": "120,150", "trials": 2}}})
    cities = ["--scene-seeds", "0,9999"]  # by default each trial draws a city no expert trained on
    assert s.scenarios["nominal"].argv() == ["--models", "dual,near", "--trials", "3", "--seed", "4", *cities]
    assert s.scenarios["wind8"].argv() == ["--models", "dual,dual:tracked=dual:tracked", "--trials", "3", "--seed",
                                           "4", *cities, "--wind", "8", "--gust", "2"]
    assert s.scenarios["high"].argv()[3] == "2" and s.scenarios["high"].argv()[-2:] == ["--z0", "120,150"]
    one_city = parse_suite({"scenarios": {"x": {"scene_seed": 5}}}).scenarios["x"].argv()
    assert "--scene-seeds" not in one_city and one_city[-2:] == ["--scene-seed", "5"]
    assert s.models() == ["dual", "near", "dual:tracked"]


@pytest.mark.parametrize("data, phrase", [
    ({"scenarios": {"x": {"wind": -1}}}, "scenario 'x', key 'wind'"),
    ({"scenarios": {"x": {"windy": 1}}}, "unknown key(s) ['windy']"),
    ({"scenarios": {"x": {"weather": "snow"}}}, "key 'weather'"),
    ({"scenarios": {"x": {"models": ["dual:nogate"]}}}, "bad configuration"),
    ({"scenarios": {"x": {"trials": 0}}}, "trials: expected a positive integer"),
    ({"scenarios": {"a b": {}}}, "names a folder"),
    ({"scenarios": {}}, "non-empty mapping"),
    ({"scenario": {"x": {}}}, "unknown top-level key(s) ['scenario']"),
    ({"seed": -1, "scenarios": {"x": {}}}, "seed: expected a non-negative integer"),
    ({"models": ["dual", "dual"], "scenarios": {"x": {}}}, "models named twice"),
])
def test_bad_suites_are_refused_before_anything_flies_naming_scenario_and_key(data, phrase):
    with pytest.raises(SuiteError) as e:
        parse_suite(data)
    assert phrase in str(e.value) and "\n" not in str(e.value)


def test_a_suite_file_that_is_not_yaml_or_missing_is_one_line(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("scenarios: {x: [\n")
    for path, phrase in ((bad, "not YAML"), (tmp_path / "none.yaml", "cannot read")):
        with pytest.raises(SuiteError, match=phrase):
            load_suite(path)


def test_wilson_interval_matches_known_values():
    assert wilson_ci(10, 10) == pytest.approx([0.7225, 1.0], abs=1e-4)
    assert wilson_ci(0, 10) == pytest.approx([0.0, 0.2775], abs=1e-4)
    assert wilson_ci(5, 10) == pytest.approx([0.2366, 0.7634], abs=1e-4)
    assert wilson_ci(0, 0) == [0.0, 1.0]


def _row(trial, model, outcome, error, success=None, t=30.0):
    return {"trial": trial, "model": model, "outcome": outcome, "error_m": error, "sim_time_s": t,
            "success": outcome == "touchdown" if success is None else success}


def test_model_numbers_count_failures_by_kind_and_apply_the_paper_rule():
    rows = [_row("t0", "dual", "touchdown", 0.2, t=40.0), _row("t1", "dual", "touchdown", 0.4, t=50.0),
            _row("t2", "dual", "abort", 3.0), _row("t3", "dual", "decoy_landing", 55.0),
            _row("t4", "dual", "hang", None), _row("t5", "dual", "crash", 1.0)]
    n = model_numbers(rows)
    assert n["n"] == 6 and n["success_rate"] == pytest.approx(2 / 6)
    assert n["mean_error_m"] == pytest.approx((0.2 + 0.4 + 10 + 55 + 10 + 10) / 6)
    assert n["mean_success_error_m"] == pytest.approx(0.3) and n["max_error_m"] == 55.0
    assert (n["aborts"], n["timeouts"], n["crashes"], n["decoy_landings"]) == (1, 1, 1, 1)
    assert n["mean_time_to_land_s"] == pytest.approx(45.0)


def test_scenario_numbers_test_each_model_against_dual_by_trial():
    rows = [_row(f"t{i}", "dual", "touchdown", 0.1) for i in range(10)]
    rows += [_row(f"t{i}", "far", "abort", 2.0) for i in range(10)]
    got = scenario_numbers(rows, ["dual", "far"])
    assert got["wilcoxon_vs_dual"] == {"far": pytest.approx(0.001953125)}
    assert got["models"]["far"]["success_rate"] == 0.0


def test_scene_seeds_give_each_trial_its_city_and_leave_every_other_draw_as_it_was():
    from experiments.landing.trials import draw_starts

    args = (40, 7, [-95.0, -65.0], [60.0, 90.0], [70.0, 80.0, 90.0, 110.0])
    plain, cities = draw_starts(*args), draw_starts(*args, scene_seeds=[100, 140])
    assert [{k: v for k, v in s.items() if k != "scene_seed"} for s in cities] == plain
    seeds = [s["scene_seed"] for s in cities]
    assert all(100 <= c <= 140 for c in seeds) and len(set(seeds)) > 10
    assert seeds == [s["scene_seed"] for s in draw_starts(*args, scene_seeds=[100, 140])]  # the seed fixes them
    assert "scene_seed" not in plain[0]


def test_scene_seeds_outside_the_trial_cities_are_refused(capsys):
    from experiments.landing.trials import parse_args

    for text in ("5,20000", "9,3", "a,b", "7"):
        with pytest.raises(SystemExit):
            parse_args(["--scene-seeds", text])
        assert "--scene-seeds" in capsys.readouterr().err
    assert parse_args(["--scene-seeds", "0,9999"]).scene_seeds == [0, 9999]


def test_occlusion_draws_each_trials_share_from_its_own_stream():
    from experiments.landing.trials import draw_starts, parse_args

    args = (30, 2, [-95.0, -65.0], [60.0, 90.0], [70.0, 110.0])
    plain, covered = draw_starts(*args), draw_starts(*args, occlusion=[0.1, 0.3])
    assert [{k: v for k, v in s.items() if k != "occlusion"} for s in covered] == plain
    shares = [s["occlusion"] for s in covered]
    assert all(0.1 <= v <= 0.3 for v in shares) and max(shares) - min(shares) > 0.1
    assert parse_args(["--occlusion"]).occlusion == [0.1, 0.3]  # the 10-30 %
    assert parse_args(["--occlusion", "0.2"]).occlusion == [0.2, 0.2]
    assert parse_args([]).occlusion is None


def test_the_world_options_reach_the_sims_reset_request():
    from experiments.landing.trials import draw_starts, parse_args, request

    a = parse_args(["--twin-pad", "--occlusion", "0.15,0.25", "--pad-style", "hospital", "--frame-drop", "0.2",
                    "--camera-latency-ms", "150", "--clock", "realtime", "--camera-hz", "20"])
    start = draw_starts(1, 0, a.x0, a.y0, a.z0, occlusion=a.occlusion)[0]
    req = request(a, start)
    assert (req.twin_pad, req.pad_style, req.frame_drop, req.camera_latency_ms, req.mode, req.camera_hz) == \
        (True, "hospital", 0.2, 150.0, "realtime", 20.0)
    assert 0.15 <= req.occlusion <= 0.25
    plain = request(parse_args([]), draw_starts(1, 0, a.x0, a.y0, a.z0)[0])
    assert (plain.twin_pad, plain.pad_style, plain.occlusion, plain.frame_drop, plain.camera_latency_ms,
            plain.mode, plain.camera_hz) == (False, "", 0.0, 0.0, 0.0, "lockstep", 10.0)


def test_without_world_options_the_run_record_is_the_papers():
    from experiments.landing.trials import config_of, parse_args

    a = parse_args([])
    assert not {"pad_style", "twin_pad", "occlusion", "frame_drop", "camera_latency_ms"} & set(config_of(a, a.models_cfg))
    b = parse_args(["--twin-pad", "--frame-drop", "0.5"])
    assert config_of(b, b.models_cfg)["twin_pad"] is True and config_of(b, b.models_cfg)["frame_drop"] == 0.5


def test_the_run_record_holds_the_precision_this_cpu_runs_not_the_one_asked():
    from pathlib import Path

    from detector.backends import OpenVinoNet
    from experiments.landing.trials import parse_args, run_record

    a = parse_args([])
    record = run_record(a, a.models_cfg)
    root = Path(__file__).resolve().parents[2]
    for name in ("near_expert", "far_expert"):
        asked = record["experts"][name]
        assert asked["backend"] == "openvino"  # compose.yaml's default
        net = OpenVinoNet(root / "weights" / f"{name.split('_')[0]}.onnx", precision="bf16")
        assert asked["precision"] == net.precision  # bf16 on a CPU with it, f32 on one without


def test_the_gated_schedule_reaches_every_stack_and_the_run_record():
    from experiments.landing.trials import config_of, parse_args, schedule_env

    a = parse_args([])
    assert schedule_env(a) == {} and "schedule" not in config_of(a, a.models_cfg)  # the paper: fusion's default
    g = parse_args(["--schedule", "gated"])
    assert schedule_env(g) == {"FUSION_SCHEDULE": "gated"} and config_of(g, g.models_cfg)["schedule"] == "gated"
    assert "schedule_rule" not in config_of(g, g.models_cfg)  # the judged rule: run.json as before, resumable
    r = parse_args(["--schedule", "gated", "--schedule-rule", "size"])
    assert schedule_env(r) == {"FUSION_SCHEDULE": "gated", "FUSION_SCHEDULE_RULE": "size"}
    assert config_of(r, r.models_cfg)["schedule_rule"] == "size"
    assert schedule_env(parse_args(["--schedule-rule", "size"])) == {}  # the paper's schedule has no rule
    m = parse_args(["--schedule", "gated", "--schedule-ambiguous-both"])
    assert schedule_env(m) == {"FUSION_SCHEDULE": "gated", "FUSION_SCHEDULE_AMBIGUOUS_BOTH": "true"}
    assert config_of(m, m.models_cfg)["schedule_ambiguous_both"] is True
    assert "schedule_ambiguous_both" not in config_of(g, g.models_cfg)


def test_the_window_reaches_fusion_the_far_expert_alone_and_the_run_record():
    from experiments.landing.trials import (FAR_WINDOW_INPUT, config_of, parse_args, schedule_env,
                                            schedule_service_env)

    w = parse_args(["--schedule", "gated", "--schedule-window"])
    assert schedule_env(w) == {"FUSION_SCHEDULE": "gated", "FUSION_SCHEDULE_WINDOW": "true"}
    assert schedule_service_env(w) == {"far_expert": {"EXPERT_WINDOW_INPUT": str(FAR_WINDOW_INPUT)}}
    assert config_of(w, w.models_cfg)["schedule_window"] is True
    g = parse_args(["--schedule", "gated"])
    assert schedule_service_env(g) == {} and "schedule_window" not in config_of(g, g.models_cfg)
    assert schedule_service_env(parse_args(["--schedule-window"])) == {}  # the paper's schedule reads it all


@pytest.mark.parametrize("argv, option", [
    (["--occlusion", "0.6"], "--occlusion"), (["--occlusion", "0.3,0.1"], "--occlusion"),
    (["--frame-drop", "1.5"], "--frame-drop"), (["--frame-drop", "nan"], "--frame-drop"),
    (["--camera-latency-ms", "-5"], "--camera-latency-ms"), (["--camera-hz", "0"], "--camera-hz"),
    (["--clock", "fast"], "--clock"), (["--pad-style", "star"], "--pad-style"), (["--schedule", "some"], "--schedule"),
])
def test_bad_world_options_are_one_line_naming_the_option(argv, option, capsys):
    from experiments.landing.trials import parse_args

    with pytest.raises(SystemExit):
        parse_args(argv)
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert option in err


def test_a_model_string_is_a_valid_namespace_and_file_name():
    from common.keys import validate_namespace
    from experiments.landing.trials import slug

    for name in ("dual", "dual:tracked", "dual:confidence", "x=dual:tracked:kalman"):
        validate_namespace(f"trials/{slug(name)}/w0")
        assert "/" not in slug(name) and ":" not in slug(name)


def test_the_pad_prior_is_the_pad_plus_an_error_drawn_per_trial():
    from experiments.landing.trials import draw_starts, pad_prior, parse_args

    a = parse_args(["--pad-prior-sigma-m", "5", "--trials", "40", "--scene-seed", "3"])
    starts = draw_starts(40, 0, a.x0, a.y0, a.z0, prior_sigma_m=5.0)
    plain = draw_starts(40, 0, a.x0, a.y0, a.z0)
    assert [{k: v for k, v in s.items() if k != "prior_error_m"} for s in starts] == plain  # nothing else moves
    import numpy as np

    errors = np.array([s["prior_error_m"] for s in starts])
    assert 3.0 < errors.std() < 7.0 and abs(errors.mean()) < 2.5
    p = pad_prior(a, starts[0])
    assert (p.trial, p.sigma_m) == ("t000", 5.0)
    assert (p.x, p.y) == pytest.approx((a.helipad[0] + errors[0, 0], a.helipad[1] + errors[0, 1]))
    assert 5.0 < p.z < 40.0  # the pad's roof in city 3
    assert pad_prior(parse_args([]), plain[0]) is None


# Each suite flown beside another and paired with it: (the other, the only settings that differ).
DERIVED_SUITES = {
    "schedule_both": ("schedule", {"schedule": "both"}),  # the paper's schedule
    "schedule_size": ("schedule", {"schedule_rule": "size"}),  # the gated rule by the box's size alone
    "schedule_size_ambiguous": ("schedule_size", {"schedule_ambiguous_both": True}),  # both after several boxes
    "schedule_window": ("schedule", {"schedule_window": True}),  # the far expert in a window
}


@pytest.mark.parametrize("name", ["standard", "quick", "gating", "schedule", *DERIVED_SUITES])
def test_the_shipped_suites_load_and_pair_their_trials_with_the_standard_table(name):
    from pathlib import Path

    from experiments.landing.suite import load_suite

    suites = Path(__file__).resolve().parents[2] / "experiments" / "suites"
    suite = load_suite(suites / f"{name}.yaml")
    assert suite.scenarios and all(sc.trials >= 1 and sc.models for sc in suite.scenarios.values())
    if name == "gating":  # the same seed and settings as the standard scenarios of the same name
        standard = load_suite(suites / "standard.yaml")
        for sc_name, sc in suite.scenarios.items():
            mine = {k: v for k, v in sc.settings.items() if k != "pad_prior_sigma_m"}
            assert sc.seed == standard.scenarios[sc_name].seed and mine == standard.scenarios[sc_name].settings
        assert "dual:oracle" in suite.models() and "dual:prior" in suite.models()
    if name == "schedule":  # the gating suite's trials, the paper's dual, only the schedule differs
        gating = load_suite(suites / "gating.yaml")
        assert suite.scenarios.keys() == gating.scenarios.keys() and suite.models() == ["dual"]
        for sc_name, sc in suite.scenarios.items():
            mine = {k: v for k, v in sc.settings.items() if k != "schedule"}
            assert sc.settings["schedule"] == "gated" and sc.seed == gating.scenarios[sc_name].seed
            assert mine == gating.scenarios[sc_name].settings and sc.trials == gating.scenarios[sc_name].trials
    if name in DERIVED_SUITES:  # the other suite's trials and order; only the named settings differ
        base_name, delta = DERIVED_SUITES[name]
        base = load_suite(suites / f"{base_name}.yaml")
        assert list(suite.scenarios) == list(base.scenarios) and suite.models() == base.models()
        for sc_name, sc in suite.scenarios.items():
            other = base.scenarios[sc_name]
            assert sc.seed == other.seed and sc.trials == other.trials
            assert sc.settings == {**other.settings, **delta} and sc.settings != other.settings
