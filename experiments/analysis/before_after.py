"""A change measured on the benchmark: the same scenarios' paired trials before and after it.

    python -m experiments.before_after --before runs/benchmark --after runs/fix [--model dual] [--out DIR]

``--before`` and ``--after`` are benchmark output folders (``scenarios/<name>/trials.jsonl``, as
docs/results/benchmark too, or a copy with the scenario folders at the top; the after run
is typically ``experiments.benchmark --scenarios ...`` of the same suite, so its trials are the before run's:
same cities, starts and wind draws). For each scenario in both, the trials flown in both are paired by name:
success counts, mean error by the paper's rule (a failure counts max(error, 10 m)), mean error where it
landed, and the Wilcoxon signed-rank p of the paired errors. Writes ``before_after.json`` and
``before_after.md`` to ``--out`` (default: the after folder) and prints the table.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np

from experiments.analysis import stats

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


def _side(rows: list[dict]) -> dict:
    errors = np.array([stats.stat_error(r) for r in rows])
    landed = [r["error_m"] for r in rows if stats.is_success(r)]
    return {"success": sum(map(stats.is_success, rows)), "mean_error_m": float(errors.mean()),
            "mean_success_error_m": float(np.mean(landed)) if landed else None,
            "max_error_m": float(max(r["error_m"] for r in rows))}


def compare(before: Path, after: Path, model: str) -> dict:
    """{scenario: {n, before: {...}, after: {...}, wilcoxon_p}} over the scenarios both runs flew."""
    out = {}
    for folder in sorted(p for p in scenarios_dir(after).iterdir() if p.is_dir()):
        a, b = _rows(before, folder.name, model), _rows(after, folder.name, model)
        trials, ea, eb = stats.paired_errors(a, b)
        if trials:
            out[folder.name] = {"n": len(trials), "before": _side([a[t] for t in trials]),
                                "after": _side([b[t] for t in trials]), "wilcoxon_p": stats.wilcoxon_p(ea, eb)}
    return out


def _m(x) -> str:
    return "-" if x is None else f"{x:.2f}"


def table(result: dict, model: str) -> str:
    lines = [f"| scenario (`{model}`) | n | landed before / after | mean error, m (paper's rule) before / after | "
             "mean error where landed, m before / after | max error, m before / after | Wilcoxon p |",
             "|---|---|---|---|---|---|---|"]
    for name, r in result.items():
        b, a = r["before"], r["after"]
        p = "-" if r["wilcoxon_p"] is None else f"{r['wilcoxon_p']:.3g}"
        lines.append(f"| {name} | {r['n']} | {b['success']} / {a['success']} | {_m(b['mean_error_m'])} / "
                     f"{_m(a['mean_error_m'])} | {_m(b['mean_success_error_m'])} / {_m(a['mean_success_error_m'])} | "
                     f"{_m(b['max_error_m'])} / {_m(a['max_error_m'])} | {p} |")
    return "\n".join(lines) + "\n"


def main(a: argparse.Namespace) -> dict:
    result = compare(a.before, a.after, a.model)
    if not result:
        raise SystemExit(f"no scenario has trials of {a.model!r} in both {a.before} and {a.after}")
    out = a.out or a.after
    out.mkdir(parents=True, exist_ok=True)
    doc = {"before": str(a.before), "after": str(a.after), "model": a.model, "scenarios": result}
    (out / "before_after.json").write_text(json.dumps(doc, indent=1) + "\n")
    (out / "before_after.md").write_text(table(result, a.model))
    sys.stdout.write(table(result, a.model))
    return result


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    main(parse_args())
