"""``report.md`` of a landing-trials run: our numbers beside the paper's.

:func:`write_report` writes, from :func:`experiments.analysis.stats.summarize`'s
result (plus the harness's ``wall_time_s`` and ``config``) and the rows:

- the paper's Table 1 (Model | Mean Error (m) | Std Dev (m)) with the
  paper's values beside ours, then success rate, median, max, mean over
  successes only, bootstrap 95 % CI of the mean and n;
- the Wilcoxon p-values beside the paper's; a per-altitude table;
- findings: each of the paper's claims checked against our data, worded as
  agreeing or disagreeing from the numbers, never hard-coded;
- the list of failures, the wall time, the configuration and the figures.

Command line (rebuilds figures, a video and the report of a finished run
from its ``trials.jsonl``, reading ``config``/``wall_time_s`` from its
``results.json`` if there is one; writes only ``figures/`` and ``report.md``)::

    python -m experiments.report RUN_DIR [--models dual near far] [--n-boot 10000] [--seed 0]
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import os
from pathlib import Path
from typing import Sequence

import numpy as np

from experiments.analysis import stats
from common.argtypes import non_negative_int, positive_int
from experiments.analysis.stats import PAPER, altitude_key, is_success, paper_wilcoxon, stat_error
from services.fusion.core import MODES

log = logging.getLogger("report")

ALPHA_STRONG = PAPER["alpha_strong"]
ALPHA = PAPER["alpha"]
NOMINAL_MAX_Z0_M = 90.0  # the paper's "nominal altitudes" are starts of 70-90 m
HIGH_Z0_M = 110.0  # the paper's long-range start altitude
PAPER_N = PAPER["n"]
NAMES = {"dual": "Dual-Expert", "near": "Near-range Expert", "far": "Far-range Expert"}
TABLE1_HEADER = ("| Model | Mean Error (m) | Std Dev (m) | Paper Mean (m) | Paper Std (m) | Success | "
                 "Median (m) | Max (m) | Mean, successes only (m) | 95% CI of mean (m) | n |")


# -- formatting ----------------------------------------------------------------------


def fmt(v, digits: int = 2) -> str:
    """A number with ``digits`` decimals, "—" for None/NaN."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    return f"{v:.{digits}f}"


def fmt_p(p) -> str:
    return "—" if p is None else f"{p:.4f}"


def model_name(m: str) -> str:
    """Display name as in the paper, with the configuration's key for machines (and tests) to read."""
    return f"{NAMES[m]} (`{m}`)" if m in NAMES else f"`{m}`"


def cell(text) -> str:
    """Text safe inside a Markdown table cell."""
    return str(text).replace("|", "\\|").replace("\n", " ")


def _pair(results: dict, a: str, b: str) -> tuple[float | None, int]:
    """Our p-value and paired n for models a and b in either order."""
    for key in (f"{a}_vs_{b}", f"{b}_vs_{a}"):
        if key in results.get("wilcoxon", {}):
            return results["wilcoxon"][key], results.get("paired_n", {}).get(key, 0)
    return None, 0


# -- sections ------------------------------------------------------------------------


def table1(results: dict) -> list[str]:
    """The paper's Table 1 with our numbers first and the paper's beside them."""
    lines = [TABLE1_HEADER, "|" + "---|" * TABLE1_HEADER.count(" | ") + "---|"]
    for m, s in results["models"].items():
        paper = PAPER.get(m, {})
        ci = s.get("ci95_mean_m")
        rate = "—" if s.get("success_rate") is None else f"{s['success_rate']:.0%}"
        lines.append("| " + " | ".join([
            model_name(m), fmt(s.get("mean_error_m")), fmt(s.get("std_error_m")),
            fmt(paper.get("mean")), fmt(paper.get("std")), rate, fmt(s.get("median_error_m")),
            fmt(s.get("max_error_m")), fmt(s.get("mean_error_success_only_m")),
            "—" if not ci else f"[{fmt(ci[0])}, {fmt(ci[1])}]", str(s.get("n", 0))]) + " |")
    return lines


def wilcoxon_table(results: dict) -> list[str]:
    lines = ["| Comparison | p (ours) | paired trials | p (paper) | ours significant at 0.05 |", "|---|---|---|---|---|"]
    for key, p in results.get("wilcoxon", {}).items():
        a, b = key.split("_vs_", 1)
        sig = "—" if p is None else ("yes" if p < ALPHA else "no")
        lines.append(f"| {a} vs {b} | {fmt_p(p)} | {results.get('paired_n', {}).get(key, 0)} | "
                     f"{fmt_p(paper_wilcoxon(a, b))} | {sig} |")
    return lines


def altitude_table(results: dict) -> list[str]:
    models = list(results["models"])
    alts = sorted({k for s in results["models"].values() for k in s.get("by_altitude", {})},
                  key=lambda k: (k == "?", float(k) if k != "?" else 0.0))
    lines = ["| z0 (m) | " + " | ".join(models) + " |", "|---|" + "---|" * len(models)]
    for k in alts:
        cells = []
        for m in models:
            g = results["models"][m].get("by_altitude", {}).get(k)
            cells.append("—" if g is None else
                         f"{fmt(g['mean_error_m'])} ± {fmt(g['std_error_m'])} "
                         f"({round(g['success_rate'] * g['n'])}/{g['n']} landed)")
        lines.append(f"| {k} | " + " | ".join(cells) + " |")
    return lines


def failure_table(rows: Sequence[dict], models: Sequence[str]) -> list[str]:
    bad = sorted((r for r in rows if r.get("model") in models and not is_success(r)),
                 key=lambda r: (r.get("index", 0), str(r.get("trial")), list(models).index(r["model"])))
    if not bad:
        return ["No failures: every trial of every model touched down."]
    lines = ["| Trial | Model | z0 (m) | Outcome | Error where it ended (m) | Counted as (m) | Reason |",
             "|---|---|---|---|---|---|---|"]
    for r in bad:
        err = stats._finite(r.get("error_m"))
        lines.append(f"| {cell(r.get('trial'))} | {cell(r['model'])} | {altitude_key(r.get('z0'))} | "
                     f"{cell(r.get('outcome', '?'))} | {fmt(err)} | {fmt(stat_error(r))} | {cell(r.get('reason', ''))} |")
    return lines


def _paper(stat: str) -> str:
    """The paper's ``stat`` of each model, as the report quotes it: ``dual 2.53, near 5.53, far 5.60``."""
    return ", ".join(f"{m} {PAPER[m][stat]:.2f}" for m in MODES)


def _verdict(agrees: bool) -> str:
    return "**Agrees** with the paper" if agrees else "**Disagrees** with the paper"


def _subset_mean(rows: Sequence[dict], model: str, keep) -> tuple[float | None, int]:
    e = [stat_error(r) for r in rows if r.get("model") == model and keep(stats._finite(r.get("z0")))]
    return (float(np.mean(e)) if e else None), len(e)


def _ranking_findings(results: dict) -> list[str]:
    ms = {m: s for m, s in results["models"].items() if s.get("mean_error_m") is not None}
    if "dual" not in ms or len(ms) < 2:
        return []
    best_mean = min(ms, key=lambda m: ms[m]["mean_error_m"])
    best_std = min(ms, key=lambda m: ms[m]["std_error_m"])
    means = ", ".join(f"{m} {fmt(s['mean_error_m'])} m" for m, s in ms.items())
    stds = ", ".join(f"{m} {fmt(s['std_error_m'])} m" for m, s in ms.items())
    return [f"{_verdict(best_mean == 'dual')} that the dual model has the lowest mean error: "
            f"lowest is {best_mean} ({means}; paper: {_paper('mean')} m).",
            f"{_verdict(best_std == 'dual')} that the dual model has the smallest spread: "
            f"smallest std is {best_std} ({stds}; paper: {_paper('std')} m)."]


def _failure_findings(results: dict, rows: Sequence[dict]) -> list[str]:
    out = []
    dual = results["models"].get("dual")
    if dual and dual.get("n"):
        landed = round(dual["success_rate"] * dual["n"])
        out.append(f"{_verdict(landed == dual['n'])} that the dual model completes every trial: "
                   f"it landed {landed} of {dual['n']}.")
    near = results["models"].get("near")
    high = (near or {}).get("by_altitude", {}).get(altitude_key(HIGH_Z0_M))
    if near and near.get("n"):
        if high is None:
            out.append(f"Cannot check the paper's near-expert failure at {HIGH_Z0_M:g} m: this run has no such start.")
        else:
            landed = round(high["success_rate"] * high["n"])
            out.append(f"{_verdict(landed == 0)} that the near expert fails every {HIGH_Z0_M:g} m start "
                       f"(paper: {PAPER['near_high_lost'][0]} of {PAPER['near_high_lost'][1]} lost): it landed {landed} of {high['n']}.")
    far = results["models"].get("far")
    if far and far.get("n"):
        failed = sum(far.get("failures", {}).values())
        out.append(f"Far expert failures: {failed} of {far['n']} trials (paper: {PAPER['far_failures']} of {PAPER_N}, a second "
                   f"helipad-like rooftop at {HIGH_Z0_M:g} m).")
    if near and dual and near.get("n") and dual.get("n"):
        nominal = lambda z: z is not None and z <= NOMINAL_MAX_Z0_M  # noqa: E731
        nm, nn = _subset_mean(rows, "near", nominal)
        dm, dn = _subset_mean(rows, "dual", nominal)
        if nm is not None and dm is not None:
            out.append(f"{_verdict(nm <= dm)} that the near expert is the most accurate at nominal starts "
                       f"(z0 <= {NOMINAL_MAX_Z0_M:g} m): near {fmt(nm)} m over {nn}, dual {fmt(dm)} m over {dn}.")
    return out


def _wilcoxon_findings(results: dict) -> list[str]:
    out = []
    ms = results["models"]
    for other, alpha, paper_sig in (("far", ALPHA_STRONG, True), ("near", ALPHA, False)):
        if "dual" not in ms or other not in ms:
            continue
        p, n = _pair(results, "dual", other)
        if p is None:
            out.append(f"Dual vs {other}: no paired trials, no test.")
            continue
        sig = p < alpha
        lower = (ms["dual"]["mean_error_m"] or 0) < (ms[other]["mean_error_m"] or 0)
        direction = "dual lower" if lower else "dual not lower"
        # The paper's dual-vs-far claim is an improvement, so a significant difference the other way disagrees.
        agrees = (sig and lower) if paper_sig else not sig
        out.append(f"{_verdict(agrees)} on dual vs {other}: p = {fmt_p(p)} over {n} paired trials, "
                   f"{'significant' if sig else 'not significant'} at {alpha:g} ({direction} in mean); "
                   f"paper p = {fmt_p(paper_wilcoxon('dual', other))}, "
                   f"{'significant' if paper_sig else 'not significant'}.")
    return out


def findings(results: dict, rows: Sequence[dict]) -> list[str]:
    """The paper's claims, each checked against our numbers; one sentence each."""
    out = _ranking_findings(results) + _failure_findings(results, rows) + _wilcoxon_findings(results)
    n = max((s.get("n") or 0 for s in results["models"].values()), default=0)
    if n and n < PAPER_N:
        out.append(f"Only {n} trials per model (paper: {PAPER_N}); the tests have little power.")
    return out


def _link(out_dir: Path, name: str, path) -> str:
    rel = Path(os.path.relpath(Path(path), out_dir)).as_posix()
    return f"![{name}]({rel})" if rel.lower().endswith(".png") else f"[{name}]({rel})"


def figure_links(out_dir: Path, figures: dict) -> list[str]:
    lines = []
    for name, value in figures.items():
        if isinstance(value, (list, tuple)):
            lines.append(f"**{name}**: " + ", ".join(
                f"[{Path(p).stem}]({Path(os.path.relpath(Path(p), out_dir)).as_posix()})" for p in value))
        elif value is not None:
            lines.append(_link(out_dir, name, value))
        lines.append("")
    return lines


def wall_time_line(results: dict) -> str:
    wall = results.get("wall_time_s")
    if wall is None:
        return "Wall time: not recorded."
    return f"Measured wall time of the run: {wall:.1f} s ({wall / 60:.1f} min)."


# -- the report --------------------------------------------------------------------------


def write_report(out_dir: str | Path, results: dict, rows: Sequence[dict], figures: dict) -> Path:
    """Write ``<out_dir>/report.md`` and return its path.

    ``results`` is :func:`experiments.analysis.stats.summarize`'s dict, optionally with
    ``wall_time_s`` (s) and ``config`` (any JSON) added by the harness;
    ``figures`` maps a caption to a file (or a list of files, e.g. the
    per-trial tracks), linked relative to ``out_dir``.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = list(rows)
    models = list(results["models"])
    penalty = results.get("failure_penalty_m", stats.FAILURE_PENALTY_M)
    lines = [
        "# Landing trials: results", "",
        f"Touchdown error is the horizontal distance from the pad centre, m. As in the paper, failures enter "
        f"the statistics as large errors: a failed trial counts as max(error where it ended, {penalty:g} m). "
        f"95% CI: percentile bootstrap of the mean ({results.get('n_boot', '?')} resamples, "
        f"seed {results.get('seed', '?')}). Wilcoxon: two-sided signed-rank test on errors paired by trial.", "",
        "## Touchdown error (paper's Table 1)", "", *table1(results), "",
        "## Wilcoxon signed-rank tests", "", *wilcoxon_table(results), "",
        "## Findings against the paper", "", *(f"- {f}" for f in findings(results, rows)), "",
        "## By start altitude (mean ± std, m)", "", *altitude_table(results), "",
        "## Failures", "", *failure_table(rows, models), "",
        "## Run", "", wall_time_line(results), "",
        "Configuration:", "", "```json", json.dumps(results.get("config", {}), indent=2, default=str), "```", "",
        "## Figures", "", *figure_links(out_dir, figures),
    ]
    path = out_dir / "report.md"
    path.write_text("\n".join(lines).rstrip() + "\n")
    log.info("wrote %s", path)
    return path


# -- rebuild a finished run ---------------------------------------------------------------


def pick_video_trial(out_dir: Path, rows: Sequence[dict]) -> tuple[str, dict[str, Path]] | None:
    """First trial (by index) with recorded dual frames, and the frame dirs of each model that has them."""
    for r in sorted(rows, key=lambda r: (r.get("index", 0), str(r.get("trial")))):
        trial = str(r.get("trial"))
        if (out_dir / "frames" / "dual" / trial).is_dir():
            runs = {m: out_dir / "frames" / m / trial for m in MODES}
            return trial, {m: p for m, p in runs.items() if p.is_dir()}
    return None


def build(out_dir: str | Path, rows: Sequence[dict], models: Sequence[str], *, config=None,
          wall_time_s: float | None = None, n_boot: int = 10000, seed: int = 0) -> Path:
    """Statistics, every figure, a video (if frames were recorded) and ``report.md`` of one run."""
    from experiments.analysis import figures as figs
    from experiments.analysis.video import write_video

    out_dir = Path(out_dir)
    rows = list(rows)
    results = stats.summarize(rows, models, n_boot=n_boot, seed=seed)
    results["wall_time_s"] = wall_time_s
    results["config"] = config if config is not None else {}
    fig_dir = out_dir / "figures"
    figures = {"Touchdowns (paper's Fig. 2)": figs.fig_touchdowns(rows, models, None, fig_dir / "touchdowns.png")}
    if "dual" in models:
        figures["Expert hand-over (dual)"] = figs.fig_handover(rows, "dual", fig_dir / "handover.png", out_dir)
    figures["Per-trial tracks"] = figs.fig_tracks(rows, models, fig_dir, out_dir)
    picked = pick_video_trial(out_dir, rows)
    if picked:
        trial, runs = picked
        figures[f"Video of trial {trial}"] = write_video(fig_dir / f"video_{trial}.mp4", runs)
    return write_report(out_dir, results, rows, figures)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.report", description=__doc__.splitlines()[0])
    p.add_argument("run_dir", type=Path, help="a trials run's --out directory (holds trials.jsonl)")
    p.add_argument("--models", nargs="+", help="models to compare, in order (default: as they appear)")
    p.add_argument("--n-boot", type=positive_int("--n-boot"), default=10000, help="bootstrap resamples (default 10000)")
    p.add_argument("--seed", type=non_negative_int("--seed"), default=0, help="bootstrap seed (default 0)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    rows = stats.load_rows(args.run_dir / "trials.jsonl")
    models = args.models or list(dict.fromkeys(r.get("model") for r in rows))
    meta_path = args.run_dir / "results.json"
    meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
    path = build(args.run_dir, rows, models, config=meta.get("config"), wall_time_s=meta.get("wall_time_s"),
                 n_boot=args.n_boot, seed=args.seed)
    log.info("report: %s", path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
