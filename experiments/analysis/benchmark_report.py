"""The benchmark's report: ``report.md`` (the table, the goal, what breaks) and ``heatmap.png``,
both from results.json and the scenarios' trial rows."""
from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np

from experiments.analysis import gating_report, stats
from experiments.landing.diagnosis import CAUSES

GOAL_SUCCESS = 0.95  # dual's success rate in every family but the excused ones
GOAL_ERROR_M = 0.3  # dual's mean touchdown error where it lands, m
EXCUSED_WIND_MPS = 12.0  # the families the goal excuses: twin pad, and wind from this speed up
WORST = 3  # failed trials listed per scenario


def models_of(res: dict) -> list[str]:
    seen: dict[str, None] = {}
    for sc in res["scenarios"].values():
        seen.update(dict.fromkeys(sc["models"]))
    return list(seen)


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.0f} %"


def _m(x) -> str:
    return "-" if x is None else f"{x:.2f}"


def _table(res: dict, models: list[str], cell) -> list[str]:
    lines = ["| scenario | " + " | ".join(f"`{m}`" for m in models) + " |", "|---" * (len(models) + 1) + "|"]
    for name, sc in res["scenarios"].items():
        cells = [cell(sc["models"][m]) if m in sc["models"] and sc["models"][m]["n"] else "" for m in models]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def excused(settings: Mapping) -> bool:
    """Whether the goal excuses a scenario (a twin pad, or wind of 12 m/s and more)."""
    return bool(settings.get("twin_pad")) or float(settings.get("wind", 0) or 0) >= EXCUSED_WIND_MPS


def goal_lines(res: dict) -> list[str]:
    lines = ["| scenario | dual success | mean error where it lands, m | decoy landings | goal |",
             "|---|---|---|---|---|"]
    for name, sc in res["scenarios"].items():
        d = sc["models"].get("dual")
        if not d or not d["n"]:
            continue
        free = excused(sc["settings"])
        ok = ((free or d["success_rate"] >= GOAL_SUCCESS)
              and (d["mean_success_error_m"] is None or d["mean_success_error_m"] <= GOAL_ERROR_M)
              and (sc["settings"].get("twin_pad") or d["decoy_landings"] == 0))
        lines.append(f"| {name} | {_pct(d['success_rate'])} | {_m(d['mean_success_error_m'])} | "
                     f"{d['decoy_landings']} | {'met' if ok else 'NOT met'}{' (excused from 95 %)' if free else ''} |")
    return lines


def cause_lines(res: dict, models: list[str]) -> list[str]:
    keys = [*CAUSES, "unknown"]
    lines = ["| model | failures | " + " | ".join(CAUSES.get(k, k) for k in keys) + " |",
             "|---" * (len(keys) + 2) + "|"]
    for m in models:
        total = {k: 0 for k in keys}
        for sc in res["scenarios"].values():
            for k, n in sc["models"].get(m, {}).get("failure_causes", {}).items():
                total[k] = total.get(k, 0) + n
        lines.append(f"| `{m}` | {sum(total.values())} | " + " | ".join(str(total[k]) for k in keys) + " |")
    return lines


def worst_lines(res: dict, rows: Mapping[str, list[dict]], model: str = "dual") -> list[str]:
    lines = []
    for name, sc in res["scenarios"].items():
        nums = sc["models"].get(model)
        failed = sorted((r for r in rows.get(name, []) if r["model"] == model and not stats.is_success(r)),
                        key=stats.stat_error, reverse=True)
        if not nums or not failed:
            continue
        causes = ", ".join(f"{n} {CAUSES.get(k, k)}" for k, n in nums["failure_causes"].items())
        lines.append(f"- **{name}**: {len(failed)} of {nums['n']} failed ({causes}). Worst:")
        for r in failed[:WORST]:
            err = r.get("error_m")
            where = f"{err:.1f} m off" if isinstance(err, (int, float)) and np.isfinite(err) else "no position"
            lines.append(f"  - {r['trial']} (z0 {r.get('z0', 0):.0f} m, city {r.get('scene_seed')}): "
                         f"{r['outcome']}, {where}: {r.get('reason') or '-'}")
    return lines or [f"- `{model}` did not fail in any scenario."]


def write(out: Path, res: dict, rows: Mapping[str, list[dict]]) -> None:
    models = models_of(res)
    hours = res["wall_time_s"] / 3600
    lines = ["# Robustness benchmark", "",
             f"Suite `{res['suite']}`: {len(res['scenarios'])} scenarios, "
             f"{sum(sc['models'][m]['n'] for sc in res['scenarios'].values() for m in sc['models'])} landings, "
             f"{hours:.1f} h of wall time over {res['sessions']} session(s). A failure counts max(error, "
             f"{res['failure_penalty_m']:.0f} m) (the paper's rule); `results.json` has every number.", "",
             "## Success rate", "", *_table(res, models, lambda d: f"{_pct(d['success_rate'])} "
                                                                   f"[{_pct(d['success_ci95'][0])}-{_pct(d['success_ci95'][1])}]"),
             "", "Wilson 95 % intervals in brackets.", "",
             "## Mean touchdown error, m: all trials (paper's rule) / successes only", "",
             *_table(res, models, lambda d: f"{_m(d['mean_error_m'])} / {_m(d['mean_success_error_m'])}"), "",
             "## The goal", "",
             f"dual lands in >= {GOAL_SUCCESS:.0%} of trials in every family but twin pad and "
             f"{EXCUSED_WIND_MPS:.0f} m/s wind, within {GOAL_ERROR_M} m on average where it lands, and never on a "
             "twin pad outside the twin-pad family.", "", *goal_lines(res), "",
             "## What breaks", "",
             "Causes from each failed trial's frames against the sim's truth (`experiments.landing.diagnosis`).", "",
             *cause_lines(res, models), "", "### dual's failures", "", *worst_lines(res, rows), ""]
    if gating_report.applies(models):
        lines += gating_report.lines(res, models)
    (out / "report.md").write_text("\n".join(lines))
    heatmap(out / "heatmap.png", res, models)


def heatmap(path: Path, res: dict, models: list[str]) -> None:
    """Success rate and mean error (paper's rule), scenario x model; blank where a model did not fly."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    names = list(res["scenarios"])
    rate = np.full((len(names), len(models)), np.nan)
    err = np.full_like(rate, np.nan)
    for i, name in enumerate(names):
        for j, m in enumerate(models):
            d = res["scenarios"][name]["models"].get(m)
            if d and d["n"]:
                rate[i, j], err[i, j] = d["success_rate"], d["mean_error_m"]
    fig = Figure(figsize=(4 + 2.4 * len(models), 1.2 + 0.42 * len(names)))
    FigureCanvasAgg(fig)  # never pyplot: no global backend or figure registry (safe in tests and threads)
    axes = fig.subplots(1, 2)
    for ax, data, title, fmt, cmap, vmax in ((axes[0], rate, "success rate", "{:.0%}", "RdYlGn", 1.0),
                                             (axes[1], err, "mean error, m (failure = 10 m)", "{:.2f}", "RdYlGn_r",
                                              stats.FAILURE_PENALTY_M)):
        ax.imshow(np.ma.masked_invalid(data), cmap=cmap, vmin=0.0, vmax=vmax, aspect="auto")
        ax.set_xticks(range(len(models)), models, rotation=30, ha="right")
        ax.set_yticks(range(len(names)), names)
        ax.set_title(title)
        for (i, j), v in np.ndenumerate(data):
            if np.isfinite(v):
                ax.text(j, i, fmt.format(v), ha="center", va="center", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
