"""Soak: many landings on one long-lived stack, watching each service's memory and file descriptors.

    python -m experiments.soak --trials N --seed S [--out DIR] [--resume] [--warmup N] [--time-limit-s T]
                               [--z0 LIST] [--report-only]

One stack (compose.yaml's router and services, started once, never
restarted between trials) flies ``--trials`` dual landings of the paper's
protocol (its start box, and its altitudes unless ``--z0`` gives others: lower starts fly the same number of
trials, resets and trial admissions in less time, so that a long soak fits one stack's life), each over a city
of its own. After every trial each process's
resident memory (VmRSS of ``/proc/<pid>/status``, MB) and open file
descriptors (``/proc/<pid>/fd``) are sampled and appended, with the trial's
row, to ``OUT/soak.jsonl`` (``--resume`` continues it on a new stack: the
samples say which stack, and growth is judged within each). A process that
was restarted (a new pid) is named in the summary.

Growth of a process = (the median of its last ``--warmup`` samples - the
median of the ``--warmup`` samples after the first ``--warmup`` trials)
relative to the latter; the target is <= 5 % for memory and no growth of
descriptors. Writes ``OUT/summary.json`` and ``OUT/soak.png`` (RSS and
descriptors per trial, one line per process) and ends with one line

    trials=<n> landed=<n> restarts=<n> worst_rss_growth_pct=<x> worst_fd_growth=<n>

A soak stopped early (SIGTERM or Ctrl-C: the landing in flight ends first) still writes them over the trials flown;
``--report-only`` writes them again from ``OUT/soak.jsonl`` without flying (``planned`` says how many
``--trials`` asked for).
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import statistics
import threading
import time
from pathlib import Path

from tqdm import tqdm

from common.argtypes import altitudes, non_negative_int, positive_int
from common.signals import stop_on_signals
from common.messages import ResetRequest
from experiments.analysis import stats
from experiments.landing.runner import LandingRunner, ModelConfig, result_dict
from experiments.landing.trials import PAPER_PROTOCOL as PAPER, PAPER_Z0, ROOFS_NOTE, draw_starts

log = logging.getLogger("soak")

TARGET_RSS_GROWTH_PCT = 5.0
WALL_LIMIT_S = 900.0  # one trial's wall bound, s


def sample(pid: int | None) -> dict | None:
    """``{"pid", "rss_mb", "fds"}`` of a running process; None when it is gone. (A stack's pid is the
    service's own: the parent-death wrapper execs it.)"""
    if pid is None:
        return None
    try:
        with open(f"/proc/{pid}/status") as f:
            rss_kb = next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))
        return {"pid": pid, "rss_mb": round(rss_kb / 1024.0, 2), "fds": len(os.listdir(f"/proc/{pid}/fd"))}
    except (OSError, StopIteration):
        return None


def growth(values: list[float], warmup: int) -> float | None:
    """Median of the last ``warmup`` values minus the median of values[warmup:2*warmup]; None if too few."""
    if len(values) < 3 * warmup:
        return None
    return statistics.median(values[-warmup:]) - statistics.median(values[warmup:2 * warmup])


def summarise(rows: list[dict], warmup: int) -> dict:
    """Per process (and per stack run): RSS and fd growth after the warm-up, restarts; the worst of each."""
    per: dict[str, dict] = {}
    for r in rows:
        for name, s in (r.get("procs") or {}).items():
            key = f"{name}@{r['stack']}"
            p = per.setdefault(key, {"rss": [], "fds": [], "pids": []})
            if s is None:
                continue
            p["rss"].append(s["rss_mb"])
            p["fds"].append(s["fds"])
            if not p["pids"] or p["pids"][-1] != s["pid"]:
                p["pids"].append(s["pid"])
    out = {}
    for key, p in per.items():
        base = statistics.median(p["rss"][warmup:2 * warmup]) if len(p["rss"]) >= 2 * warmup else None
        g = growth(p["rss"], warmup)
        out[key] = {"samples": len(p["rss"]), "restarts": max(len(p["pids"]) - 1, 0),
                    "rss_first_mb": p["rss"][0] if p["rss"] else None,
                    "rss_last_mb": p["rss"][-1] if p["rss"] else None,
                    "rss_growth_pct": round(100.0 * g / base, 2) if g is not None and base else None,
                    "fd_growth": growth(p["fds"], warmup)}
    pct = [v["rss_growth_pct"] for v in out.values() if v["rss_growth_pct"] is not None]
    fds = [v["fd_growth"] for v in out.values() if v["fd_growth"] is not None]
    return {"trials": len(rows), "landed": sum(bool(r["row"]["success"]) for r in rows),
            "restarts": sum(v["restarts"] for v in out.values()),
            "worst_rss_growth_pct": max(pct) if pct else None, "worst_fd_growth": max(fds) if fds else None,
            "target_rss_growth_pct": TARGET_RSS_GROWTH_PCT, "warmup": warmup, "processes": out}


def figure(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_rss, ax_fd) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    names = sorted({n for r in rows for n in (r.get("procs") or {})})
    for name in names:
        xs = [i for i, r in enumerate(rows) if (r["procs"] or {}).get(name)]
        ax_rss.plot(xs, [rows[i]["procs"][name]["rss_mb"] for i in xs], label=name)
        ax_fd.plot(xs, [rows[i]["procs"][name]["fds"] for i in xs], label=name)
    ax_rss.set_ylabel("RSS, MB")
    ax_fd.set_ylabel("open file descriptors")
    ax_fd.set_xlabel("trial")
    ax_rss.legend(fontsize=8, ncol=3)
    ax_rss.set_title("soak: one long-lived stack, sampled after each landing")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fly(runner: LandingRunner, start: dict, time_limit_s: float) -> dict:
    req = ResetRequest(trial=start["trial"], x=start["x"], y=start["y"], z=start["z"], yaw=start["yaw"],
                       scene_seed=start["scene_seed"], helipad_x=PAPER["helipad"][0], helipad_y=PAPER["helipad"][1],
                       time_limit_s=time_limit_s)
    row = result_dict(runner.fly(req, wall_timeout_s=WALL_LIMIT_S), with_track=False)
    row.update(scene_seed=start["scene_seed"], z0=start["z"])
    return row


def plan(n: int, seed: int, z0s=PAPER["z0"]) -> list[dict]:
    """The soak's starts: the paper's start box at altitudes ``z0s`` (m), a city each (drawn as the trials draw)."""
    return draw_starts(n, seed, PAPER["x0"], PAPER["y0"], tuple(z0s), scene_seeds=[0, 9999])


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m experiments.soak", description=__doc__.splitlines()[0])
    p.add_argument("--trials", type=positive_int("--trials"), required=True, help="landings in all")
    p.add_argument("--seed", type=non_negative_int("--seed"), required=True, help="draws the starts and cities")
    p.add_argument("--out", type=Path, default=Path("runs/soak"))
    p.add_argument("--resume", action="store_true", help="continue OUT/soak.jsonl (on a new stack)")
    p.add_argument("--warmup", type=positive_int("--warmup"), default=10,
                   help="trials before the baseline, and the window of each median (default 10)")
    p.add_argument("--time-limit-s", type=positive_int("--time-limit-s"), default=150, help="sim time per trial, s")
    p.add_argument("--report-only", action="store_true",
                   help="write summary.json and soak.png from OUT/soak.jsonl without flying")
    p.add_argument("--z0", type=altitudes("--z0"), default=PAPER_Z0, metavar="LIST",
                   help=f"start altitudes, comma-separated, m (default the paper's %(default)s; {ROOFS_NOTE})")
    return p.parse_args(argv)


def soak(a: argparse.Namespace, path: Path, stop: threading.Event) -> None:
    """Fly the trials not yet in ``path`` on one new stack, appending a row and the samples after each, until
    they are done or ``stop`` is set (checked between landings: none is cut short)."""
    done = {r["row"]["trial"] for r in stats.rows_to_resume(path, a.resume)}
    todo = [s for s in plan(a.trials, a.seed, a.z0) if s["trial"] not in done]
    stack_id = time.strftime("%Y%m%dT%H%M%S")
    with LandingRunner(ModelConfig("dual"), namespace="soak", log_path=a.out / "services.log") as runner:
        for s in tqdm(todo, desc="soak", unit="trial"):
            if stop.is_set():
                log.warning("stopped by a signal before %s: summarising the trials flown", s["trial"])
                return
            try:
                row = fly(runner, s, a.time_limit_s)
            except ValueError as e:  # the sim refused the start (a reply's error): nothing to soak on
                raise SystemExit(f"python -m experiments.soak: trial {s['trial']}: the sim refused its start: {e} "
                                 f"(--z0: {ROOFS_NOTE})") from None
            procs = {name: sample(pid) for name, pid in runner.stack.pids().items()}
            with open(path, "a") as f:
                f.write(json.dumps({"stack": stack_id, "row": row, "procs": procs}) + "\n")
            tqdm.write(f"{s['trial']}: {row['outcome']} {row['error_m']:.2f} m; RSS MB "
                       + ", ".join(f"{n} {p['rss_mb']:.0f}" for n, p in procs.items() if p))


def main(argv=None) -> dict:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    a = parse_args(argv)
    path = a.out / "soak.jsonl"
    if a.report_only and not path.is_file():
        raise SystemExit(f"python -m experiments.soak: --report-only: {path} not found: no soak in {a.out}")
    if not a.report_only:
        # A handler, not KeyboardInterrupt: a run started with & ignores SIGINT, and SIGTERM has none by default.
        soak(a, path, stop_on_signals())
    rows = stats.load_rows(path)
    result = summarise(rows, a.warmup) | {"planned": a.trials}
    (a.out / "summary.json").write_text(json.dumps(result, indent=1) + "\n")
    figure(rows, a.out / "soak.png")
    keys = ("trials", "landed", "restarts", "worst_rss_growth_pct", "worst_fd_growth")
    print(" ".join(f"{k}={result[k]}" for k in keys))
    return result


if __name__ == "__main__":
    main()
