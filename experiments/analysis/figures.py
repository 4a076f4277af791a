"""Figures of a landing-trials run (PNG, Agg, no display needed).

- :func:`fig_touchdowns`: the paper's Fig. 2: start positions coloured by
  start altitude, then one panel of touchdown points per model around the pad
  (red "H"), all touchdown panels on the same axes.
- :func:`fig_tracks`: per trial, the ground track (top view) and altitude
  against time of every model that flew it.
- :func:`fig_handover`: for the dual model, which expert the gate chose at
  which altitude, over all frames of all trials: where the hand-over happens.

Rows are ``trials.jsonl`` records; a row's track is its inline ``track`` list
if it has one, else the JSON file named by ``track_file`` (rows
``[t, x, y, z, agl, phase, expert]``), resolved by ``path_for_track``.
World frame: x east, y north, z up, metres. Figures are drawn on
:class:`matplotlib.figure.Figure` objects, never through pyplot, so that no
global backend or figure registry is touched (safe in tests and threads).
"""
from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from experiments.analysis.stats import is_success, stat_error

log = logging.getLogger("figures")

DPI = 120  # PNG resolution, dots per inch
MIN_HALF_SPAN_M = 2.0  # touchdown panels show at least +/- this around the pad, m
SPAN_MARGIN = 1.15  # touchdown panels extend this factor beyond the farthest point
ALT_BIN_M = 5.0  # altitude bin of the hand-over histogram, m
EXPERTS = ("far", "near", "none")  # categories of the gate's choice, as in track rows
EXPERT_COLOURS = {"far": "tab:orange", "near": "tab:green", "none": "tab:gray"}
MODEL_COLOURS = ("tab:blue", "tab:green", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:olive")
TITLES = {"dual": "Dual Expert", "near": "Near-range Expert", "far": "Far-range Expert"}

# Columns of a track row.
T, X, Y, Z, AGL, PHASE, EXPERT = range(7)

PathForTrack = Callable[[dict], "Path | str | None"] | Path | str | None


# -- helpers -------------------------------------------------------------------------


def _new_figure(width_in: float, height_in: float) -> Figure:
    fig = Figure(figsize=(width_in, height_in), dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI, format="png")
    log.info("wrote %s", path)
    return path


def _num(v) -> float:
    """``v`` as float, NaN when it is not a finite number (so plots skip it)."""
    try:
        f = float(v)
    except (TypeError, ValueError):
        return math.nan
    return f if math.isfinite(f) else math.nan


def model_title(model: str) -> str:
    return TITLES.get(model, model)


def model_colour(models: Sequence[str], model: str) -> str:
    return MODEL_COLOURS[list(models).index(model) % len(MODEL_COLOURS)]


def mark_pad(ax, helipad: Sequence[float], size: int = 16) -> None:
    """The paper's red "H" at the pad centre."""
    ax.text(helipad[0], helipad[1], "H", color="red", fontsize=size, fontweight="bold",
            ha="center", va="center", zorder=2)  # under the points, which matter more


def helipad_of(rows: Sequence[dict], helipad: Sequence[float] | None) -> list[float]:
    """The given pad, else the first row's ``helipad``; raises if neither is known."""
    if helipad is not None:
        return [float(helipad[0]), float(helipad[1])]
    for r in rows:
        if r.get("helipad") is not None:
            return [float(r["helipad"][0]), float(r["helipad"][1])]
    raise ValueError("no helipad given and none in the rows")


def trial_ids(rows: Sequence[dict]) -> list[str]:
    """Trial ids in order of ``index`` (then id), each once."""
    first: dict[str, dict] = {}
    for r in rows:
        first.setdefault(str(r.get("trial")), r)
    return sorted(first, key=lambda t: (first[t].get("index", 0), t))


def _resolve(row: dict, path_for_track: PathForTrack) -> Path | None:
    if callable(path_for_track):
        p = path_for_track(row)
        return None if p is None else Path(p)
    rel = row.get("track_file")
    if not rel:
        return None
    return Path(rel) if path_for_track is None else Path(path_for_track) / rel


def load_track(row: dict, path_for_track: PathForTrack = None) -> list[list]:
    """Track rows of one trial row; [] (logged) when it has none or its file cannot be read.

    ``path_for_track`` is a callable ``row -> path``, or the directory the
    row's relative ``track_file`` is under (the run's ``--out``), or None for
    paths relative to the working directory.
    """
    if isinstance(row.get("track"), list) and row["track"]:
        return row["track"]
    path = _resolve(row, path_for_track)
    if path is None:
        return []
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        log.warning("track of trial %s model %s unreadable (%s)", row.get("trial"), row.get("model"), e)
        return []
    if isinstance(data, dict):  # tolerate {"track": [...]} as well as a bare list
        data = data.get("track", [])
    return [r for r in data if isinstance(r, (list, tuple)) and len(r) >= 5]


def _column(track: list[list], i: int) -> np.ndarray:
    return np.array([_num(r[i]) for r in track])


# -- Fig. 2: starts and touchdowns ----------------------------------------------------------


def touchdown_point(row: dict) -> tuple[float, float] | None:
    """Horizontal point where the row's flight ended, None if unknown."""
    td = row.get("touchdown")
    if not td or len(td) < 2:
        return None
    x, y = _num(td[0]), _num(td[1])
    return None if math.isnan(x) or math.isnan(y) else (x, y)


def touchdown_half_span(rows: Sequence[dict], helipad: Sequence[float]) -> float:
    """Half-width of the shared touchdown axes: every point in view, at least MIN_HALF_SPAN_M, m."""
    far = [max(abs(p[0] - helipad[0]), abs(p[1] - helipad[1]))
           for p in (touchdown_point(r) for r in rows) if p is not None]
    return max(MIN_HALF_SPAN_M, SPAN_MARGIN * max(far, default=0.0))


def _plot_starts(ax, rows: Sequence[dict], helipad: Sequence[float]) -> None:
    starts: dict[str, tuple] = {}
    for r in rows:
        s = r.get("start")
        if s and len(s) >= 2:
            starts.setdefault(str(r.get("trial")), (_num(s[0]), _num(s[1]), _num(r.get("z0", s[2] if len(s) > 2 else None))))
    if starts:
        x, y, z = (np.array(v) for v in zip(*starts.values()))
        sc = ax.scatter(x, y, c=z, cmap="viridis", s=40, edgecolors="k", linewidths=0.5, zorder=3)
        ax.figure.colorbar(sc, ax=ax, label="start altitude z0 (m)")
        for trial, (xi, yi, _) in starts.items():
            ax.annotate(trial, (xi, yi), textcoords="offset points", xytext=(4, 4), fontsize=7)
    mark_pad(ax, helipad)
    ax.set_title(f"Initial positions ({len(starts)} trials)")
    ax.set_xlabel("x (m, east)")
    ax.set_ylabel("y (m, north)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)


def _plot_touchdowns(ax, rows: Sequence[dict], model: str, helipad: Sequence[float], half_span: float) -> None:
    ok = [touchdown_point(r) for r in rows if is_success(r)]
    bad = [touchdown_point(r) for r in rows if not is_success(r)]
    for pts, marker, colour, label in ((ok, "o", "tab:blue", "touchdown"), (bad, "x", "k", "failure (where it ended)")):
        pts = [p for p in pts if p is not None]
        if pts:
            ax.scatter(*zip(*pts), marker=marker, c=colour, s=45, label=label, zorder=3)
    mark_pad(ax, helipad)
    errors = [stat_error(r) for r in rows]
    mean = f"{np.mean(errors):.2f} m" if errors else "n/a"
    unplotted = sum(1 for r in rows if touchdown_point(r) is None)
    extra = f", {unplotted} without position" if unplotted else ""
    ax.set_title(f"{model_title(model)}: mean error {mean}\n"
                 f"({sum(map(is_success, rows))}/{len(rows)} landed{extra})", fontsize=10)
    ax.set_xlim(helipad[0] - half_span, helipad[0] + half_span)
    ax.set_ylim(helipad[1] - half_span, helipad[1] + half_span)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x (m, east)")
    ax.set_ylabel("y (m, north)")
    ax.grid(alpha=0.3)
    if ok or bad:
        ax.legend(fontsize=7, loc="upper right")


def fig_touchdowns(rows: Sequence[dict], models: Sequence[str], helipad: Sequence[float] | None,
                   path: str | Path) -> Path:
    """The paper's Fig. 2: start positions, then touchdown points of each model; returns ``path``.

    Touchdown panels share limits centred on the pad, so spreads compare by
    eye. Failures are drawn where the flight ended (x); their errors in the
    titles' means are the penalised ones of :func:`experiments.analysis.stats.stat_error`.
    ``helipad`` None takes the rows' pad.
    """
    rows = list(rows)
    pad = helipad_of(rows, helipad)
    chosen = [r for r in rows if r.get("model") in models]
    half_span = touchdown_half_span(chosen, pad)
    n_panels = 1 + len(models)
    ncols = 2 if n_panels <= 4 else 3
    nrows = math.ceil(n_panels / ncols)
    fig = _new_figure(5.0 * ncols, 4.6 * nrows)
    axes = fig.subplots(nrows, ncols, squeeze=False).ravel()
    _plot_starts(axes[0], rows, pad)
    for ax, m in zip(axes[1:], models):
        _plot_touchdowns(ax, [r for r in chosen if r.get("model") == m], m, pad, half_span)
    for ax in axes[n_panels:]:
        ax.set_visible(False)
    fig.tight_layout()
    return _save(fig, path)


# -- per-trial tracks ---------------------------------------------------------------


def _plot_trial(trial: str, rows: Sequence[dict], models: Sequence[str], tracks: dict[str, list],
                helipad: Sequence[float] | None) -> Figure:
    fig = _new_figure(11.0, 4.6)
    top, alt = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1, 1.3]})
    for m, track in tracks.items():
        colour = model_colour(models, m)
        row = next(r for r in rows if r.get("model") == m)
        x, y = _column(track, X), _column(track, Y)
        label = f"{model_title(m)}: {row.get('outcome', '?')}, {stat_error(row):.2f} m"
        top.plot(x, y, color=colour, lw=1.5, label=label)
        top.plot(x[:1], y[:1], "o", color=colour, ms=5)
        top.plot(x[-1:], y[-1:], "s" if is_success(row) else "X", color=colour, ms=7)
        agl = _column(track, AGL)
        alt.plot(_column(track, T), agl if np.isfinite(agl).any() else _column(track, Z), color=colour, lw=1.5,
                 label=model_title(m))
    if helipad is not None:
        mark_pad(top, helipad, size=12)
    top.set_title(f"Trial {trial}: ground track (o start, square landed, X failed)", fontsize=9)
    top.set_xlabel("x (m, east)")
    top.set_ylabel("y (m, north)")
    top.set_aspect("equal", adjustable="datalim")
    top.grid(alpha=0.3)
    top.legend(fontsize=7)
    z0 = rows[0].get("z0")
    alt.set_title(f"Altitude above ground (start z0 = {z0} m)", fontsize=9)
    alt.set_xlabel("sim time (s)")
    alt.set_ylabel("altitude AGL (m)")
    alt.grid(alpha=0.3)
    alt.legend(fontsize=7)
    fig.tight_layout()
    return fig


def fig_tracks(rows: Sequence[dict], models: Sequence[str], out_dir: str | Path,
               path_for_track: PathForTrack = None, *, helipad: Sequence[float] | None = None) -> list[Path]:
    """One PNG per trial, ``<out_dir>/tracks/<trial>.png``: ground tracks and altitude of each model.

    A model whose track is missing is left out of that trial's figure; a trial
    with no track at all gets no figure (both logged). The pad is ``helipad``,
    else the rows', else not drawn. Returns the paths written.
    """
    rows = [r for r in rows if r.get("model") in models]
    try:
        pad = helipad_of(rows, helipad)
    except ValueError:
        log.warning("no helipad known, tracks drawn without it")
        pad = None
    paths = []
    for trial in trial_ids(rows):
        trial_rows = [r for r in rows if str(r.get("trial")) == trial]
        tracks = {}
        for m in models:
            row = next((r for r in trial_rows if r.get("model") == m), None)
            track = load_track(row, path_for_track) if row is not None else []
            if track:
                tracks[m] = track
        if not tracks:
            log.warning("trial %s: no track of any model, no figure", trial)
            continue
        fig = _plot_trial(trial, trial_rows, models, tracks, pad)
        paths.append(_save(fig, Path(out_dir) / "tracks" / f"{trial}.png"))
    return paths


# -- expert hand-over ----------------------------------------------------------------


def choices_by_altitude(rows: Sequence[dict], model: str, path_for_track: PathForTrack = None
                        ) -> tuple[np.ndarray, np.ndarray, list[float]]:
    """Every frame's (AGL m, chosen expert) of ``model`` over all trials, and each trial's hand-over AGL.

    The hand-over altitude of a trial is the AGL of its first frame that
    chose "near" after at least one frame that chose "far"; trials without
    such a switch have none.
    """
    agl, expert, handovers = [], [], []
    for r in rows:
        if r.get("model") != model:
            continue
        seen_far = False
        for fr in load_track(r, path_for_track):
            a, e = _num(fr[AGL]), (fr[EXPERT] if len(fr) > EXPERT else "") or "none"
            if math.isnan(a) or e not in EXPERTS:
                continue
            agl.append(a)
            expert.append(e)
            if e == "far":
                seen_far = True
            elif e == "near" and seen_far:
                handovers.append(a)
                seen_far = False  # one hand-over per switch; a later far->near switch counts again
    return np.array(agl), np.array(expert), handovers


def _altitude_bins(agl: np.ndarray, bin_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Bin edges from 0 to above the highest frame, m, and each frame's bin index."""
    top = max(bin_m, math.ceil(float(agl.max()) / bin_m) * bin_m) if agl.size else bin_m
    edges = np.arange(0.0, top + bin_m, bin_m)
    return edges, np.clip(np.digitize(agl, edges) - 1, 0, len(edges) - 2)


def expert_fraction_by_bin(agl: np.ndarray, expert: np.ndarray, choice: str, bin_m: float = ALT_BIN_M
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bin edges (m), fraction of frames that chose ``choice`` per bin (NaN: no frames), frames per bin."""
    edges, idx = _altitude_bins(agl, bin_m)
    counts = np.bincount(idx, minlength=len(edges) - 1)
    hits = np.bincount(idx, weights=(expert == choice).astype(float), minlength=len(edges) - 1)
    frac = np.where(counts > 0, hits / np.maximum(counts, 1), np.nan)
    return edges, frac, counts


def fig_handover(rows: Sequence[dict], model: str = "dual", path: str | Path | None = None,
                 path_for_track: PathForTrack = None) -> Path:
    """Which expert the gate chose against altitude, over all trials of ``model``; returns ``path``.

    Left: every frame as a point at its AGL in the column of the chosen
    expert (jittered). Right: the fraction of frames that chose "near" per
    ALT_BIN_M altitude bin (stacked with "far" and "none"). Dashed line: median hand-over altitude
    (:func:`choices_by_altitude`).
    """
    if path is None:
        raise ValueError("fig_handover needs a path")
    agl, expert, handovers = choices_by_altitude(rows, model, path_for_track)
    fig = _new_figure(10.0, 5.0)
    strip, hist = fig.subplots(1, 2, sharey=True, gridspec_kw={"width_ratios": [1, 1.2]})
    rng = np.random.default_rng(0)  # fixed jitter: the same data give the same picture
    for i, e in enumerate(EXPERTS):
        a = agl[expert == e]
        strip.scatter(i + rng.uniform(-0.25, 0.25, a.size), a, s=4, alpha=0.4, color=EXPERT_COLOURS[e],
                      label=f"{e}: {a.size} frames")
    strip.set_xticks(range(len(EXPERTS)), EXPERTS)
    strip.set_xlabel("expert chosen by the gate")
    strip.set_ylabel("altitude AGL (m)")
    strip.set_title(f"{model_title(model)}: gate choice per frame", fontsize=10)
    strip.legend(fontsize=7, loc="upper right")
    if agl.size:
        # Stacked near | far | none shares per bin: each bin with frames fills to 1, an empty bin stays blank.
        left = None
        for e in ("near", "far", "none"):
            edges, frac, _ = expert_fraction_by_bin(agl, expert, e)
            frac = np.nan_to_num(frac)
            centres = (edges[:-1] + edges[1:]) / 2
            hist.barh(centres, frac, left=left, height=ALT_BIN_M * 0.9, color=EXPERT_COLOURS[e], label=e)
            left = frac if left is None else left + frac
        hist.set_xlim(0, 1)
        hist.legend(fontsize=7, loc="upper right")
    else:
        hist.text(0.5, 0.5, "no frames", ha="center", va="center", transform=hist.transAxes)
    if handovers:
        med = float(np.median(handovers))
        for ax in (strip, hist):
            ax.axhline(med, color="k", ls="--", lw=1)
        hist.text(0.98, med, f" median hand-over {med:.1f} m (n={len(handovers)})", ha="right", va="bottom",
                  fontsize=8, transform=hist.get_yaxis_transform())
    hist.set_xlabel("fraction of frames in the altitude bin")
    hist.set_title(f'share of each choice per {ALT_BIN_M:g} m altitude bin ("near" first)', fontsize=10)
    for ax in (strip, hist):
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)
