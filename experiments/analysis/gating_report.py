"""The gates' part of a benchmark report (issue 13): every gate against the paper's and against the oracle,
frame by frame and landing by landing, and the issue's targets, from results.json alone.

A gate *beats* the paper's in a scenario when the paired two-sided Wilcoxon p of the statistical errors
(results.json's ``wilcoxon_vs_dual``) is below ``ALPHA`` and its mean error is the lower; it is *worse* when
p < ALPHA the other way. The best deployable gate is the one (oracle excluded) with the lowest mean error over
all scenarios; the targets ask it to be within ``ORACLE_MARGIN`` of the oracle's mean error in every scenario.
"""
from __future__ import annotations

from typing import Mapping

import numpy as np

PAPER = "dual"  # the paper's gate: the baseline of every p-value
ORACLE = "dual:oracle"  # the upper bound (harness only)
PRIOR = "dual:prior"
CHALLENGERS = ("dual:uncertainty", "dual:learned", "dual:prior")  # the new gates
ALPHA = 0.05  # significance of a paired difference
ORACLE_MARGIN = 0.25  # the best deployable gate's mean error may exceed the oracle's by this fraction
PRIOR_TWIN_SUCCESS = 0.95  # the prior gate's share of twin-pad trials landed on the right pad


def applies(models: list[str]) -> bool:
    """Whether a report's models hold gates to compare (the oracle or one of the new gates)."""
    return ORACLE in models or any(m in models for m in CHALLENGERS)


def family(settings: Mapping) -> str | None:
    """The target family of a scenario: twin pad, unseen style, night or rain; None for the others."""
    if settings.get("twin_pad"):
        return "twin pad"
    if settings.get("pad_style"):
        return "unseen style"
    if settings.get("weather") in ("night", "rain"):
        return "night or rain"
    return None


def verdict(sc: Mapping, model: str) -> str:
    """``better``, ``worse`` or ``same`` than the paper's gate in one scenario (module docstring)."""
    p = sc.get("wilcoxon_vs_dual", {}).get(model)
    mine, paper = sc["models"][model]["mean_error_m"], sc["models"].get(PAPER, {}).get("mean_error_m")
    if p is None or mine is None or paper is None or p >= ALPHA or mine == paper:
        return "same"
    return "better" if mine < paper else "worse"


def _f(x, digits: int = 2) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def _gates(res: dict, models: list[str]) -> list[str]:
    return [m for m in models if m.startswith(PAPER)]


def best_deployable(res: dict, models: list[str]) -> str | None:
    """The deployable gate with the lowest mean error over the scenarios it flew (None without any)."""
    means = {}
    for m in _gates(res, models):
        errs = [sc["models"][m]["mean_error_m"] for sc in res["scenarios"].values()
                if m in sc["models"] and sc["models"][m]["n"]]
        if m != ORACLE and errs:
            means[m] = float(np.mean(errs))
    return min(means, key=means.get) if means else None


def _against_paper(res: dict, gates: list[str]) -> list[str]:
    others = [m for m in gates if m != PAPER]
    lines = ["| scenario | " + " | ".join(f"`{m}`" for m in [PAPER, *others]) + " |", "|---" * (len(others) + 2) + "|"]
    for name, sc in res["scenarios"].items():
        cells = [_f(sc["models"].get(PAPER, {}).get("mean_error_m"))]
        for m in others:
            d = sc["models"].get(m)
            if not d or not d["n"]:
                cells.append("")
                continue
            p, v = sc.get("wilcoxon_vs_dual", {}).get(m), verdict(sc, m)
            cells.append(f"{_f(d['mean_error_m'])} (p {_f(p, 3)}{', ' + v if v != 'same' else ''})")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def _frame_level(res: dict, gates: list[str]) -> list[str]:
    lines = ["| scenario | " + " | ".join(f"`{m}`" for m in gates) + " |", "|---" * (len(gates) + 1) + "|"]
    for name, sc in res["scenarios"].items():
        cells = []
        for m in gates:
            d = sc["models"].get(m) or {}
            a, r = d.get("gate_agreement"), d.get("gate_regret_px")
            cells.append("" if a is None and r is None else f"{_f(a)} / {_f(r, 1)}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def target_lines(res: dict, models: list[str]) -> list[str]:
    """The issue's three targets, each said met or not, with what decided it."""
    lines = []
    wins: dict[str, list[str]] = {}
    worse: list[str] = []
    for name, sc in res["scenarios"].items():
        for m in CHALLENGERS:
            if m in sc["models"] and sc["models"][m]["n"]:
                v = verdict(sc, m)
                if v == "better":
                    wins.setdefault(family(sc["settings"]) or "other", []).append(f"{name} ({m})")
                elif v == "worse":
                    worse.append(f"{name} ({m})")
    fams = sorted({family(sc["settings"]) for sc in res["scenarios"].values()} - {None})
    beaten = [f for f in fams if wins.get(f)]
    lines.append(f"- A new gate beats the paper's (p < {ALPHA}) in every target family "
                 f"({', '.join(fams) or 'none flown'}): {'met' if fams and beaten == fams else 'NOT met'}; wins: "
                 + ("; ".join(f"{f}: {', '.join(w)}" for f, w in sorted(wins.items())) or "none")
                 + f"; significantly worse: {', '.join(worse) or 'nowhere'}.")
    if ORACLE in models:
        lines.append(oracle_bound_line(res, fams))
    twin = [sc["models"][PRIOR] for sc in res["scenarios"].values()
            if sc["settings"].get("twin_pad") and PRIOR in sc["models"] and sc["models"][PRIOR]["n"]]
    if twin:
        n = sum(d["n"] for d in twin)
        ok = sum(round(d["success_rate"] * d["n"]) for d in twin)
        lines.append(f"- `{PRIOR}` lands on the right pad in >= {PRIOR_TWIN_SUCCESS:.0%} of twin-pad trials: "
                     f"{ok}/{n}, {'met' if ok >= PRIOR_TWIN_SUCCESS * n else 'NOT met'}.")
    best = best_deployable(res, models)
    if best and ORACLE in models:
        over = []
        for name, sc in res["scenarios"].items():
            b, o = sc["models"].get(best), sc["models"].get(ORACLE)
            if b and o and b["n"] and o["n"] and b["mean_error_m"] > (1 + ORACLE_MARGIN) * o["mean_error_m"]:
                over.append(f"{name} ({_f(b['mean_error_m'])} against {_f(o['mean_error_m'])} m)")
        lines.append(f"- The best deployable gate, `{best}`, is within {ORACLE_MARGIN:.0%} of the oracle's mean error "
                     f"in every scenario: {'met' if not over else 'NOT met: ' + ', '.join(over)}.")
    return lines


def oracle_bound_line(res: dict, fams: list[str]) -> str:
    """What the upper bound itself does against the paper's gate in each target family: a family where even the
    oracle (the expert whose box is nearest the true pad, every frame) is not significantly better is one that
    no gate choosing between these experts' boxes can be expected to win: the experts, not the gate, decide it."""
    cells, won = [], []
    for f in fams:
        ps = []
        for name, sc in res["scenarios"].items():
            if family(sc["settings"]) == f and ORACLE in sc["models"] and sc["models"][ORACLE]["n"]:
                v = verdict(sc, ORACLE)
                ps.append(f"{name} p {_f(sc.get('wilcoxon_vs_dual', {}).get(ORACLE), 3)}"
                          + ("" if v == "same" else f", {v}"))
                if v == "better" and f not in won:
                    won.append(f)
        if ps:
            cells.append(f"{f}: {'; '.join(ps)}")
    return (f"- The bound: `{ORACLE}` beats the paper's gate (p < {ALPHA}) in "
            f"{', '.join(won) or 'no target family'} ({' | '.join(cells) or 'none flown'}).")


def fewest_decisive_wins(n: int, alpha: float = ALPHA) -> int | None:
    """The fewest trials of ``n`` paired ones that a gate must land where the paper's fails (failing none
    the other way) for an exact two-sided sign test to give p < ``alpha``; None if even ``n`` do not."""
    for k in range(1, n + 1):
        if 2.0 * 0.5 ** k < alpha:
            return k
    return None


def power_line(res: dict) -> str:
    """How many landings won make a difference significant at the scenarios' size (why 10 trials are few)."""
    ns = sorted({d["n"] for sc in res["scenarios"].values() for d in sc["models"].values() if d["n"]})
    if not ns:
        return ""
    k = fewest_decisive_wins(ns[-1])
    need = f"at least {k} of them" if k else "more trials than were flown"
    return (f"How much a gate can show at this size: with {ns[-1]} paired trials, a gate whose whole advantage "
            f"is landing trials that the paper's gate fails is significant (exact two-sided sign test, "
            f"p < {ALPHA}) only if it lands {need} and fails none that the paper's gate lands.")


def lines(res: dict, models: list[str]) -> list[str]:
    """The report's section on the gates."""
    gates = _gates(res, models)
    return ["## The gates", "",
            f"Mean error (the paper's rule), m; in brackets the paired Wilcoxon p against `{PAPER}` (the paper's "
            f"gate), and whether the gate is better or worse at p < {ALPHA}.", "", *_against_paper(res, gates), "",
            "Frame by frame: the share of frames where the gate picked the oracle's expert / its mean regret, px "
            "(the chosen box's centre error minus the oracle box's).", "", *_frame_level(res, gates), "",
            "### Targets", "", *target_lines(res, models), "", power_line(res), ""]
