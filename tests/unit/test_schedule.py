"""Compute-aware expert scheduling (fusion --schedule gated): fusion's rule and the experts' obedience."""
from __future__ import annotations

import pytest

from common.messages import Detections, Event, Frame, Schedule, Target
from services.expert.node import ExpertCore
from services.fusion.core import Fusion, FusionConfig


def target(expert, side, valid=True, seq=7):
    return Target(seq=seq, t=0.7, trial="t", expert=expert, box=[200.0, 200.0, side, side], valid=valid)


@pytest.mark.parametrize("expert, side, run", [
    ("far", 20.0, ["far"]),           # a small pad, far in use: high up, the near expert is not needed
    ("far", 50.0, ["far", "near"]),   # between the regimes: both
    ("near", 120.0, ["near"]),        # a large pad, near in use: low down, the far expert is not needed
    ("near", 50.0, ["far", "near"]),
    ("near", 20.0, ["far", "near"]),  # the near expert on a small box: outside its regime, ask both
    ("far", 120.0, ["far", "near"]),
])
def test_gated_fusion_asks_only_for_the_expert_deep_in_its_regime(expert, side, run):
    core = Fusion(FusionConfig(schedule="gated"))
    s = core.schedule_after(target(expert, side))
    assert s.run == run and s.seq == 8 and s.trial == "t" and s.probe_every == 5


@pytest.mark.parametrize("expert, side, run", [
    ("near", 20.0, ["far"]),          # a small box: far alone, though the gate took the near expert's box
    ("far", 120.0, ["near"]),         # a large box: near alone, whichever expert drew it
    ("far", 50.0, ["far", "near"]),   # the hand-over band: both
    ("near", 30.0, ["far"]),
])
def test_the_size_rule_decides_by_the_box_alone(expert, side, run):
    assert Fusion(FusionConfig(schedule="gated", schedule_rule="size")).schedule_after(target(expert, side)).run == run


@pytest.mark.parametrize("ambiguous_both, far_boxes, run", [
    (True, [[224.0, 224.0, 30.0, 30.0, 0.9], [120.0, 300.0, 28.0, 28.0, 0.8]], ["far", "near"]),  # twin pads
    (True, [[224.0, 224.0, 30.0, 30.0, 0.9]], ["far"]),  # one pad: far alone
    (False, [[224.0, 224.0, 30.0, 30.0, 0.9], [120.0, 300.0, 28.0, 28.0, 0.8]], ["far"]),
])
def test_several_boxes_of_an_expert_put_the_next_frame_on_both(ambiguous_both, far_boxes, run):
    core = Fusion(FusionConfig(schedule="gated", schedule_rule="size", schedule_ambiguous_both=ambiguous_both,
                               smoothing="none"))
    core.set_expected(["far", "near"])
    core.on_event(Event(kind="reset", trial="t"))
    assert core.on_detections(Detections(seq=1, trial="t", expert="near", skipped=True), 0.0) == []
    (t,) = core.on_detections(Detections(seq=1, trial="t", expert="far", boxes=far_boxes), 0.0)
    assert t.valid and t.expert == "far" and core.schedule_after(t).run == run
    assert core.counts["scheduled_ambiguous"] == (len(run) == 2)
    assert core.schedule_after(t).run == ["far"]  # read once: a Target scheduled again has no ambiguity noted


def test_thresholds_that_leave_no_band_are_refused_naming_both():
    with pytest.raises(ValueError, match="--schedule-far-below-px .70. must not exceed --schedule-near-above-px .60."):
        FusionConfig(schedule="gated", schedule_far_below_px=70.0)
    assert Fusion(FusionConfig(schedule="gated", schedule_far_below_px=60.0)).schedule_after(
        target("far", 59.0)).run == ["far"]  # equal thresholds: no band at all, allowed


def test_no_box_asks_for_both_and_the_paper_default_publishes_no_schedule():
    assert Fusion(FusionConfig(schedule="gated")).schedule_after(target("none", 0.0, valid=False)).run == ["far", "near"]
    assert Fusion(FusionConfig()).schedule_after(target("far", 20.0)) is None  # --schedule both: the paper
    assert Fusion(FusionConfig(schedule="gated", mode="near")).schedule_after(target("near", 120.0)) is None


def test_a_skipped_answer_completes_the_frame_without_a_wait():
    core = Fusion(FusionConfig(schedule="gated", smoothing="none", deadline_s=100.0))
    core.set_expected(["far", "near"])
    core.on_event(Event(kind="reset", trial="t"))
    assert core.on_detections(Detections(seq=0, trial="t", expert="far", skipped=True), 0.0) == []
    (t,) = core.on_detections(Detections(seq=0, trial="t", expert="near", boxes=[[300.0, 224.0, 90.0, 90.0, 0.8]]),
                              0.0)
    assert t.valid and t.expert == "near" and t.distances_px == {"near": 76.0}
    assert core.counts["skipped_far"] == 1 and core.counts["deadline"] == 0


def test_a_skipped_answer_does_not_start_the_wait_for_the_expert_that_runs():
    # Real time, far alone scheduled: the near expert's skip comes at once, the far expert's boxes after its
    # inference. The wait runs from the first answer that ran the network, so a skip must not cut it short.
    core = Fusion(FusionConfig(schedule="gated", smoothing="none", deadline_s=0.04))
    core.set_expected(["far", "near"])
    core.on_event(Event(kind="reset", trial="t"))
    assert core.on_detections(Detections(seq=0, trial="t", expert="near", skipped=True), 10.000) == []
    assert core.poll(10.05) == []  # 50 ms after the skip: past one deadline, the far expert still awaited
    (t,) = core.on_detections(Detections(seq=0, trial="t", expert="far", boxes=[[230.0, 224.0, 20.0, 20.0, 0.8]]),
                              10.055)
    assert t.valid and t.expert == "far" and core.counts["deadline"] == 0
    assert core.on_detections(Detections(seq=1, trial="t", expert="near", skipped=True), 10.1) == []
    assert core.poll(10.17) == []
    (t,) = core.poll(10.181)  # skips alone: decided twice the deadline after the first of them
    assert not t.valid and t.seq == 1 and core.counts["deadline"] == 1


class _Detector:
    input_size = 64

    def detect(self, img, with_sigma=False, window=None):
        raise AssertionError("a skipped frame must not be detected")


def frame(seq, trial="t"):
    return Frame(seq=seq, t=seq / 10, trial=trial)


@pytest.mark.parametrize("sched, seq, alive, skips", [
    (Schedule(seq=8, trial="t", run=["far"]), 8, True, True),           # not asked: skip
    (Schedule(seq=8, trial="t", run=["far", "near"]), 8, True, False),  # asked
    (Schedule(seq=8, trial="t", run=["far"]), 9, True, True),           # the one before still holds
    (Schedule(seq=8, trial="t", run=["far"]), 10, True, False),         # older than a frame: run (and 10 probes)
    (Schedule(seq=6, trial="t", run=["far"]), 8, True, False),          # stale
    (Schedule(seq=10, trial="t", run=["far"]), 10, True, False),        # the probe: 10 % 5 == 0
    (Schedule(seq=8, trial="u", run=["far"]), 8, True, False),          # another trial's
    (Schedule(seq=8, trial="t", run=["far"]), 8, False, False),         # fusion gone
    (Schedule(seq=9, trial="t", run=["far"]), 8, True, False),          # from the future: run
    (None, 8, True, False),
])
def test_the_near_expert_skips_only_what_a_fresh_schedule_of_a_live_fusion_lets_it(sched, seq, alive, skips):
    core = ExpertCore("near", _Detector())
    assert core.skips(frame(seq), sched, alive) is skips


def test_the_skipped_answer_is_empty_and_marked():
    core = ExpertCore("near", _Detector())
    det = core.skipped(frame(3), received_ns=5)
    assert det.skipped and det.boxes == [] and det.seq == 3 and det.expert == "near" and det.received_ns == 5
    assert Detections.decode(det.encode(), "k").skipped  # valid on the wire
    assert not core.admit(frame(3))  # answered: a repeat of the frame is a duplicate
    assert core.counts["by_schedule"] == 1
