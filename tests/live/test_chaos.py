"""experiments.chaos on a real stack: a service SIGKILLed mid-landing is restarted by the supervisor, the trial
ends with a named outcome (never a hang), and its row is on disk; --resume flies nothing twice."""
from __future__ import annotations

import json

import pytest

from experiments.landing import chaos


def test_a_killed_service_ends_in_a_named_outcome_and_no_row_is_lost(tmp_path, capsys):
    out = tmp_path / "chaos"
    # seed 39 at 40 m: a start 1.2 m from the pad, 20 m above its roof (city 9359), a 20-25 s landing
    argv = ["--trials", "1", "--seed", "39", "--z0", "40", "--out", str(out), "--services", "fusion",
            "--kill-at-s", "3,4", "--time-limit-s", "120"]
    counts = chaos.main(argv)
    assert counts["hangs"] == 0 and counts["lost_rows"] == 0 and counts["landed"] + counts["failed_safe"] == 1
    (row,) = [json.loads(line) for line in (out / "trials.jsonl").read_text().splitlines()]
    assert row["kill"]["service"] == "fusion" and row["kill"]["done"] and row["kill"]["wall_s"] > 0
    assert 3.0 <= row["kill"]["at_s"] <= 4.0 and row["outcome"] != "hang" and row["reason"] and row["z0"] == 40.0
    assert all(e["t"] >= row["kill"]["at_s"] for e in row["events"] if e["kind"] == "cmd_timeout")  # a flight moment
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last == " ".join(f"{k}={v}" for k, v in counts.items()) and last.startswith("landed=")
    assert chaos.main([*argv, "--resume"]) == counts  # nothing flown again, nothing counted twice
    assert len((out / "trials.jsonl").read_text().splitlines()) == 1


def test_a_trial_that_lands_before_its_moment_says_it_was_not_killed(tmp_path, capsys):
    argv = ["--trials", "1", "--seed", "39", "--z0", "40", "--out", str(tmp_path), "--services", "controller",
            "--kill-at-s", "140,141", "--time-limit-s", "120"]  # after the 120 s limit: never reached
    counts = chaos.main(argv)
    (row,) = [json.loads(line) for line in (tmp_path / "trials.jsonl").read_text().splitlines()]
    assert row["kill"]["done"] is False and "wall_s" not in row["kill"] and counts["hangs"] == 0
    assert "controller not killed (the trial ended before 14" in capsys.readouterr().out


def test_the_sim_is_never_a_victim(capsys):
    with pytest.raises(SystemExit):
        chaos.parse_args(["--trials", "1", "--seed", "0", "--services", "sim"])
    assert "the sim is never killed" in capsys.readouterr().err


def test_each_trial_draws_its_own_city_victim_and_moment():
    p = chaos.plan(8, 5, chaos.VICTIMS, (2.0, 40.0))
    assert len({s["scene_seed"] for s in p}) > 4 and len({s["kill"]["service"] for s in p}) > 1
    assert all(2.0 <= s["kill"]["at_s"] <= 40.0 for s in p)
    assert chaos.plan(8, 5, chaos.VICTIMS, (2.0, 40.0)) == p  # seeded
    assert {s["z"] for s in p} == set(chaos.PAPER["z0"])  # the paper's altitudes unless --z0 says others
    assert {s["z"] for s in chaos.plan(8, 5, chaos.VICTIMS, (2.0, 40.0), (40.0, 50.0))} == {40.0, 50.0}
