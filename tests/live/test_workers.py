"""Trials on remote workers (experiments.worker): two workers in two namespaces on one router fly a run, one is
SIGKILLed mid-trial, its trial is flown again by the other, no row is lost or written twice, and the rows
are those of a local run of the same seed (lock-step)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from common.launch import Stack, free_port
from experiments.landing import trials

ROOT = Path(__file__).resolve().parents[2]
SAME = ("trial", "model", "outcome", "error_m", "touchdown", "sim_time_s", "frames", "selections", "scene_seed")


def _worker(ns: str, endpoint: str, log: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "experiments.worker", "--connect", endpoint, "--namespace", ns],
                            cwd=ROOT, stdout=open(log, "w"), stderr=subprocess.STDOUT, start_new_session=True)


def _wait_for(path: Path, text: str, timeout_s: float = 300.0) -> None:
    deadline = time.monotonic() + timeout_s
    while text not in (path.read_text() if path.exists() else ""):
        assert time.monotonic() < deadline, f"{path}: no {text!r} within {timeout_s} s"
        time.sleep(0.2)


def _rows(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "trials.jsonl").read_text().splitlines()]


def test_a_worker_killed_mid_trial_loses_nothing_and_the_rows_are_the_local_ones(tmp_path):
    common = ["--models", "dual", "--trials", "2", "--seed", "7", "--z0", "35", "--time-limit-s", "90"]
    with Stack(ROOT / "compose.yaml", port=free_port(), only=[], log_sink=tmp_path / "router.log") as net:
        endpoint = f"tcp/127.0.0.1:{net.port}"
        logs = {ns: tmp_path / f"{ns.replace('/', '_')}.log" for ns in ("wk/a", "wk/b")}
        procs = {ns: _worker(ns, endpoint, log) for ns, log in logs.items()}
        try:
            for log in logs.values():
                _wait_for(log, "worker ready")

            def kill_a_mid_trial() -> None:
                _wait_for(logs["wk/a"], "flying trial")
                time.sleep(3.0)  # its stack is up and the landing under way
                os.killpg(procs["wk/a"].pid, signal.SIGKILL)

            killer = threading.Thread(target=kill_a_mid_trial, daemon=True)
            killer.start()
            remote = tmp_path / "remote"
            trials.main(trials.parse_args([*common, "--out", str(remote), "--parallel", "0", "--workers", "auto",
                                           "--connect", endpoint, "--namespace", "wt/remote"]))
            killer.join(5)
            assert procs["wk/a"].poll() is not None  # it died during the run
        finally:
            for p in procs.values():
                if p.poll() is None:
                    os.killpg(p.pid, signal.SIGTERM)
                    p.wait(30)
    got = _rows(remote)
    assert sorted(r["trial"] for r in got) == ["t000", "t001"]  # each once: none lost, none twice
    assert "flying trial" in logs["wk/b"].read_text()
    local = tmp_path / "local"
    trials.main(trials.parse_args([*common, "--out", str(local), "--parallel", "1", "--namespace", "wt/local"]))
    by_trial = {r["trial"]: r for r in _rows(local)}
    for r in got:
        assert {k: r[k] for k in SAME} == {k: by_trial[r["trial"]][k] for k in SAME}, r["trial"]
    assert all((remote / "diagnosis" / f"dual_{t}.json").is_file() for t in by_trial)
