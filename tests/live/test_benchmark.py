"""The benchmark runner end to end, as a user runs it: ``python -m experiments.benchmark``.

- ``experiments/suites/quick.yaml`` (one trial per scenario: ``--trials 1``) on real stacks:
  results.json holds every scenario and model with the issue's keys, agreeing with
  the scenarios' trials.jsonl; report.md and heatmap.png are written; each trial
  has its diagnosis against the sim's truth;
- ``--resume`` after a ``kill -9`` in the middle of a scenario gives the numbers of
  the uninterrupted run. To keep the test short the resumed run starts from a copy
  of the uninterrupted one without its last scenario (what a run killed there
  would have on disk), and is killed while flying that scenario.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from experiments.analysis import robustness, stats
from tests.conftest import ROOT
from tests.live.test_trials import _tail, harness_env, kill_tagged, lines, tagged_pids

QUICK = ROOT / "experiments" / "suites" / "quick.yaml"
SCENARIOS = ("nominal", "wind8", "drop20", "twin")
RUN_S = 900.0  # wall bound on the quick suite at one trial per scenario (four stacks, four landings)
KEYS = ("n", "success_rate", "success_ci95", "mean_error_m", "median_error_m", "p95_error_m", "max_error_m",
        "decoy_landings", "aborts", "timeouts", "crashes", "mean_time_to_land_s", "mean_success_error_m")


@pytest.fixture
def tag():
    """Marks this test's processes (the benchmark's and its stacks'); whatever is left is stopped after."""
    t = uuid.uuid4().hex
    yield t
    kill_tagged(t)


def bench(out: Path, tag: str, log: Path, *extra: str, timeout_s: float = RUN_S) -> subprocess.CompletedProcess:
    with open(log, "ab") as f:
        return subprocess.run([sys.executable, "-m", "experiments.benchmark", "--suite", str(QUICK), "--out", str(out),
                               "--trials", "1", *extra], cwd=ROOT, env=harness_env(tag), stdin=subprocess.DEVNULL,
                              stdout=f, stderr=subprocess.STDOUT, timeout=timeout_s, start_new_session=True)


@pytest.fixture(scope="module")
def whole(tmp_path_factory):
    """The quick suite flown uninterrupted: its output folder."""
    t = uuid.uuid4().hex
    base = tmp_path_factory.mktemp("bench")
    out, log = base / "whole", base / "whole.log"
    try:
        r = bench(out, t, log)
    finally:
        kill_tagged(t)
    assert r.returncode == 0, f"benchmark exited {r.returncode}:\n{_tail(log)}"
    return out


def numbers(out: Path) -> dict:
    res = json.loads((out / "results.json").read_text())
    return {name: {k: v for k, v in sc.items()} for name, sc in res["scenarios"].items()}


def test_the_quick_suite_runs_end_to_end(whole):
    res = json.loads((whole / "results.json").read_text())
    assert list(res["scenarios"]) == list(SCENARIOS) and res["wall_time_s"] > 0
    for name in SCENARIOS:
        sc = res["scenarios"][name]
        rows = stats.load_rows(whole / "scenarios" / name / "trials.jsonl")
        assert len(rows) == 1 and rows[0]["model"] == "dual"
        got = sc["models"]["dual"]
        assert set(KEYS) <= set(got), f"{name}: missing {set(KEYS) - set(got)}"
        expected = robustness.model_numbers(rows)
        assert {k: got[k] for k in expected} == json.loads(json.dumps(expected)), f"{name}: numbers differ from rows"
        assert sc["settings"]["trials"] == 1 and sc["settings"]["scene_seeds"] == "0,9999"
        diag = json.loads((whole / "scenarios" / name / "diagnosis" / f"dual_{rows[0]['trial']}.json").read_text())
        assert len(diag["frames"]) > 50, f"{name}: no truth reached the harness"
        if rows[0]["success"]:
            assert diag["hit"] > 0.5 * len(diag["frames"]), f"{name}: a landing that tracked nothing? {diag}"
            assert rows[0]["gate_agreement"] > 0.5 and rows[0]["gate_regret_px"] is not None
        print(f"\n  {name}: {rows[0]['outcome']} {rows[0]['error_m']:.2f} m, city {rows[0]['scene_seed']}, "
              f"{rows[0]['wall_time_s']} s wall, frames h/w/m/o {diag['hit']}/{diag['wrong_pick']}/{diag['miss']}/"
              f"{diag['out_of_view']}")
    drop = stats.load_rows(whole / "scenarios" / "drop20" / "trials.jsonl")[0]
    drop_diag = json.loads((whole / "scenarios" / "drop20" / "diagnosis" / f"dual_{drop['trial']}.json").read_text())
    steps = round(drop["sim_time_s"] * 10)  # frames the camera would have taken at 10 Hz
    assert 0.05 * steps < steps - len(drop_diag["frames"]) < 0.40 * steps, "about 20 % of the frames lost"
    report = (whole / "report.md").read_text()
    assert all(f"| {name} |" in report for name in SCENARIOS) and "## What breaks" in report
    assert (whole / "heatmap.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(json.loads((whole / "run.json").read_text())["sessions"]) == 1


def test_resume_after_kill_gives_the_uninterrupted_numbers(whole, tmp_path, tag):
    out, log = tmp_path / "resumed", tmp_path / "resumed.log"
    shutil.copytree(whole, out)
    shutil.rmtree(out / "scenarios" / "twin")  # as if killed before the last scenario began
    with open(log, "ab") as f:
        proc = subprocess.Popen([sys.executable, "-m", "experiments.benchmark", "--suite", str(QUICK), "--out", str(out),
                                 "--trials", "1", "--resume"], cwd=ROOT, env=harness_env(tag),
                                stdin=subprocess.DEVNULL, stdout=f, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        deadline = time.monotonic() + 300.0
        services_log = out / "scenarios" / "twin" / "services.log"
        while "t000: start" not in (services_log.read_text(errors="replace") if services_log.exists() else ""):
            assert proc.poll() is None, f"benchmark exited {proc.returncode} before flying:\n{_tail(log)}"
            assert time.monotonic() < deadline, f"the twin scenario did not start:\n{_tail(log)}"
            time.sleep(0.2)
        time.sleep(1.0)  # the trial in flight (lock-step flies it in a few seconds on a fast host: no longer)
        assert not lines(out / "scenarios" / "twin" / "trials.jsonl"), "the trial finished before the kill"
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        kill_tagged(tag)
    r = bench(out, tag, log, "--resume")
    assert r.returncode == 0, f"resume exited {r.returncode}:\n{_tail(log)}"
    got, want = numbers(out), numbers(whole)
    assert got == want, "resumed numbers differ from the uninterrupted run's"
    assert len(json.loads((out / "run.json").read_text())["sessions"]) == 3  # the copied one, killed, resumed
    assert len(lines(out / "scenarios" / "twin" / "trials.jsonl")) == 1


def _ignore_sigint() -> None:  # what a non-interactive shell does to a job started with &
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_stops_the_whole_run_even_when_started_in_the_background(tmp_path, tag, sig):
    """A benchmark started with & (SIGINT ignored), two vehicles flying: SIGINT or SIGTERM to its process alone
    stops it, every stack with it, saying how to go on; no trial in flight is recorded."""
    out, log = tmp_path / "run", tmp_path / "run.log"
    with open(log, "ab") as f:
        proc = subprocess.Popen([sys.executable, "-m", "experiments.benchmark", "--suite", str(QUICK),
                                 "--out", str(out), "--trials", "2", "--parallel", "2"], cwd=ROOT, env=harness_env(tag),
                                stdin=subprocess.DEVNULL, stdout=f, stderr=subprocess.STDOUT, preexec_fn=_ignore_sigint)
    try:
        services_log = out / "scenarios" / "nominal" / "services.log"
        deadline = time.monotonic() + 300.0
        while "t001: start" not in (services_log.read_text(errors="replace") if services_log.exists() else ""):
            assert proc.poll() is None, f"benchmark exited {proc.returncode} before flying:\n{_tail(log)}"
            assert time.monotonic() < deadline, f"the vehicles did not start:\n{_tail(log)}"
            time.sleep(0.2)
        proc.send_signal(sig)
        rc = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    text = log.read_text(errors="replace")
    assert rc != 0 and "interrupted: pass --resume to continue" in text, _tail(log)
    gone_by = time.monotonic() + 15.0
    while (left := tagged_pids(tag)) and time.monotonic() < gone_by:
        time.sleep(0.2)
    assert not left, f"processes left running after the benchmark stopped: {left}"
    assert len(lines(out / "scenarios" / "nominal" / "trials.jsonl")) < 2  # not flown on to the end
    assert not (out / "scenarios" / "wind8").exists(), "the run went on to the next scenario"


def test_a_changed_suite_or_plan_is_refused_on_resume(whole, tmp_path, tag):
    out, log = tmp_path / "other", tmp_path / "other.log"
    shutil.copytree(whole, out)
    r = bench(out, tag, log, "--resume", "--models", "dual", timeout_s=120)
    assert r.returncode == 0  # the same plan: nothing to fly, the outputs written again
    with open(log, "ab") as f:
        bad = subprocess.run([sys.executable, "-m", "experiments.benchmark", "--suite", str(QUICK), "--out", str(out),
                              "--trials", "2", "--resume"], cwd=ROOT, env=harness_env(tag), capture_output=True,
                             text=True, timeout=120)
        f.write(bad.stderr.encode())
    message = bad.stderr.strip().splitlines()
    assert bad.returncode != 0 and len(message) == 1 and "scenario nominal" in message[0], bad.stderr
