"""The robustness benchmark: every scenario of a suite, flown by every model it names, paired trials.

    python -m experiments.benchmark --suite experiments/suites/standard.yaml --out runs/benchmark \\
        [--trials N] [--models LIST] [--scenarios LIST] [--parallel N] [--resume] [--report-only]

A suite (:mod:`experiments.landing.suite`) is checked whole before anything
flies. Each scenario is one ``experiments.trials`` run under
``OUT/scenarios/NAME/`` (its trials.jsonl, tracks, diagnosis, report);
``--resume`` continues every scenario where it stopped (after a crash or a
``kill -9`` a trial in flight is flown again, every finished one is kept), so
a long suite may be split across sessions: ``OUT/run.json`` lists them.

Out: ``OUT/results.json`` (per scenario and model, :mod:`experiments.analysis.robustness`),
``OUT/report.md`` (the table, and what breaks) and ``OUT/heatmap.png``, written
again after every scenario: an interrupted run still has the table so far;
``--report-only`` writes them again from OUT without flying (e.g. after the report's code changed).
Scenarios in real time are flown one vehicle at a time whatever ``--parallel``
says: two stacks on one host would share its cores, and latency is what they measure.
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import logging
import subprocess
import sys
import threading
import time
from pathlib import Path

from tqdm import tqdm

from common.argtypes import positive_int
from experiments.analysis import benchmark_report, robustness, stats
from experiments.landing import trials
from experiments.landing.suite import Scenario, Suite, SuiteError, load_suite

log = logging.getLogger("benchmark")

SESSION_WRITE_S = 30.0  # how often run.json's entry of this session is brought up to date while a scenario flies


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m experiments.benchmark", description=__doc__.splitlines()[0])
    p.add_argument("--suite", type=Path, required=True, help="suite file (YAML), e.g. experiments/suites/standard.yaml")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--trials", type=positive_int("--trials"), default=None, metavar="N",
                   help="trials per scenario and model (default: the suite's)")
    p.add_argument("--models", default=None, metavar="LIST",
                   help="only these of the suite's models, comma-separated model strings (e.g. dual,dual:tracked)")
    p.add_argument("--scenarios", default=None, metavar="LIST",
                   help="only these of the suite's scenarios, comma-separated (e.g. nominal,wind8: a family again "
                        "after a change, paired with the full run's trials)")
    p.add_argument("--parallel", type=positive_int("--parallel"), default=1, metavar="N",
                   help="vehicles flying at once in a lock-step scenario (results do not depend on N)")
    p.add_argument("--resume", action="store_true", help="continue the run in OUT")
    p.add_argument("--report-only", action="store_true",
                   help="fly nothing: rebuild results.json, report.md and heatmap.png from the trials in OUT")
    p.add_argument("--workers", choices=("auto",), default=None,
                   help="auto: also fly on every experiments.worker on the network of --connect")
    p.add_argument("--connect", default=None, metavar="ENDPOINT", help="the network's router, for --workers")
    a = p.parse_args(argv)
    if a.workers and not a.connect:
        p.error("--workers: give the network's router with --connect ENDPOINT")
    try:
        a.plan = plan(load_suite(a.suite), a.trials, a.models, a.scenarios)
    except SuiteError as e:
        p.error(str(e))
    return a


def _only(option: str, value: str | None, known: list[str]) -> list[str] | None:
    """The names a comma-separated ``--models`` / ``--scenarios`` value keeps (None: all); unknown ones refused."""
    if value is None:
        return None
    wanted = [m.strip() for m in value.split(",") if m.strip()]
    unknown = [m for m in wanted if m not in known]
    if unknown or not wanted:
        raise SuiteError(f"{option}: {unknown or value!r} not among the suite's {option[2:]} {known}")
    return wanted


def plan(suite: Suite, n_trials: int | None, models: str | None, scenarios: str | None = None) -> list[Scenario]:
    """The scenarios to fly: the suite's, with ``--trials``, ``--models`` and ``--scenarios`` applied."""
    wanted = _only("--models", models, suite.models())
    names = _only("--scenarios", scenarios, list(suite.scenarios))
    out = []
    for sc in suite.scenarios.values():
        if names is not None and sc.name not in names:
            continue
        ms = tuple(m for m in sc.models if wanted is None or m in wanted)
        if ms:
            out.append(dataclasses.replace(sc, models=ms, trials=n_trials or sc.trials))
    return out


def scenario_argv(sc: Scenario, out: Path, parallel: int, workers: str | None = None,
                  connect: str | None = None) -> list[str]:
    """``experiments.trials`` options of one scenario of this run (real time: one local vehicle, no workers)."""
    realtime = sc.settings.get("clock") == "realtime"
    argv = [*sc.argv(), "--out", str(out), "--namespace", f"bench/{sc.name}",
            "--parallel", str(1 if realtime else parallel)]
    if workers and not realtime:
        argv += ["--workers", workers, "--connect", connect]
    return argv + (["--resume"] if (out / "trials.jsonl").exists() else [])


def run_record(a) -> dict:
    """What the run's numbers depend on: the suite as planned (each scenario's trials options)."""
    text = a.suite.read_bytes()
    return {"suite": str(a.suite), "suite_sha256": hashlib.sha256(text).hexdigest(),
            "trials": a.trials, "models": a.models, "only_scenarios": a.scenarios,
            "scenarios": {sc.name: sc.argv() for sc in a.plan}}


def _unchanged(a, old: dict, record: dict, option: str = "--resume") -> None:
    """Refuse (naming ``option``) to go on with a run in OUT that was planned from another suite or plan."""
    changed = ["the suite file"] if old.get("suite_sha256") != record["suite_sha256"] else []
    was, now = old.get("scenarios", {}), record["scenarios"]
    changed += [f"scenario {n}" for n in sorted(set(was) | set(now)) if was.get(n) != now.get(n)]
    if changed:
        raise SystemExit(f"{option}: {a.out} was run with another suite or plan ({', '.join(changed)} changed: "
                         "its trials, models or settings); choose another --out")


def open_run(a) -> dict:
    """``OUT/run.json``: written at the start; resuming, refused when the suite or its plan changed."""
    path = a.out / "run.json"
    record = run_record(a)
    if path.exists():
        if not a.resume:
            raise SystemExit(f"--out: {a.out} holds a benchmark run; pass --resume to continue it "
                             "or choose another --out")
        old = json.loads(path.read_text())
        _unchanged(a, old, record)
        record["sessions"] = old.get("sessions", [])
    else:
        record["sessions"] = []
    record["sessions"].append({"started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "commit": _commit(),
                               "parallel": a.parallel, "wall_time_s": 0.0, "trials_flown": 0})
    a.out.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record, indent=1) + "\n")
    return record


def report_only(a) -> dict:
    """results.json, report.md and heatmap.png again from what OUT holds (run.json left as it is)."""
    path = a.out / "run.json"
    if not path.is_file():
        raise SystemExit(f"--report-only: {path} not found: no benchmark run in {a.out}")
    record = json.loads(path.read_text())
    _unchanged(a, record, run_record(a), "--report-only")
    return write_outputs(a, record)


def _commit() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10,
                              cwd=Path(__file__).parent).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def scenario_rows(a, sc: Scenario) -> list[dict]:
    path = a.out / "scenarios" / sc.name / "trials.jsonl"
    return [r for r in stats.load_rows(path) if r["model"] in sc.models] if path.exists() else []


def results(a, record: dict) -> dict:
    """results.json of what the scenarios' trials.jsonl hold."""
    out = {"suite": record["suite"], "wall_time_s": round(sum(s["wall_time_s"] for s in record["sessions"]), 1),
           "sessions": len(record["sessions"]), "failure_penalty_m": stats.FAILURE_PENALTY_M, "scenarios": {}}
    for sc in a.plan:
        rows = scenario_rows(a, sc)
        numbers = robustness.scenario_numbers(rows, sc.models)
        robustness.add_causes(numbers, rows, a.out / "scenarios" / sc.name, sc.settings)
        out["scenarios"][sc.name] = {"settings": {**sc.settings, "trials": sc.trials, "seed": sc.seed,
                                                  "models": list(sc.models)}, **numbers}
    return out


def write_outputs(a, record: dict) -> dict:
    res = results(a, record)
    (a.out / "results.json").write_text(json.dumps(res, indent=2) + "\n")
    rows = {sc.name: scenario_rows(a, sc) for sc in a.plan}
    benchmark_report.write(a.out, res, rows)
    return res


class SessionClock:
    """Keeps this session's entry of ``OUT/run.json`` (wall time, trials flown) current: written after every
    scenario and every ``every_s`` s while one flies, so a session ended by ``kill -9`` is still on record."""

    def __init__(self, a, record: dict, every_s: float = SESSION_WRITE_S):
        self.a, self.record, self.every_s = a, record, every_s
        self.t0 = time.monotonic()
        self.before = sum(len(scenario_rows(a, sc)) for sc in a.plan)
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._loop, name="session-clock", daemon=True)

    def write(self) -> None:
        with self.lock:
            session = self.record["sessions"][-1]
            session["wall_time_s"] = round(time.monotonic() - self.t0, 1)
            session["trials_flown"] = sum(len(scenario_rows(self.a, s)) for s in self.a.plan) - self.before
            path = self.a.out / "run.json"
            tmp = path.with_name("run.json.tmp")
            tmp.write_text(json.dumps(self.record, indent=1) + "\n")
            tmp.replace(path)  # atomic: a kill mid-write never leaves half a run.json

    def _loop(self) -> None:
        while not self.stop.wait(self.every_s):
            self.write()

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join()
        self.write()


def main(a) -> dict:
    if a.report_only:
        res = report_only(a)
        print(f"results: {a.out / 'results.json'}\nreport: {a.out / 'report.md'}")
        return res
    record = open_run(a)
    res = {}
    with SessionClock(a, record) as clock:
        total = sum(sc.trials * len(sc.models) for sc in a.plan)
        log.info("%d scenarios, %d landings (%d done)", len(a.plan), total, clock.before)
        for sc in tqdm(a.plan, desc="scenarios", unit="scenario"):
            sc_out = a.out / "scenarios" / sc.name
            if len(scenario_rows(a, sc)) < sc.trials * len(sc.models):
                tqdm.write(f"scenario {sc.name}: {sc.trials} trials x {', '.join(sc.models)}")
                trials.main(trials.parse_args(scenario_argv(sc, sc_out, a.parallel, a.workers, a.connect)))
            clock.write()
            res = write_outputs(a, record)
    print(f"results: {a.out / 'results.json'}\nreport: {a.out / 'report.md'}")
    return res


if __name__ == "__main__":
    from common.signals import interrupt_on_signals

    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    interrupt_on_signals()  # also when started with & (SIGINT ignored) and for SIGTERM: the stacks stop
    try:
        main(parse_args(sys.argv[1:]))
    except KeyboardInterrupt:
        raise SystemExit("interrupted: pass --resume to continue (finished trials are kept)") from None
