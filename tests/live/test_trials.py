"""The experiment harness end to end: ``python -m experiments.trials`` as a user runs it.

- one trial of each model (dual, near, far) from a low start over the pad:
  trials.jsonl (3 rows), results.json and report.md parse and agree (the
  per-model statistics equal :func:`experiments.analysis.stats.summarize` of the rows,
  and report.md shows the numbers);
- ``--resume`` after a ``kill -9`` mid-run finishes the run without flying a
  finished trial again, with the same results as the run flown uninterrupted
  (two vehicles at once, ``--parallel 2``);
- bad option values exit with status 2 and a message naming the option,
  within seconds and before any process is started.

The harness starts its stacks (router and services) with common.launch, each
child in its own session, so killing the harness leaves them running: the
test tags the harness's environment and, after the kill, stops every
process that carries the tag (only processes this test started).
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from experiments.analysis import stats
from experiments.analysis.report import fmt
from tests.conftest import ROOT

TAG = "AAV_TEST_TRIALS_TAG"  # environment marker inherited by the harness's whole process tree
RUN_S = 420.0  # wall bound on the three-model run (three stacks, three landings) on two busy cores
KILL_WAIT_S = 300.0  # wall bound until the first of two trials is written
BAD_OPTION_S = 10.0  # a rejected option returns within this
SAME = ("start", "outcome", "success", "touchdown", "error_m", "touchdown_vz", "sim_time_s", "frames", "selections",
        "phases", "events", "stat_error_m")  # what a trial's result is; wall times are not
# 14 m over the pad's roof (scene 0: 26 m): dual lands in about 20 s of flight; a model that loses the pad
# (far, low down) flies until the limit, so the limit is what this test's run costs.
COMMON = ["--trials", "1", "--z0", "40", "--x0", "-82,-78", "--y0", "73,77", "--time-limit-s", "35"]


def harness_env(tag: str) -> dict[str, str]:
    return {**os.environ, "PYTHONUNBUFFERED": "1", TAG: tag}


def tagged_pids(tag: str) -> list[int]:
    """Pids of live processes whose environment holds ``TAG=tag`` (the harness and its descendants)."""
    needle = f"{TAG}={tag}".encode()
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            env = (entry / "environ").read_bytes()
        except OSError:  # gone, or not ours to read
            continue
        if needle in env.split(b"\0"):
            out.append(int(entry.name))
    return out


def kill_tagged(tag: str, grace_s: float = 5.0) -> None:
    """SIGTERM then SIGKILL every process group led by a tagged process, and any tagged straggler."""
    def signal_all(sig):
        for pid in tagged_pids(tag):
            try:
                if os.getpgid(pid) == pid:
                    os.killpg(pid, sig)  # a group leader (each stack child leads its own): its whole group
                else:
                    os.kill(pid, sig)
            except (ProcessLookupError, PermissionError):
                pass

    signal_all(signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    while tagged_pids(tag) and time.monotonic() < deadline:
        time.sleep(0.2)
    signal_all(signal.SIGKILL)
    deadline = time.monotonic() + grace_s
    while tagged_pids(tag) and time.monotonic() < deadline:
        time.sleep(0.2)


@pytest.fixture
def tag():
    t = uuid.uuid4().hex
    yield t
    kill_tagged(t)  # whatever a failed or killed run left behind


def run_trials(args: list[str], tag: str, timeout_s: float, log: Path) -> subprocess.CompletedProcess:
    with open(log, "ab") as f:
        r = subprocess.run([sys.executable, "-m", "experiments.trials", *args], cwd=ROOT, env=harness_env(tag),
                           stdin=subprocess.DEVNULL, stdout=f, stderr=subprocess.STDOUT, timeout=timeout_s,
                           start_new_session=True)
    return r


def lines(path: Path) -> list[str]:
    return [ln for ln in path.read_text().splitlines() if ln.strip()] if path.exists() else []


def _tail(path: Path) -> str:
    return path.read_text(errors="replace")[-4000:] if path.exists() else "(no log)"


def test_one_trial_per_model_writes_files_that_agree(tmp_path, tag):
    out = tmp_path / "run"
    log = tmp_path / "harness.log"
    models = ["dual", "near", "far"]
    t0 = time.monotonic()
    r = run_trials(["--models", ",".join(models), *COMMON, "--out", str(out), "--namespace", f"test/trials-{tag[:8]}"],
                   tag, RUN_S, log)
    wall = time.monotonic() - t0
    assert r.returncode == 0, f"harness exited {r.returncode}:\n{_tail(log)}\n{_tail(out / 'services.log')}"
    print(f"\nthree-model run: {wall:.0f} s wall")

    rows = stats.load_rows(out / "trials.jsonl")
    assert len(lines(out / "trials.jsonl")) == 3 and len(rows) == 3
    assert sorted(row["model"] for row in rows) == sorted(models)
    assert {row["trial"] for row in rows} == {"t000"}
    for row in rows:
        print(f"  {row['model']}: {row['outcome']} error {row['error_m']:.2f} m ({row['reason']}), "
              f"{row['sim_time_s']} s sim, {row['wall_time_s']} s wall, chosen {row['selections']}")
        assert row["outcome"] in ("touchdown", "crash", "timeout", "abort", "hang")
        assert -82 <= row["start"][0] <= -78 and 73 <= row["start"][1] <= 77 and row["z0"] == 40.0
        assert row["stat_error_m"] == pytest.approx(stats.stat_error(row))
        assert (out / row["track_file"]).is_file()
    assert len({tuple(row["start"]) for row in rows}) == 1, "models did not fly the same start"

    results = json.loads((out / "results.json").read_text())
    expected = json.loads(json.dumps(stats.summarize(rows, models, seed=0), default=float))
    for m in models:
        row = next(row for row in rows if row["model"] == m)
        got = results["models"][m]
        assert got["n"] == 1
        assert got["mean_error_m"] == pytest.approx(stats.stat_error(row))
        assert got["success_rate"] == (1.0 if stats.is_success(row) else 0.0)
        assert got == expected["models"][m], f"{m}: results.json differs from stats of trials.jsonl"
    assert results["wilcoxon"] == expected["wilcoxon"] and results["paired_n"] == expected["paired_n"]
    assert results["config"]["trials"] == 1 and results["config"]["z0"] == [40.0]
    assert results["wall_time_s"] > 0

    report = (out / "report.md").read_text()
    for m in models:
        got = results["models"][m]
        assert f"`{m}`" in report
        for key in ("mean_error_m", "median_error_m", "max_error_m"):
            assert fmt(got[key]) in report, f"report.md lacks {m}'s {key} {fmt(got[key])}"
    print(f"  results: " + ", ".join(f"{m} {results['models'][m]['mean_error_m']:.2f} m" for m in models))


def test_resume_after_kill_finishes_without_repeating_trials(tmp_path, tag):
    out = tmp_path / "run"
    log = tmp_path / "harness.log"
    args = ["--models", "dual", "--trials", "2", "--z0", "34", "--x0", "-82,-78", "--y0", "73,77",
            "--time-limit-s", "60", "--out", str(out), "--namespace", f"test/resume-{tag[:8]}"]
    with open(log, "ab") as f:
        proc = subprocess.Popen([sys.executable, "-m", "experiments.trials", *args], cwd=ROOT, env=harness_env(tag),
                                stdin=subprocess.DEVNULL, stdout=f, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        deadline = time.monotonic() + KILL_WAIT_S
        while len(lines(out / "trials.jsonl")) < 1:
            assert proc.poll() is None, f"harness exited {proc.returncode} before the first trial:\n{_tail(log)}"
            assert time.monotonic() < deadline, f"no trial written within {KILL_WAIT_S} s:\n{_tail(log)}"
            time.sleep(0.2)
        os.killpg(proc.pid, signal.SIGKILL)  # the harness's own group; its stack children have their own
        proc.wait()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        kill_tagged(tag)  # the router and services the killed harness left running
    assert not tagged_pids(tag), "processes of the killed run are still alive"
    first = lines(out / "trials.jsonl")
    assert len(first) == 1, f"killed mid-run, expected one finished trial, found {len(first)}"
    assert json.loads(first[0])["trial"] == "t000"

    r = run_trials([*args, "--resume"], tag, RUN_S, log)
    assert r.returncode == 0, f"resume exited {r.returncode}:\n{_tail(log)}"
    after = lines(out / "trials.jsonl")
    assert len(after) == 2, f"expected 2 lines after resume, got {len(after)}:\n" + "\n".join(after)
    assert after[0] == first[0], "resume rewrote the finished trial"
    assert [json.loads(x)["trial"] for x in after] == ["t000", "t001"]
    results = json.loads((out / "results.json").read_text())
    assert results["models"]["dual"]["n"] == 2

    # The same run uninterrupted, two vehicles at once: every number of every trial is the same.
    whole = tmp_path / "whole"
    r = run_trials([*args[:-4], "--out", str(whole), "--namespace", f"test/whole-{tag[:8]}", "--parallel", "2"],
                   tag, RUN_S, log)
    assert r.returncode == 0, f"uninterrupted run exited {r.returncode}:\n{_tail(log)}"
    by_trial = {row["trial"]: row for row in stats.load_rows(whole / "trials.jsonl")}
    for row in map(json.loads, after):
        other = by_trial[row["trial"]]
        for key in SAME:
            assert row[key] == other[key], f"{row['trial']}: {key} differs between resumed and uninterrupted runs"
    whole_results = json.loads((whole / "results.json").read_text())
    assert whole_results["models"] == results["models"] and whole_results["wilcoxon"] == results["wilcoxon"]


@pytest.mark.parametrize("args, option", [
    (["--models", "dual,bogus"], "--models"),
    (["--x0", "5,1"], "--x0"),
    (["--wind", "-3"], "--wind"),
    (["--trials", "0"], "--trials"),
])
def test_bad_option_values_exit_2_naming_the_option(args, option, tmp_path, tag):
    out = tmp_path / "run"
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "experiments.trials", *args, "--out", str(out)], cwd=ROOT,
                       env=harness_env(tag), stdin=subprocess.DEVNULL, capture_output=True, text=True,
                       timeout=60, start_new_session=True)
    elapsed = time.monotonic() - t0
    assert r.returncode == 2, f"{args}: exit {r.returncode}\n{r.stderr}"
    last = [ln for ln in r.stderr.splitlines() if ln.strip()][-1]
    assert option in last and "error" in last, f"{args}: message does not name {option}: {last!r}"
    assert elapsed < BAD_OPTION_S, f"{args}: took {elapsed:.1f} s to refuse"
    assert not out.exists(), f"{args}: the harness created {out} before refusing"
    assert "started router" not in r.stdout + r.stderr
    assert not tagged_pids(tag), f"{args}: processes left running after a refused option"


def _compose_with(tmp_path: Path, far_weights: bytes, conf: str = "0.5", far_backend: str = "openvino",
                  far_precision: str = "bf16") -> Path:
    """A copy of compose.yaml whose far expert reads its own weights file (and threshold)."""
    text = (ROOT / "compose.yaml").read_text()
    assert "EXPERT_WEIGHTS: weights/far.pt" in text and 'EXPERT_CONF: "0.5"' in text
    (tmp_path / "w").mkdir(exist_ok=True)
    (tmp_path / "w" / "far.pt").write_bytes(far_weights)
    (tmp_path / "weights").mkdir(exist_ok=True)
    (tmp_path / "weights" / "near.pt").write_bytes(b"near")
    text = text.replace("EXPERT_WEIGHTS: weights/far.pt", "EXPERT_WEIGHTS: w/far.pt")
    path = tmp_path / "compose.yaml"
    assert "EXPERT_BACKEND: openvino" in text
    text = text.replace("EXPERT_BACKEND: openvino", f"EXPERT_BACKEND: {far_backend}", 1)  # the far expert's
    assert "EXPERT_PRECISION: bf16" in text
    text = text.replace("EXPERT_PRECISION: bf16", f"EXPERT_PRECISION: {far_precision}", 1)
    path.write_text(text.replace('EXPERT_CONF: "0.5"', f'EXPERT_CONF: "{conf}"', 1))
    return path


def test_resume_refuses_a_run_flown_with_other_weights_or_settings(tmp_path):
    """run.json pins what a run's trials depend on: resuming with another weights file,
    threshold or setting would mix two experiments in one trials.jsonl."""
    from experiments.landing.trials import check_run_record, parse_args, run_record

    out = tmp_path / "run"
    out.mkdir()
    a = parse_args(["--out", str(out)])
    first = run_record(a, a.models_cfg, _compose_with(tmp_path, b"far v1"))
    assert first["experts"]["far_expert"]["weights"] == "w/far.pt"
    b = parse_args(["--out", str(out), "--z0", "60"])
    other = run_record(b, b.models_cfg, _compose_with(tmp_path, b"far v1"))
    check_run_record(out, other)  # a new run writes run.json; no trial finished: a restart may change anything
    check_run_record(out, first)
    assert json.loads((out / "run.json").read_text()) == first
    (out / "trials.jsonl").write_text("")  # from here on trials of this run exist
    check_run_record(out, run_record(a, a.models_cfg, _compose_with(tmp_path, b"far v1")))  # same: resumes

    refused = {
        "far_expert sha256": run_record(a, a.models_cfg, _compose_with(tmp_path, b"far v2")),
        "far_expert conf": run_record(a, a.models_cfg, _compose_with(tmp_path, b"far v1", conf="0.3")),
        "far_expert backend": run_record(a, a.models_cfg, _compose_with(tmp_path, b"far v1", far_backend="torch")),
        "far_expert precision": run_record(a, a.models_cfg, _compose_with(tmp_path, b"far v1", far_precision="f32")),
    }
    refused["z0"] = other
    for what, record in refused.items():
        with pytest.raises(SystemExit) as e:
            check_run_record(out, record)
        assert "--resume" in str(e.value) and what in str(e.value), str(e.value)
    c = parse_args(["--out", str(out), "--parallel", "2"])  # no result depends on it
    check_run_record(out, run_record(c, c.models_cfg, _compose_with(tmp_path, b"far v1")))
