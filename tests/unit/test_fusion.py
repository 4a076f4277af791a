"""Fusion core: the paper's gate, the N-frame window, pairing with a deadline,
stale/duplicate input, resets, single-expert modes, the tracked gate, the
Kalman smoother, and the command line. Pure core: no Zenoh."""
from __future__ import annotations

import numpy as np
import pytest

from common.messages import Detections, Event
from services.fusion.__main__ import config_from, parse_args
from services.fusion.core import Fusion, FusionConfig

CX = CY = 224.0


def det(expert: str, seq: int, *boxes, trial: str = "", t: float | None = None) -> Detections:
    """Detections of one expert; each box ``(u, v, w, h[, conf])``."""
    rows = [list(b) + ([0.9] if len(b) == 4 else []) for b in boxes]
    return Detections(seq=seq, t=seq * 0.1 if t is None else t, trial=trial, expert=expert, boxes=rows)


def frame(f: Fusion, seq: int, far=(), near=(), now: float = 0.0, trial: str = ""):
    """Feed both experts' detections of one frame; return the single Target it decides."""
    out = f.on_detections(det("far", seq, *far, trial=trial), now)
    out += f.on_detections(det("near", seq, *near, trial=trial), now)
    assert len(out) == 1 and out[0].seq == seq
    return out[0]


# -- the paper's gate --------------------------------------------------------------


def test_gate_picks_argmin_l1_distance():
    f = Fusion(FusionConfig(smoothing="none"))
    # far: D = |300-224| + |224-224| = 76; near: D = 6 + 6 = 12
    t = frame(f, 0, far=[(300, 224, 20, 20)], near=[(230, 230, 80, 80)])
    assert t.valid and t.expert == "near"
    assert t.raw_box == [230, 230, 80, 80] and t.box == [230, 230, 80, 80]
    assert t.distances_px == {"far": 76.0, "near": 12.0}
    # the L1 norm, not L2: far (250, 250): D = 52, near (224, 270): D = 46 (L2 would pick far)
    t = frame(f, 1, far=[(250, 250, 20, 20)], near=[(224, 270, 80, 80)])
    assert t.expert == "near" and t.distances_px == {"far": 52.0, "near": 46.0}


def test_each_expert_candidate_is_its_highest_confidence_box():
    f = Fusion(FusionConfig(smoothing="none"))
    # near's best box (conf 0.8) is far off; its centred low-confidence box is not a candidate
    t = frame(f, 0, far=[(260, 224, 20, 20, 0.5)], near=[(224, 224, 60, 60, 0.3), (400, 400, 60, 60, 0.8)])
    assert t.expert == "far" and t.distances_px == {"far": 36.0, "near": 352.0}
    assert t.conf == 0.5


def test_no_candidate_falls_back_to_the_other_expert_or_invalid():
    f = Fusion(FusionConfig(smoothing="none"))
    t = frame(f, 0, far=[], near=[(300, 300, 50, 50)])
    assert t.valid and t.expert == "near" and t.distances_px == {"near": 152.0}
    t = frame(f, 1, far=[(100, 100, 10, 10)], near=[])
    assert t.valid and t.expert == "far"
    t = frame(f, 2)
    assert not t.valid and t.expert == "none" and t.box == [] and t.raw_box == [] and t.distances_px == {}
    assert t.width == 448 and t.height == 448 and t.mode == "dual"


def test_confidence_gate_picks_highest_confidence():
    f = Fusion(FusionConfig(gate="confidence", smoothing="none"))
    t = frame(f, 0, far=[(224, 224, 20, 20, 0.6)], near=[(400, 50, 80, 80, 0.7)])
    assert t.expert == "near" and t.conf == 0.7


# -- smoothing ------------------------------------------------------------------------


def test_moving_average_over_the_last_five_chosen_boxes():
    f = Fusion(FusionConfig())
    us = [200.0, 210.0, 220.0, 230.0, 240.0, 250.0, 300.0]
    for seq, u in enumerate(us):
        t = frame(f, seq, far=[(u, 224, 20 + seq, 30)])
        window = us[max(0, seq - 4): seq + 1]
        sizes = [20 + s for s in range(max(0, seq - 4), seq + 1)]
        assert t.raw_box == [u, 224, 20 + seq, 30]
        assert t.box == pytest.approx([np.mean(window), 224, np.mean(sizes), 30], abs=1e-12)
    assert t.box[0] == pytest.approx((220 + 230 + 240 + 250 + 300) / 5)


def test_window_length_is_configurable_and_invalid_frames_do_not_enter_it():
    f = Fusion(FusionConfig(window=2))
    frame(f, 0, far=[(100, 224, 20, 20)])
    assert not frame(f, 1).valid  # a miss: the window keeps its boxes
    assert frame(f, 2, far=[(200, 224, 20, 20)]).box[0] == 150.0
    assert frame(f, 3, far=[(300, 224, 20, 20)]).box[0] == 250.0


def test_long_run_of_misses_clears_the_window():
    f = Fusion(FusionConfig(reset_after_misses=3))
    frame(f, 0, far=[(100, 224, 20, 20)])
    for seq in (1, 2, 3):
        frame(f, seq)
    assert frame(f, 4, far=[(300, 224, 20, 20)]).box[0] == 300.0


def test_kalman_smoothing_reduces_jitter_variance():
    rng = np.random.default_rng(0)
    f = Fusion(FusionConfig(smoothing="kalman"))
    raw, smooth = [], []
    for seq in range(300):
        u = 224.0 + 0.5 * seq + rng.normal(0.0, 4.0)  # slow drift (5 px/s) + 4 px jitter
        t = frame(f, seq, far=[(u, 224.0, 30.0, 30.0)])
        raw.append(t.raw_box[0] - (224.0 + 0.5 * seq))
        smooth.append(t.box[0] - (224.0 + 0.5 * seq))
    raw, smooth = np.array(raw[50:]), np.array(smooth[50:])
    assert smooth.var() < 0.4 * raw.var()
    assert abs(smooth.mean()) < 1.0  # follows the drift without lag bias


# -- pairing, deadline, stale, duplicates -------------------------------------------------


def test_waits_for_both_experts_then_decides():
    f = Fusion(FusionConfig())
    assert f.on_detections(det("far", 0, (224, 224, 20, 20)), 0.0) == []
    assert f.poll(0.1) == []
    out = f.on_detections(det("near", 0), 0.12)
    assert [t.seq for t in out] == [0] and out[0].expert == "far"


def test_late_expert_deadline_then_its_detections_are_ignored():
    f = Fusion(FusionConfig(deadline_s=0.25))
    assert f.on_detections(det("far", 0, (230, 224, 20, 20)), 10.0) == []
    assert f.poll(10.2) == []
    out = f.poll(10.26)
    assert len(out) == 1 and out[0].seq == 0 and out[0].valid and out[0].expert == "far"
    assert f.counts["deadline"] == 1
    # near's answer for seq 0 arrives after the decision: ignored, counted, nothing published
    assert f.on_detections(det("near", 0, (224, 224, 80, 80)), 10.3) == []
    assert f.counts["stale"] == 1
    assert f.poll(11.0) == []


def test_deadline_with_no_box_gives_an_invalid_target_marked_unseen():
    f = Fusion(FusionConfig(deadline_s=0.25))
    f.on_detections(det("near", 0), 0.0)
    (t,) = f.poll(0.3)
    assert t.seq == 0 and not t.valid and t.unseen  # the far expert never looked at the frame
    assert f.counts["unseen"] == 1 and "unseen=1" in f.summary()


def test_a_frame_every_expert_looked_at_without_a_box_is_a_miss_not_unseen():
    f = Fusion(FusionConfig(deadline_s=0.25))
    t = frame(f, 0)
    assert not t.valid and not t.unseen and f.counts["unseen"] == 0


def test_a_box_chosen_without_the_slower_expert_is_valid_not_unseen():
    f = Fusion(FusionConfig(deadline_s=0.25))
    f.on_detections(det("near", 0, (224, 224, 30, 30)), 0.0)
    (t,) = f.poll(0.3)
    assert t.valid and not t.unseen


def test_unseen_frames_do_not_count_towards_clearing_the_smoother():
    f = Fusion(FusionConfig(deadline_s=0.25, reset_after_misses=2))
    frame(f, 0, far=[(100, 224, 20, 20)])
    for seq in (1, 2, 3):  # the far expert busy: never answers
        f.on_detections(det("near", seq), seq * 1.0)
        f.poll(seq * 1.0 + 0.3)
    t = frame(f, 4, far=[(200, 224, 20, 20)])
    assert t.box[0] == 150.0  # the window still holds seq 0's box


def test_stale_and_duplicate_detections_are_ignored_and_counted():
    f = Fusion(FusionConfig())
    for seq in range(3):
        frame(f, seq, far=[(224, 224, 20, 20)])
    assert f.on_detections(det("far", 1, (0, 0, 5, 5)), 1.0) == []       # older than the last decided
    assert f.on_detections(det("near", 2), 1.0) == []                    # already decided
    assert f.counts["stale"] == 2
    assert f.on_detections(det("far", 3, (224, 224, 20, 20)), 1.0) == []
    assert f.on_detections(det("far", 3, (0, 0, 5, 5)), 1.0) == []       # same expert, same seq
    assert f.counts["duplicate"] == 1
    (t,) = f.on_detections(det("near", 3), 1.0)
    assert t.raw_box == [224, 224, 20, 20]
    assert f.counts["frames"] == 4


def test_a_newer_complete_frame_decides_older_pending_ones_in_order():
    f = Fusion(FusionConfig())
    f.on_detections(det("far", 0, (224, 224, 20, 20)), 0.0)
    f.on_detections(det("far", 1, (225, 224, 20, 20)), 0.05)
    out = f.on_detections(det("near", 1), 0.06)
    assert [t.seq for t in out] == [0, 1]
    assert f.counts["overtaken"] == 1
    assert f.on_detections(det("near", 0), 0.07) == []  # seq 0 is decided


def test_an_expert_that_is_not_alive_is_not_waited_for():
    f = Fusion(FusionConfig())
    f.set_expected({"far"})
    out = f.on_detections(det("far", 0, (224, 224, 20, 20)), 0.0)
    assert [t.seq for t in out] == [0]
    # both alive again; a pending frame completes once the dead one is dropped
    f.set_expected({"far", "near"})
    assert f.on_detections(det("far", 1, (224, 224, 20, 20)), 0.0) == []
    f.set_expected({"far"})
    assert [t.seq for t in f.poll(0.01)] == [1]


def test_one_target_per_seen_seq_even_with_gaps():
    f = Fusion(FusionConfig(deadline_s=0.25))
    seen = []
    for seq in (0, 1, 3, 4):  # seq 2 never came
        seen += f.on_detections(det("far", seq, (224, 224, 20, 20)), seq * 0.1)
        seen += f.on_detections(det("near", seq), seq * 0.1)
    assert [t.seq for t in seen] == [0, 1, 3, 4]


# -- resets -------------------------------------------------------------------------------


def test_reset_clears_window_and_seq():
    f = Fusion(FusionConfig())
    for seq in range(3):
        frame(f, seq, far=[(100, 224, 20, 20)], trial="A")
    f.on_event(Event(kind="reset", trial="B"))
    t = frame(f, 0, far=[(300, 224, 20, 20)], trial="B")  # seq 0 accepted again
    assert t.trial == "B" and t.box[0] == 300.0


def test_new_trial_id_in_detections_resets_and_its_reset_event_does_not_clear_again():
    f = Fusion(FusionConfig())
    for seq in range(3):
        frame(f, seq, far=[(100, 224, 20, 20)], trial="A")
    resets = f.counts["resets"]
    t = frame(f, 0, far=[(300, 224, 20, 20)], trial="B")
    assert t.box[0] == 300.0 and t.trial == "B" and f.counts["resets"] == resets + 1
    f.on_event(Event(kind="reset", trial="B"))   # arrived after B's first detections
    assert f.counts["resets"] == resets + 1
    assert frame(f, 1, far=[(200, 224, 20, 20)], trial="B").box[0] == 250.0
    f.on_event(Event(kind="touchdown", trial="B"))  # other kinds change nothing
    assert frame(f, 2, far=[(250, 224, 20, 20)], trial="B").box[0] == 250.0


def test_reset_drops_pending_frames_of_the_old_trial():
    f = Fusion(FusionConfig())
    f.on_detections(det("far", 7, (224, 224, 20, 20), trial="A"), 0.0)
    f.reset("B")
    assert f.poll(10.0) == []


# -- single-expert modes --------------------------------------------------------------------


@pytest.mark.parametrize("mode,other", [("near", "far"), ("far", "near")])
def test_single_expert_mode_ignores_the_other_expert(mode, other):
    f = Fusion(FusionConfig(mode=mode, smoothing="none"))
    boxes = {mode: [(400, 400, 50, 50)], other: [(224, 224, 50, 50)]}
    out = f.on_detections(det(other, 0, *boxes[other]), 0.0)
    assert out == []  # still waiting for its own expert
    (t,) = f.on_detections(det(mode, 0, *boxes[mode]), 0.0)
    assert t.expert == mode and t.raw_box == [400, 400, 50, 50] and t.mode == mode
    assert set(t.distances_px) == {mode}
    # its own expert without a box: invalid even though the other one has a centred box
    f.on_detections(det(other, 1, (224, 224, 50, 50)), 0.0)
    (t,) = f.on_detections(det(mode, 1), 0.0)
    assert not t.valid


def test_single_expert_mode_does_not_wait_for_the_other():
    f = Fusion(FusionConfig(mode="far"))
    (t,) = f.on_detections(det("far", 0, (224, 224, 20, 20)), 0.0)
    assert t.valid


def test_unknown_expert_is_ignored():
    f = Fusion(FusionConfig())
    assert f.on_detections(Detections(seq=0, expert="middle", boxes=[[224, 224, 9, 9, 0.9]]), 0.0) == []
    assert f.counts["unknown_expert"] == 1 and f.poll(5.0) == []


# -- tracked gate -----------------------------------------------------------------------------


def _pad_path(seq: int) -> tuple[float, float, float, float]:
    """A pad drifting smoothly toward the centre and growing (descent)."""
    return 320.0 - 1.5 * seq, 180.0 + 0.5 * seq, 40.0 + 0.5 * seq, 40.0 + 0.5 * seq


def test_tracked_gate_follows_smooth_motion_and_rejects_a_decoy():
    rng = np.random.default_rng(3)
    tracked = Fusion(FusionConfig(gate="tracked", smoothing="none"))
    paper = Fusion(FusionConfig(gate="paper", smoothing="none"))
    decoy = (190.0, 235.0, 45.0, 45.0, 0.95)  # another rooftop, nearer the centre, more confident
    for seq in range(40):
        u, v, w, h = _pad_path(seq)
        pad = (u + rng.normal(0, 1.0), v + rng.normal(0, 1.0), w, h, 0.8)
        far, near = [pad], []
        if seq >= 15:
            near = [decoy]          # the near expert sees only the decoy
        if 25 <= seq < 28:
            far = []                # and for three frames the far expert misses the pad
        t_tr = frame(tracked, seq, far=far, near=near)
        t_pa = frame(paper, seq, far=far, near=near)
        if 25 <= seq < 28:
            assert not t_tr.valid, seq           # coasting, never the decoy
        else:
            assert t_tr.valid and t_tr.raw_box == list(pad[:4]), seq
        if seq >= 15:
            assert t_pa.raw_box == list(decoy[:4])  # the paper's gate is pulled away
    assert tracked._tracked.rejected >= 20


def test_tracked_gate_restarts_after_coasting_timeout():
    f = Fusion(FusionConfig(gate="tracked", smoothing="none"))
    for seq in range(10):
        frame(f, seq, far=[(300, 224, 40, 40)])
    for seq in range(10, 22):  # 1.2 s without the pad: longer than the 1 s timeout
        t = frame(f, seq, near=[(100, 100, 40, 40)])
    assert t.valid and t.raw_box == [100, 100, 40, 40]
    assert f._tracked.drops == 1


# -- command line ------------------------------------------------------------------------------


@pytest.mark.parametrize("argv", [
    ["--window", "0"], ["--window", "-3"], ["--window", "2.5"], ["--window", "x"],
    ["--fusion-mode", "both"], ["--gate", "nearest"], ["--smoothing", "ma3"],
    ["--deadline-s", "0"], ["--deadline-s", "-1"], ["--deadline-s", "nan"], ["--deadline-s", "inf"],
    ["--frame-width", "0"], ["--mode", "dual"],  # --mode is the Zenoh mode (client|peer)
])
def test_bad_cli_values_are_rejected(argv, capsys):
    with pytest.raises(SystemExit) as e:
        parse_args(argv)
    assert e.value.code == 2
    assert argv[0] in capsys.readouterr().err


@pytest.mark.parametrize("var,value", [("FUSION_WINDOW", "0"), ("FUSION_MODE", "both"),
                                       ("FUSION_GATE", "x"), ("FUSION_DEADLINE_S", "soon")])
def test_bad_env_values_are_rejected(monkeypatch, var, value):
    monkeypatch.setenv(var, value)
    with pytest.raises(SystemExit):
        parse_args([])


def test_cli_and_env_build_the_config(monkeypatch):
    monkeypatch.setenv("FUSION_SMOOTHING", "kalman")
    monkeypatch.setenv("FUSION_WINDOW", "7")
    cfg = config_from(parse_args(["--fusion-mode", "near", "--gate", "tracked", "--deadline-s", "0.5"]))
    assert (cfg.mode, cfg.gate, cfg.smoothing, cfg.window, cfg.deadline_s) == ("near", "tracked", "kalman", 7, 0.5)
    assert config_from(parse_args(["--window", "3"])).window == 3  # the option wins over the env


def test_defaults_are_the_papers():
    cfg = FusionConfig()
    assert (cfg.mode, cfg.gate, cfg.smoothing, cfg.window, cfg.width, cfg.height) == ("dual", "paper", "ma5", 5, 448, 448)


def test_late_detections_of_an_ended_trial_do_not_restart_it():
    f = Fusion(FusionConfig())
    frame(f, 0, far=[(100, 224, 20, 20)], trial="A")
    f.on_detections(det("far", 1, (100, 224, 20, 20), trial="A"), 0.0)  # A's last frame, near still busy
    frame(f, 0, far=[(300, 224, 20, 20)], trial="B")                    # B starts: A's frame 1 is dropped
    assert f.on_detections(det("near", 1, trial="A"), 0.1) == []        # A's late answer
    assert f.trial == "B" and f.counts["old_trial"] == 1
    assert frame(f, 1, far=[(300, 224, 20, 20)], trial="B").box[0] == 300.0
    f.on_event(Event(kind="reset", trial="A"))                          # an explicit reset may rerun A
    assert f.trial == "A" and frame(f, 0, far=[(50, 224, 20, 20)], trial="A").box[0] == 50.0


def test_the_target_carries_the_chosen_boxs_uncertainty():
    from common.messages import Detections, Event
    from services.fusion.core import Fusion, FusionConfig

    core = Fusion(FusionConfig(smoothing="none"))
    core.set_expected(["far", "near"])
    core.on_event(Event(kind="reset", trial="t"))
    core.on_detections(Detections(seq=0, trial="t", expert="far", boxes=[[300.0, 300.0, 20, 20, 0.9]],
                                  sigma_px=[3.5]), 0.0)
    (tg,) = core.on_detections(Detections(seq=0, trial="t", expert="near",
                                          boxes=[[60.0, 60.0, 20, 20, 0.4], [230.0, 220.0, 30, 30, 0.8]],
                                          sigma_px=[9.0, 1.25]), 0.0)
    assert (tg.expert, tg.raw_box, tg.sigma_px) == ("near", [230.0, 220.0, 30.0, 30.0], 1.25)
    (old,) = core.on_detections(Detections(seq=1, trial="t", expert="near", boxes=[[224.0, 224.0, 9, 9, 0.9]]), 0.0) \
        or core.poll(10.0)
    assert old.sigma_px == 0.0  # an expert that sends none: unknown
