"""Throughput of the trials harness: local vehicles (``--parallel``) against remote workers (issue 18 §2).

    python -m bench.workers [--trials 40] [--configs parallel:1,parallel:2,workers:1,workers:2,workers:4]
                            [--model dual] [--z0 42] [--seed 7] [--out DIR]

Each configuration flies the same ``--trials`` landings of ``--model`` (lock-step,
``--scene-seeds 0,9999``: one city per trial; start altitudes ``--z0``) with
``experiments.trials``:

- ``parallel:N``: N vehicles on one router in this process tree (each its
  own stack and namespace);
- ``workers:N``: ``--parallel 0 --workers auto`` on a router of its own, and
  N ``experiments.worker`` processes started at the same moment (each a
  complete stack that joins when it is up), as workers on other hosts would.

Both include their stacks' start-up. Measured per configuration: wall time,
trials per minute, the mean wall time of a trial (the rows' ``wall_time_s``)
and the overhead per trial beyond flying it::

    overhead = wall * slots / trials - mean trial wall

(``slots`` = N, the trials that fly at once). The model: with ``c`` cores
and a trial needing ``k`` cores' worth of CPU while it flies, throughput
grows with N until ``N * k`` reaches ``c``; past that more slots only share
the CPU. On another host a worker brings its own cores, so throughput adds
up across hosts. The rows of every configuration are compared with the
first's (lock-step: equal). Ends with

    <config>_trials_per_min=<n> ... same_rows=<bool>
"""
from __future__ import annotations

import argparse
import json
import logging
import subprocess
import sys
import time
from pathlib import Path

from common.argtypes import positive_int
from common.supervisor import free_port, wait_for_tcp

log = logging.getLogger("bench.workers")

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_CONFIGS = "parallel:1,parallel:2,workers:1,workers:2,workers:4"
SAME = ("trial", "model", "outcome", "error_m", "touchdown", "sim_time_s", "frames", "selections", "scene_seed")
RUN_TIMEOUT_S = 7200.0  # one configuration, s
ROUTER_READY_S = 20.0  # the workers' router accepts TCP within this, s


def parse_config(text: str) -> tuple[str, int]:
    kind, _, n = text.partition(":")
    if kind not in ("parallel", "workers") or not n.isdigit() or int(n) < 1:
        raise argparse.ArgumentTypeError(f"--configs: {text!r}: expected parallel:N or workers:N with N >= 1")
    return kind, int(n)


def configs(text: str) -> list[tuple[str, int]]:
    items = [parse_config(t.strip()) for t in text.split(",") if t.strip()]
    if not items:
        raise argparse.ArgumentTypeError("--configs: names no configuration")
    return items


def trials_argv(args, out: Path) -> list[str]:
    return [sys.executable, "-m", "experiments.trials", "--models", args.model, "--trials", str(args.trials),
            "--seed", str(args.seed), "--z0", args.z0, "--scene-seeds", "0,9999", "--time-limit-s", "90",
            "--out", str(out)]


def _spawn(argv: list[str], log_path: Path) -> subprocess.Popen:
    return subprocess.Popen(argv, cwd=ROOT, stdout=open(log_path, "w"), stderr=subprocess.STDOUT,
                            start_new_session=True)


def _stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(30)
        except subprocess.TimeoutExpired:
            p.kill()


def fly(kind: str, n: int, args, out: Path) -> float:
    """Run one configuration into ``out``; its wall time, s."""
    out.mkdir(parents=True, exist_ok=True)
    helpers: list[subprocess.Popen] = []
    argv, endpoint = trials_argv(args, out), ""
    if kind == "parallel":
        argv += ["--parallel", str(n)]
    else:
        port = free_port()
        endpoint = f"tcp/127.0.0.1:{port}"
        helpers.append(_spawn([sys.executable, "-m", "common.router", "--listen", endpoint, "--config",
                               str(ROOT / "zenoh" / "router.json5")], out / "router.log"))  # logins and rules
        wait_for_tcp(port, None, ROUTER_READY_S)
        argv += ["--parallel", "0", "--workers", "auto", "--connect", endpoint]
    t0 = time.monotonic()
    try:
        for i in range(n if kind == "workers" else 0):
            helpers.append(_spawn([sys.executable, "-m", "experiments.worker", "--connect", endpoint,
                                   "--namespace", f"bench/workers/w{i}"], out / f"worker{i}.log"))
        run = subprocess.run(argv, cwd=ROOT, stdout=open(out / "trials.log", "w"), stderr=subprocess.STDOUT,
                             timeout=RUN_TIMEOUT_S)
        wall = time.monotonic() - t0
    finally:
        _stop(helpers)
    if run.returncode != 0:
        raise RuntimeError(f"{kind}:{n}: experiments.trials exited {run.returncode}; see {out / 'trials.log'}")
    return wall


def rows(out: Path) -> list[dict]:
    return sorted((json.loads(line) for line in (out / "trials.jsonl").read_text().splitlines()),
                  key=lambda r: r["trial"])


def summarise(kind: str, n: int, wall: float, out: Path) -> dict:
    rs = rows(out)
    mean_trial = sum(r["wall_time_s"] for r in rs) / len(rs)
    return {"config": f"{kind}:{n}", "slots": n, "trials": len(rs), "wall_s": round(wall, 1),
            "trials_per_min": round(60.0 * len(rs) / wall, 3), "mean_trial_wall_s": round(mean_trial, 2),
            "overhead_per_trial_s": round(wall * n / len(rs) - mean_trial, 2),
            "landed": sum(bool(r["success"]) for r in rs)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.workers", description=__doc__.splitlines()[0])
    p.add_argument("--trials", type=positive_int("--trials"), default=40,
                   help="landings per configuration (default 40)")
    p.add_argument("--configs", type=configs, default=configs(DEFAULT_CONFIGS),
                   help=f"comma-separated parallel:N / workers:N (default {DEFAULT_CONFIGS})")
    p.add_argument("--model", default="dual", choices=("dual", "near", "far"),
                   help="the model every trial flies (default dual; near halves a trial's CPU)")
    p.add_argument("--z0", default="42",
                   help="start altitudes, comma-separated, m (default 42: a short descent, above every roof of the "
                        "start box in the cities 0..9999, 37.9 m at most)")
    p.add_argument("--seed", type=int, default=7, help="draws the starts and the cities (default 7)")
    p.add_argument("--out", type=Path, default=Path("runs/bench_workers"), help="one folder per configuration")
    args = p.parse_args(argv)
    logging.basicConfig(level="INFO", format="%(asctime)s bench.workers %(levelname)s: %(message)s")
    results, first = [], None
    for kind, n in args.configs:
        out = args.out / f"{kind}{n}"
        log.info("%s:%d: %d trials", kind, n, args.trials)
        wall = fly(kind, n, args, out)
        results.append(summarise(kind, n, wall, out))
        log.info("%s", json.dumps(results[-1]))
        first = first or rows(out)
        results[-1]["same_rows_as_first"] = [{k: r.get(k) for k in SAME} for r in rows(out)] == \
            [{k: r.get(k) for k in SAME} for r in first]
        (args.out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    for r in results:
        print(f"{r['config']:<12} wall {r['wall_s']:>7.1f} s  {r['trials_per_min']:>6.2f} trials/min  "
              f"trial {r['mean_trial_wall_s']:>6.1f} s  overhead {r['overhead_per_trial_s']:>6.1f} s/trial  "
              f"landed {r['landed']}/{r['trials']}  same rows {r['same_rows_as_first']}")
    print(" ".join(f"{r['config'].replace(':', '')}_trials_per_min={r['trials_per_min']}" for r in results)
          + f" same_rows={all(r['same_rows_as_first'] for r in results)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
