"""A change measured on the benchmark: the same scenarios' paired trials before and after it.

    python -m experiments.before_after --before runs/benchmark --after runs/fix [--model dual] [--out DIR]

``--before`` and ``--after`` are benchmark output folders (``scenarios/<name>/trials.jsonl``, as
docs/results/benchmark too, or a copy with the scenario folders at the top; the after run
is typically ``experiments.benchmark --scenarios ...`` of the same suite, so its trials are the before run's:
same cities, starts and wind draws). For each scenario in both, the trials flown in both are paired by name:
success counts, mean error by the paper's rule (a failure counts max(error, 10 m)), mean error where it
landed, and the Wilcoxon signed-rank p of the paired errors; whether the after run's success count lies in the
before run's Wilson 95 % interval and its mean error in the before run's bootstrap 95 % interval of the mean
(a change that should cost nothing, such as issue 14's gated schedule, must stay inside both; the table says
on which side a scenario outside lies: ``no: better``, nothing worse, or ``no: worse``); and, where
the rows count them (``expert_cpu_s``), the experts' CPU seconds per landing. Writes ``before_after.json`` and
``before_after.md`` to ``--out`` (default: the after folder), prints the table and ends with

    within_ci=<scenarios inside both intervals>/<scenarios> expert_cpu_change_pct=<after vs before, all trials>
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np

from experiments.analysis import robustness, stats

log = logging.getLogger("before_after")


def scenarios_dir(run: Path) -> Path:
    """Where a run's scenario folders are: ``run/scenarios`` (a benchmark's --out), or ``run`` itself (a copy of
    its small files with the scenario folders at the top)."""
    return run / "scenarios" if (run / "scenarios").is_dir() else run


def _run_folder(text: str) -> Path:
    path = Path(text)
    if not any(scenarios_dir(path).glob("*/trials.jsonl")):
        raise argparse.ArgumentTypeError(f"{text}: not a benchmark output folder (no scenarios/NAME/trials.jsonl)")
    return path


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m experiments.before_after", description=__doc__.splitlines()[0])
    p.add_argument("--before", type=_run_folder, required=True, help="the benchmark run before the change")
    p.add_argument("--after", type=_run_folder, required=True, help="the run after it (the same suite)")
    p.add_argument("--model", default="dual", help="the model compared (default dual)")
    p.add_argument("--out", type=Path, default=None, help="where to write (default: the --after folder)")
    return p.parse_args(argv)


def _rows(run: Path, scenario: str, model: str) -> dict[str, dict]:
    path = scenarios_dir(run) / scenario / "trials.jsonl"
    return {r["trial"]: r for r in stats.load_rows(path) if r["model"] == model} if path.exists() else {}


def expert_cpu_s(row: dict) -> float | None:
    """The experts' CPU seconds of one landing (all experts together); None if the row does not count them."""
    cpu = row.get("expert_cpu_s")
    return float(sum(cpu.values())) if isinstance(cpu, dict) and cpu else None


def _side(rows: list[dict]) -> dict:
    errors = np.array([stats.stat_error(r) for r in rows])
    landed = [r["error_m"] for r in rows if stats.is_success(r)]
    cpu = [expert_cpu_s(r) for r in rows]
    wins = sum(map(stats.is_success, rows))
    return {"success": wins, "success_ci95": robustness.wilson_ci(wins, len(rows)),
            "mean_error_m": float(errors.mean()), "mean_error_ci95": stats.bootstrap_ci_mean(errors.tolist()),
            "mean_success_error_m": float(np.mean(landed)) if landed else None,
            "max_error_m": float(max(r["error_m"] for r in rows)),
            "expert_cpu_s": float(np.mean(cpu)) if cpu and None not in cpu else None}


def inside_before(r: dict) -> bool:
    """The after run's success rate and mean error inside the before run's 95 % intervals."""
    b, a, n = r["before"], r["after"], r["n"]
    lo, hi = b["success_ci95"]
    elo, ehi = b["mean_error_ci95"]
    eps = 1e-9  # float rounding: Wilson's upper bound for n of n is 1 - 1e-16
    return lo - eps <= a["success"] / n <= hi + eps and elo - eps <= a["mean_error_m"] <= ehi + eps


def outside_side(r: dict) -> str:
    """``yes`` (inside both of the before run's intervals), else on which side the after run lies outside:
    ``no: better`` (more landings or a lower mean error, nothing worse) or ``no: worse``."""
    if r["inside_before_ci95"]:
        return "yes"
    b, a, n = r["before"], r["after"], r["n"]
    eps = 1e-9
    no_worse = a["success"] / n >= b["success_ci95"][0] - eps and a["mean_error_m"] <= b["mean_error_ci95"][1] + eps
    return "no: better" if no_worse else "no: worse"


def cpu_change_pct(result: dict) -> float | None:
    """After against before, % of the experts' CPU seconds over every paired trial that counts them."""
    pairs = [(r["before"]["expert_cpu_s"] * r["n"], r["after"]["expert_cpu_s"] * r["n"]) for r in result.values()
             if r["before"]["expert_cpu_s"] is not None and r["after"]["expert_cpu_s"] is not None]
    before = sum(b for b, _ in pairs)
    return 100.0 * (sum(a for _, a in pairs) - before) / before if before > 0 else None


def compare(before: Path, after: Path, model: str) -> dict:
    """{scenario: {n, before: {...}, after: {...}, wilcoxon_p}} over the scenarios both runs flew."""
    out = {}
    for folder in sorted(p for p in scenarios_dir(after).iterdir() if p.is_dir()):
        a, b = _rows(before, folder.name, model), _rows(after, folder.name, model)
        trials, ea, eb = stats.paired_errors(a, b)
        if trials:
            r = {"n": len(trials), "before": _side([a[t] for t in trials]), "after": _side([b[t] for t in trials]),
                 "wilcoxon_p": stats.wilcoxon_p(ea, eb)}
            out[folder.name] = {**r, "inside_before_ci95": inside_before(r)}
    return out


def _m(x) -> str:
    return "-" if x is None else f"{x:.2f}"


def table(result: dict, model: str) -> str:
    lines = [f"| scenario (`{model}`) | n | landed before / after | mean error, m (paper's rule) before / after | "
             "mean error where landed, m before / after | max error, m before / after | Wilcoxon p | "
             "after inside before's 95 % intervals | expert CPU s per landing before / after |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, r in result.items():
        b, a = r["before"], r["after"]
        p = "-" if r["wilcoxon_p"] is None else f"{r['wilcoxon_p']:.3g}"
        lines.append(f"| {name} | {r['n']} | {b['success']} / {a['success']} | {_m(b['mean_error_m'])} / "
                     f"{_m(a['mean_error_m'])} | {_m(b['mean_success_error_m'])} / {_m(a['mean_success_error_m'])} | "
                     f"{_m(b['max_error_m'])} / {_m(a['max_error_m'])} | {p} | "
                     f"{outside_side(r)} | "
                     f"{_m(b['expert_cpu_s'])} / {_m(a['expert_cpu_s'])} |")
    return "\n".join(lines) + "\n"


def summary_line(result: dict) -> str:
    """The run's last line (module docstring)."""
    change = cpu_change_pct(result)
    inside = sum(r["inside_before_ci95"] for r in result.values())
    return (f"within_ci={inside}/{len(result)} expert_cpu_change_pct="
            + ("nan" if change is None else f"{change:.1f}") + "\n")


def main(a: argparse.Namespace) -> dict:
    result = compare(a.before, a.after, a.model)
    if not result:
        raise SystemExit(f"no scenario has trials of {a.model!r} in both {a.before} and {a.after}")
    out = a.out or a.after
    out.mkdir(parents=True, exist_ok=True)
    doc = {"before": str(a.before), "after": str(a.after), "model": a.model, "scenarios": result}
    doc["expert_cpu_change_pct"] = cpu_change_pct(result)
    (out / "before_after.json").write_text(json.dumps(doc, indent=1) + "\n")
    (out / "before_after.md").write_text(table(result, a.model) + "\n" + summary_line(result))
    sys.stdout.write(table(result, a.model) + summary_line(result))
    return result


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    main(parse_args())
