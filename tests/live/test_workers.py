"""Trials on remote workers (experiments.worker): a worker flying a run's trial is SIGKILLed mid-trial, a second
worker in another namespace joins, flies the trial again, no row is lost or written twice, and the row is that
of a local run of the same seed (lock-step)."""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import zenoh

from common.keys import Keys
from common.launch import Stack, free_port
from common.messages import VehicleState
from common.session import harness_login, make_config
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


def _wait_flight_s(endpoint: str, ns: str, t_s: float, timeout_s: float = 300.0) -> None:
    """Until the sim of namespace ``ns`` has flown ``t_s`` s of a trial (its VehicleState's clock)."""
    reached = threading.Event()

    def on_state(sample) -> None:
        if VehicleState.decode(sample.payload.to_bytes()).t >= t_s:
            reached.set()

    session = zenoh.open(make_config("client", [endpoint], **harness_login()))
    try:
        session.declare_subscriber(Keys(ns).state, on_state)
        assert reached.wait(timeout_s), f"{ns}: no state at {t_s} s of flight within {timeout_s} s"
    finally:
        session.close()


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False
    return state != "Z"  # a zombie has exited (its reaper is not the test)


def _wait_gone(pids: list[int], log: Path, timeout_s: float = 40.0) -> None:
    """The stack of a SIGKILLed worker gets the parent-death SIGTERM: all of it exits (a controller once hung
    in its own signal handler and lived on)."""
    deadline = time.monotonic() + timeout_s
    while (left := [p for p in pids if _alive(p)]) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not left, f"alive {timeout_s:.0f} s after their worker's kill: pids {left}\n{log.read_text()[-2000:]}"


def _rows(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "trials.jsonl").read_text().splitlines()]


def test_a_worker_killed_mid_trial_loses_nothing_and_the_rows_are_the_local_ones(tmp_path):
    # A start within 2 m of the pad and 9 m above its roof (26.4 m in scene 0): a 10-15 s landing, long enough to
    # be killed in, and each of the test's two flights costs a quarter of one from the paper's start box.
    common = ["--models", "dual", "--trials", "1", "--seed", "7", "--x0", "-81,-79", "--y0", "74,76", "--z0", "35",
              "--time-limit-s", "90"]
    remote = tmp_path / "remote"
    with Stack(ROOT / "compose.yaml", port=free_port(), only=[], log_sink=tmp_path / "router.log") as net:
        endpoint = f"tcp/127.0.0.1:{net.port}"
        logs = {ns: tmp_path / f"{ns.replace('/', '_')}.log" for ns in ("wk/a", "wk/b")}
        procs = {"wk/a": _worker("wk/a", endpoint, logs["wk/a"])}
        try:
            _wait_for(logs["wk/a"], "worker ready")

            def kill_a_mid_trial_then_start_b() -> None:
                _wait_for(logs["wk/a"], "flying trial")
                # 3 s into the landing: a moment of the flight, not of the wall clock (lock-step flies this one in
                # a few seconds on a fast host), read from the sim of the worker's own stack, on its own router
                router = re.search(r"started router .*--listen (tcp/\S+)", logs["wk/a"].read_text()).group(1)
                _wait_flight_s(router, "worker/dual", 3.0)
                os.killpg(procs["wk/a"].pid, signal.SIGKILL)
                procs["wk/b"] = _worker("wk/b", endpoint, logs["wk/b"])  # joins the run: the trial is its

            chaos = threading.Thread(target=kill_a_mid_trial_then_start_b, daemon=True)
            chaos.start()
            trials.main(trials.parse_args([*common, "--out", str(remote), "--parallel", "0", "--workers", "auto",
                                           "--connect", endpoint, "--namespace", "wt/remote"]))
            chaos.join(5)
            assert procs["wk/a"].poll() is not None  # it died during the run
            stack_a = [int(p) for p in re.findall(r"started \w+ \(pid (\d+)\)", logs["wk/a"].read_text())]
            assert len(stack_a) >= 6, logs["wk/a"].read_text()[-2000:]  # router, sim, experts, fusion, controller
            _wait_gone(stack_a, logs["wk/a"])
        finally:
            for p in procs.values():
                if p.poll() is None:
                    os.killpg(p.pid, signal.SIGTERM)
                    p.wait(30)
    got = _rows(remote)
    assert [r["trial"] for r in got] == ["t000"]  # once: not lost, not twice
    assert "flying trial t000" in logs["wk/b"].read_text()  # flown again by the other worker
    local = tmp_path / "local"
    trials.main(trials.parse_args([*common, "--out", str(local), "--parallel", "1", "--namespace", "wt/local"]))
    (mine,) = _rows(local)
    assert {k: got[0][k] for k in SAME} == {k: mine[k] for k in SAME}
    assert (remote / "diagnosis" / "dual_t000.json").is_file() and (remote / "tracks" / "dual_t000.json").is_file()
