"""Report pipeline on a tiny synthetic run: statistics, every figure, the MP4 and
report.md (its Table 1 parsed back), plus the rebuild command line."""
from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from experiments.analysis import figures, report, stats
from experiments.analysis.report import TABLE1_HEADER, write_report
from experiments.analysis.stats import PAPER, summarize
from experiments.analysis.video import FOOTER_PX, HEADER_PX, PANEL_PX, SMOOTH_BGR, RunPanel, write_video

MODELS = ["dual", "near", "far"]
PAD = (-80.0, 75.0)
Z0 = [70.0, 80.0, 90.0, 110.0]
# Touchdown error per model and trial, m; None: the flight never landed.
ERRORS = {"dual": [1.5, 2.0, 2.5, 3.0], "near": [1.0, 1.2, 4.0, None], "far": [3.0, 5.0, 6.0, 14.0]}
OUTCOMES = {"dual": ["touchdown"] * 4, "near": ["touchdown"] * 3 + ["timeout"], "far": ["touchdown"] * 3 + ["crash"]}
FRAMES = {"dual": 5, "near": 3, "far": 5}  # JPEGs recorded per model for trial t000
MISSING_JPEG = ("far", 2)  # this frame's JPEG is left out on purpose


def make_track(start, end, expert_of) -> list[list]:
    """20 rows [t, x, y, z, agl, phase, expert] on a straight descent from start to end."""
    rows = []
    for k, f in enumerate(np.linspace(0, 1, 20)):
        x, y = start[0] + f * (end[0] - start[0]), start[1] + f * (end[1] - start[1])
        z = start[2] * (1 - f)
        rows.append([k * 0.5, x, y, z, z, "descend" if f < 1 else "landed", expert_of(z)])
    return rows


def make_rows(run: Path) -> list[dict]:
    """Rows of trials.jsonl for 3 models x 4 trials, with their track files under ``run``."""
    rng = np.random.default_rng(0)
    starts = [[float(rng.uniform(-95, -65)), float(rng.uniform(60, 90)), z, 0.0] for z in Z0]
    experts = {"dual": lambda z: "far" if z > 30 else "near", "near": lambda z: "near" if z < 60 else "none",
               "far": lambda z: "far"}
    rows = []
    for i, start in enumerate(starts):
        trial = f"t{i:03d}"
        for m in MODELS:
            err, outcome = ERRORS[m][i], OUTCOMES[m][i]
            angle = 0.7 * i + MODELS.index(m)
            td = None if err is None else [PAD[0] + err * math.cos(angle), PAD[1] + err * math.sin(angle), 0.0]
            track_file = f"tracks/{trial}_{m}.json"
            end = td or start
            (run / track_file).parent.mkdir(parents=True, exist_ok=True)
            (run / track_file).write_text(json.dumps(make_track(start, end, experts[m])))
            rows.append({"trial": trial, "index": i, "model": m, "start": start, "z0": start[2],
                         "helipad": list(PAD), "outcome": outcome, "success": outcome == "touchdown",
                         "touchdown": td, "error_m": err, "touchdown_vz": -0.5,
                         "reason": "" if outcome == "touchdown" else f"{m} lost the pad",
                         "sim_time_s": 10.0, "wall_time_s": 3.0, "frames": 20,
                         "selections": {}, "phases": [[0.0, "descend"]], "events": [], "track_file": track_file})
    return rows


def make_frames(run: Path) -> dict[str, Path]:
    """frames/<model>/t000 with FRAMES[model] JPEGs (one missing) and a meta.jsonl line per frame."""
    runs = {}
    for m, n in FRAMES.items():
        d = run / "frames" / m / "t000"
        d.mkdir(parents=True)
        lines = []
        for k in range(n):
            img = np.full((448, 448, 3), 30 + 40 * k, np.uint8)  # frame k has grey level 30 + 40 k
            cv2.circle(img, (224, 224), 40 + 10 * k, (255, 255, 255), 3)
            if (m, k) != MISSING_JPEG:
                cv2.imwrite(str(d / f"{k:06d}.jpg"), img)
            box = [224.0 + k, 224.0 - k, 80.0 + 20 * k, 80.0 + 20 * k]
            lines.append(json.dumps({"seq": k, "t": 0.1 * k, "agl": 50.0 - 10 * k, "z": 50.0 - 10 * k,
                                     "phase": "descend", "far": [box[:2] + [30.0, 30.0, 0.8]],
                                     "near": [box + [0.9]] if m != "far" else [],
                                     "expert": "near" if m != "far" else "far", "raw_box": box, "box": box}))
        (d / "meta.jsonl").write_text("\n".join(lines) + "\n")
        runs[m] = d
    return runs


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """The synthetic run directory and everything built from it, once for all tests here."""
    out = tmp_path_factory.mktemp("run")
    rows = make_rows(out)
    (out / "trials.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    runs = make_frames(out)
    results = summarize(rows, MODELS, n_boot=500, seed=0)
    results["wall_time_s"] = 123.4
    results["config"] = {"trials": 4, "models": MODELS, "scene_seed": 7}
    fig_dir = out / "figures"
    figs = {"Touchdowns": figures.fig_touchdowns(rows, MODELS, PAD, fig_dir / "touchdowns.png"),
            "Hand-over": figures.fig_handover(rows, model="dual", path=fig_dir / "handover.png", path_for_track=out),
            "Tracks": figures.fig_tracks(rows, MODELS, fig_dir, out),
            "Video": write_video(fig_dir / "t000.mp4", runs, fps=10)}
    md = write_report(out, results, rows, figs)
    return {"out": out, "rows": rows, "runs": runs, "results": results, "figs": figs, "md": md}


def parse_table1(text: str) -> dict[str, list[str]]:
    """{model key: cells} of the Table 1 rows of report.md."""
    lines = text.splitlines()
    start = lines.index(TABLE1_HEADER) + 2  # skip the header and its rule
    table = {}
    for line in lines[start:]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip("|").split("|")]
        table[cells[0].split("`")[1]] = cells
    return table


# -- files ---------------------------------------------------------------------------------


def test_figures_exist_and_are_non_empty_pngs(run):
    pngs = [run["figs"]["Touchdowns"], run["figs"]["Hand-over"], *run["figs"]["Tracks"]]
    assert [p.name for p in run["figs"]["Tracks"]] == ["t000.png", "t001.png", "t002.png", "t003.png"]
    assert all(p.parent == run["out"] / "figures" / "tracks" for p in run["figs"]["Tracks"])
    for p in pngs:
        img = cv2.imread(str(p))
        assert img is not None and img.shape[0] > 100 and img.shape[1] > 100 and img.std() > 0, p


def test_touchdown_panels_share_limits_covering_all_points():
    rows = make_rows_in_memory()
    half = figures.touchdown_half_span(rows, PAD)
    assert half >= 14.0  # the far crash ended 14 m away and must be in view
    assert figures.touchdown_half_span([], PAD) == figures.MIN_HALF_SPAN_M


def make_rows_in_memory() -> list[dict]:
    return [{"model": m, "touchdown": None if e is None else [PAD[0] + e, PAD[1], 0.0]}
            for m in MODELS for e in ERRORS[m]]


def test_handover_altitudes_from_tracks(run):
    agl, expert, handovers = figures.choices_by_altitude(run["rows"], "dual", run["out"])
    assert agl.size == 4 * 20 and set(expert) == {"far", "near"}
    assert len(handovers) == 4 and all(h <= 30 for h in handovers)
    edges, frac, counts = figures.expert_fraction_by_bin(agl, expert, "near")
    assert counts.sum() == agl.size and frac[0] == 1.0 and np.nanmax(frac[-2:]) == 0.0


def test_missing_track_is_skipped(run, tmp_path):
    rows = [dict(r, track_file="tracks/nope.json") for r in run["rows"]]
    assert figures.fig_tracks(rows, MODELS, tmp_path, run["out"]) == []


# -- the video -----------------------------------------------------------------------------


def test_video_opens_with_the_longest_runs_frame_count(run):
    cap = cv2.VideoCapture(str(run["figs"]["Video"]))
    assert cap.isOpened()
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == max(FRAMES.values())
    assert int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)) == 3 * PANEL_PX
    assert int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)) == HEADER_PX + PANEL_PX + FOOTER_PX
    n = 0
    while cap.read()[0]:
        n += 1
    cap.release()
    assert n == max(FRAMES.values())


def camera(panel_img: np.ndarray) -> np.ndarray:
    return panel_img[HEADER_PX:HEADER_PX + PANEL_PX]


def test_shorter_run_holds_its_last_frame(run):
    near = RunPanel("near", run["runs"]["near"])
    assert near.n == 3
    assert np.array_equal(camera(near.render(4)), camera(near.render(2)))


def test_missing_jpeg_shows_previous_frame(run):
    far = RunPanel("far", run["runs"]["far"])
    far.render(1)
    img = camera(far.render(2))
    assert abs(int(img[5, 5, 0]) - (30 + 40 * 1)) <= 3  # grey level of frame 1, not black


def test_frame_of_another_size_is_resized_with_its_boxes(tmp_path):
    d = tmp_path / "frames" / "dual" / "t009"
    d.mkdir(parents=True)
    cv2.imwrite(str(d / "000000.jpg"), np.zeros((224, 224, 3), np.uint8))
    (d / "meta.jsonl").write_text(json.dumps({"seq": 0, "box": [112, 112, 50, 50], "raw_box": []}) + "\n")
    img = camera(RunPanel("dual", d).render(0))
    assert img.shape == (PANEL_PX, PANEL_PX, 3)
    # the 50 px box of the 224 px frame is 100 px on the panel: its left edge is at x = 224 - 50
    assert np.abs(img[224, 174].astype(int) - SMOOTH_BGR).max() < 60


def test_video_of_dual_only_and_of_nothing(run, tmp_path):
    p = write_video(tmp_path / "dual.mp4", {"dual": run["runs"]["dual"]})
    cap = cv2.VideoCapture(str(p))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == FRAMES["dual"]
    assert int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)) == PANEL_PX
    cap.release()
    with pytest.raises(ValueError):
        write_video(tmp_path / "none.mp4", {"dual": tmp_path / "missing"})


# -- report.md -------------------------------------------------------------------------------


def test_report_table_has_our_numbers_and_the_papers(run):
    text = run["md"].read_text()
    table = parse_table1(text)
    assert list(table) == MODELS
    for m in MODELS:
        s = run["results"]["models"][m]
        cells = table[m]
        assert float(cells[1]) == pytest.approx(s["mean_error_m"], abs=0.005)
        assert float(cells[2]) == pytest.approx(s["std_error_m"], abs=0.005)
        assert float(cells[3]) == PAPER[m]["mean"] and float(cells[4]) == PAPER[m]["std"]
        assert cells[10] == "4"
    # near's 110 m timeout counts as the 10 m penalty
    expected_near = np.mean([1.0, 1.2, 4.0, stats.FAILURE_PENALTY_M])
    assert float(table["near"][1]) == pytest.approx(expected_near, abs=0.005)
    assert "0.0019" in text and "0.5566" in text


def test_report_wilcoxon_failures_run_and_links(run):
    text = run["md"].read_text()
    p = run["results"]["wilcoxon"]["dual_vs_far"]
    assert f"| dual vs far | {p:.4f} | 4 | 0.0019 |" in text
    assert "| t003 | near | 110 | timeout |" in text and "near lost the pad" in text
    assert "| t003 | far | 110 | crash |" in text
    assert "123.4 s" in text and '"scene_seed": 7' in text
    assert "![Touchdowns](figures/touchdowns.png)" in text
    assert "(figures/tracks/t000.png)" in text and "[Video](figures/t000.mp4)" in text


def test_report_findings_are_computed_from_the_data(run):
    text = run["md"].read_text()
    assert "**Agrees** with the paper that the dual model completes every trial: it landed 4 of 4." in text
    assert "**Agrees** with the paper that the near expert fails every 110 m start" in text
    # at 70-90 m near averages 2.07 m and dual 2.00 m: here the paper's "near most accurate" does not hold
    assert "**Disagrees** with the paper that the near expert is the most accurate at nominal starts" in text
    assert "Only 4 trials per model" in text


def test_findings_flip_when_the_data_do(run):
    rows = [dict(r, outcome="touchdown", success=True, error_m=1.0) if r["model"] == "near" else r
            for r in run["rows"]]
    res = summarize(rows, MODELS, n_boot=100)
    lines = report.findings(res, rows)
    assert any(f.startswith("**Disagrees** with the paper that the near expert fails every 110 m start")
               for f in lines)


def test_command_line_rebuilds_the_report(run, tmp_path):
    out = tmp_path / "rebuilt"
    out.mkdir()
    (out / "trials.jsonl").write_text((run["out"] / "trials.jsonl").read_text())
    for sub in ("tracks", "frames"):
        (out / sub).symlink_to(run["out"] / sub, target_is_directory=True)
    (out / "results.json").write_text(json.dumps({"wall_time_s": 9.5, "config": {"k": 1}}))
    assert report.main([str(out), "--n-boot", "200"]) == 0
    text = (out / "report.md").read_text()
    assert parse_table1(text).keys() == set(MODELS)
    assert "9.5 s" in text and (out / "figures" / "video_t000.mp4").is_file()
    assert (out / "figures" / "handover.png").is_file() and (out / "figures" / "tracks" / "t003.png").is_file()
