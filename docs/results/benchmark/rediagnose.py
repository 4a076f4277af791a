"""Fly again, for their diagnosis, the failed trials of a benchmark scenario whose diagnosis file was lost.

The failed trials of sessions 8-12 lost their per-frame diagnosis (``diagnosis/*.json``, from which the report
reads a failure's cause) with the worktree; their rows survived in the repository's copy (then in_progress/, now
scenarios/). Lock-step trials are deterministic on one machine, so flying one again at the run's pinned commit
gives its row again, and its diagnosis. On another CPU the networks' float rounding differs in the last bits
(session 13's machine: a re-flown wind12 trial touched down 2 mm from its recorded point, one frame's choice `none`
-> `near`), so the check is: the same outcome and reason, the touchdown error within ``ERROR_TOL_M`` and the sim
time within ``SIM_TIME_TOL_S`` of the recorded row. This script flies them in a scratch folder, checks each new row
against the recorded one and copies the diagnosis file of every matching one into the scenario's ``diagnosis/``; a
row that does not match is reported and its file not copied.

    cd /work/bench-run && python docs/results/benchmark/rediagnose.py runs/benchmark SCENARIO [--models LIST]

Run it from the pinned worktree (``experiments.trials`` is the pinned commit's), with ``--parallel`` as the
run's (2). Not a tool of the package: a record of how the published causes of those trials were obtained.
"""
from __future__ import annotations

import argparse
import json
import logging
import shutil
import subprocess
import sys
from pathlib import Path

log = logging.getLogger("rediagnose")
ERROR_TOL_M = 0.05  # touchdown error, m
SIM_TIME_TOL_S = 0.5  # s of sim time (5 frames)


def differences(new: dict, old: dict) -> list[str]:
    """What keeps a re-flown row from standing for the recorded one (empty: it does)."""
    out = [f for f in ("outcome", "reason") if new.get(f) != old.get(f)]
    if abs(new["error_m"] - old["error_m"]) > ERROR_TOL_M:
        out.append(f"error {old['error_m']:.3f} -> {new['error_m']:.3f} m")
    if abs(new["sim_time_s"] - old["sim_time_s"]) > SIM_TIME_TOL_S:
        out.append(f"sim time {old['sim_time_s']} -> {new['sim_time_s']} s")
    return out


def slug(model: str) -> str:
    return model.replace(":", "-").replace("=", "-")


def _rows(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", type=Path, help="the benchmark's --out folder")
    p.add_argument("scenario", help="a scenario of the run")
    p.add_argument("--models", default="", help="comma-separated models to fly again (default: every failed one)")
    p.add_argument("--parallel", type=int, default=2, help="vehicles at once (default 2)")
    p.add_argument("--keep-diverged", action="store_true",
                   help="also keep the diagnosis of a re-flown trial with the recorded outcome and reason whose error "
                        "or sim time moved further (a failure's flight diverging in the last bits); logged by name")
    a = p.parse_args()
    sc = a.run / "scenarios" / a.scenario
    if not (sc / "trials.jsonl").is_file():
        p.error(f"{sc / 'trials.jsonl'}: no such file")
    wanted = {m for m in a.models.split(",") if m}
    rows = _rows(sc / "trials.jsonl")
    todo = [r for r in rows if not r["success"] and (not wanted or r["model"] in wanted)
            and not (sc / "diagnosis" / f"{slug(r['model'])}_{r['trial']}.json").exists()]
    log.info("%s: %d failed trials without a diagnosis", a.scenario, len(todo))
    if not todo:
        return 0
    keys = {(r["model"], r["trial"]) for r in todo}
    tmp = a.run.parent / "rediagnose" / a.scenario
    tmp.mkdir(parents=True, exist_ok=True)
    for name in ("run.json", "starts.json"):
        shutil.copy(sc / name, tmp / name)
    # The recorded rows but those to fly again, plus those an earlier run of this script flew again already
    # (their diagnosis is in the scratch folder): --resume then flies exactly the rest.
    done = [r for r in _rows(tmp / "trials.jsonl") if (r["model"], r["trial"]) in keys
            and (tmp / "diagnosis" / f"{slug(r['model'])}_{r['trial']}.json").exists()]
    kept = [r for r in rows if (r["model"], r["trial"]) not in keys] + done
    (tmp / "trials.jsonl").write_text("".join(json.dumps(r) + "\n" for r in kept))
    argv = json.loads((a.run / "run.json").read_text())["scenarios"][a.scenario]
    subprocess.run([sys.executable, "-m", "experiments.trials", *argv, "--out", str(tmp),
                    "--namespace", f"rediagnose/{a.scenario}", "--parallel", str(a.parallel), "--resume"], check=True)
    again = {(r["model"], r["trial"]): r for r in _rows(tmp / "trials.jsonl")}
    (sc / "diagnosis").mkdir(exist_ok=True)
    differing = diverged_n = 0
    for r in todo:
        new = again[(r["model"], r["trial"])]
        diff = differences(new, r)
        if diff:
            diverged = a.keep_diverged and all(new.get(f) == r.get(f) for f in ("outcome", "reason"))
            log.warning("%s %s: DIFFERS: %s%s", r["model"], r["trial"], "; ".join(diff),
                        " (same outcome and reason: diagnosis kept, --keep-diverged)" if diverged else "")
            if not diverged:
                differing += 1
                continue
            diverged_n += 1
        shutil.copy(tmp / "diagnosis" / f"{slug(r['model'])}_{r['trial']}.json", sc / "diagnosis")
        log.info("%s %s: %s (error %.3f -> %.3f m, %d -> %d frames), diagnosis kept", r["model"], r["trial"],
                 "diverged" if diff else "the same", r["error_m"], new["error_m"], r["frames"], new["frames"])
    log.info("%s: flown again %d, the same %d, diverged and kept %d, differing %d", a.scenario, len(todo),
             len(todo) - differing - diverged_n, diverged_n, differing)
    return 1 if differing else 0


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    sys.exit(main())
