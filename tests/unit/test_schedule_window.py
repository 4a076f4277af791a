"""The schedule's window (fusion --schedule-window, EXPERT_WINDOW_INPUT): fusion names the chosen box's centre,
an expert with a window input reads only that part of the next frame, at the pad's whole-frame scale, and puts
its boxes back in frame px."""
from __future__ import annotations

import numpy as np
import pytest

from common.messages import Detections, Frame, Schedule, Target
from detector.inference import WindowInputError, check_window_input, shift_boxes, window_at, window_view
from services.expert.node import ExpertCore
from services.fusion.core import Fusion, FusionConfig


@pytest.mark.parametrize("centre, want", [
    ((224.0, 224.0), (112, 112, 224, 224)),  # centred: half the frame each way
    ((10.0, 400.0), (0, 224, 224, 224)),     # near a corner: moved inside the frame, the size kept
    ((447.0, 0.0), (224, 0, 224, 224)),
    ((-500.0, 9e4), (0, 224, 224, 224)),     # far outside (a schedule says anything in range): still inside
])
def test_the_window_keeps_the_pads_scale_and_stays_inside_the_frame(centre, want):
    assert window_at((448, 448), centre, 416, 832) == want  # 416 / 832 of each side: 224 px


def test_a_wide_frame_gets_a_window_of_the_same_share_of_each_side():
    x0, y0, w, h = window_at((480, 640), (320.0, 240.0), 416, 832)
    assert (w, h) == (320, 240) and (x0, y0) == (160, 120)


def test_boxes_found_in_the_window_are_moved_to_frame_px():
    img = np.arange(448 * 448 * 3, dtype=np.uint8).reshape(448, 448, 3)
    win = (100, 50, 224, 224)
    view = window_view(img, win)
    assert view.shape == (224, 224, 3) and view[0, 0].tolist() == img[50, 100].tolist()
    assert window_view(img, None) is img
    boxes = shift_boxes(np.array([[10.0, 20.0, 5.0, 6.0, 0.9]]), win)
    assert boxes[0].tolist() == [110.0, 70.0, 5.0, 6.0, 0.9]


@pytest.mark.parametrize("window_input, backend, why", [
    (400, "openvino", "multiple of 32"),
    (832, "openvino", "below the expert's input 832"),
    (416, "onnxruntime", "openvino or torch"),
])
def test_a_window_input_the_expert_cannot_run_is_refused_naming_why(window_input, backend, why):
    with pytest.raises(WindowInputError, match=why):
        check_window_input(window_input, 832, backend)
    assert check_window_input(0, 832, "onnxruntime") == 0 and check_window_input(416, 832, "torch") == 416


def _target(seq=7, valid=True, raw=(230.5, 210.25, 20.0, 20.0)):
    return Target(seq=seq, t=0.7, trial="t", expert="far", raw_box=list(raw) if valid else [],
                  box=[228.0, 212.0, 20.0, 20.0] if valid else [], valid=valid)


def test_fusion_names_the_raw_boxs_centre_as_the_next_frames_window():
    core = Fusion(FusionConfig(schedule="gated", schedule_window=True))
    s = core.schedule_after(_target())
    assert s.window == [230.5, 210.25] and s.seq == 8  # the raw box, not the smoothed one that lags it
    assert Schedule.decode(s.encode(), "k").window == [230.5, 210.25]
    assert core.counts["scheduled_window"] == 1


@pytest.mark.parametrize("cfg, target, why", [
    ({"schedule_window": True}, _target(valid=False), "no box: the pad may be anywhere"),
    ({"schedule_window": True}, _target(seq=99), "frame 100: the whole frame's cadence"),
    ({"schedule_window": True, "schedule_window_full_every": 3}, _target(seq=8), "frame 9 of every 3rd"),
    ({}, _target(), "no --schedule-window"),
])
def test_no_window_without_a_box_on_the_full_frame_cadence_or_unasked(cfg, target, why):
    assert Fusion(FusionConfig(schedule="gated", **cfg)).schedule_after(target).window == [], why


def test_an_unseen_frame_keeps_the_last_window_and_a_frame_seen_without_a_box_drops_it():
    core = Fusion(FusionConfig(schedule="gated", schedule_window=True))
    assert core.schedule_after(_target(seq=7)).window == [230.5, 210.25]
    unseen = Target(seq=8, trial="t", valid=False, unseen=True)  # real time: an expert still busy, no news
    assert core.schedule_after(unseen).window == [230.5, 210.25]
    assert core.schedule_after(_target(seq=9, valid=False)).window == []  # looked, no box: the whole frame
    assert core.schedule_after(Target(seq=10, trial="t", valid=False, unseen=True)).window == []
    core.schedule_after(_target(seq=11))
    core.reset("u")
    assert core.schedule_after(Target(seq=1, trial="u", valid=False, unseen=True)).window == []  # a new trial


def test_a_pad_lost_after_a_large_box_keeps_its_window():
    """The last metres: the pad fills the frame and no expert boxes it; the far expert cannot see a pad that
    large anyway, so it keeps its cheap window rather than reading the whole frame."""
    core = Fusion(FusionConfig(schedule="gated", schedule_window=True))
    assert core.schedule_after(_target(seq=7, raw=(220.0, 230.0, 150.0, 140.0))).window == [220.0, 230.0]
    for seq in (8, 9, 10):
        assert core.schedule_after(_target(seq=seq, valid=False)).window == [220.0, 230.0]
    core.schedule_after(_target(seq=11, raw=(220.0, 230.0, 60.0, 60.0)))  # at the threshold: not large
    assert core.schedule_after(_target(seq=12, valid=False)).window == []


class _Detector:
    """Records the window each detection was asked for; one box at the window's centre, in frame px."""

    input_size, window_input = 832, 416

    def __init__(self):
        self.windows = []

    def detect(self, img, with_sigma=False, window=None):
        self.windows.append(window)
        x0, y0, w, h = window or (0, 0, img.shape[1], img.shape[0])
        return np.array([[x0 + w / 2, y0 + h / 2, 20.0, 20.0, 0.9, 1.0]], np.float32)


def _frame(seq):
    return Frame.from_image(np.zeros((448, 448, 3), np.uint8), seq=seq, t=seq / 10, trial="t")


@pytest.mark.parametrize("sched, alive, centre", [
    (Schedule(seq=8, trial="t", run=["far"], window=[300.0, 200.0]), True, [300.0, 200.0]),
    (Schedule(seq=7, trial="t", run=["far"], window=[300.0, 200.0]), True, [300.0, 200.0]),  # the one before
    (Schedule(seq=6, trial="t", run=["far"], window=[300.0, 200.0]), True, None),  # stale: the whole frame
    (Schedule(seq=8, trial="t", run=["far"], window=[300.0, 200.0]), False, None),  # fusion gone
    (Schedule(seq=8, trial="u", run=["far"], window=[300.0, 200.0]), True, None),  # another trial's
    (Schedule(seq=8, trial="t", run=["far"]), True, None),  # no window named
])
def test_an_expert_reads_a_window_only_from_a_standing_schedule(sched, alive, centre):
    core = ExpertCore("far", _Detector())
    assert core.window_centre(_frame(8), sched, alive) == centre


def test_the_window_is_read_and_reported_and_an_expert_without_a_window_input_reads_it_all():
    det = _Detector()
    core = ExpertCore("far", det)
    d = core.update(_frame(8), window_centre=[300.0, 200.0])
    assert det.windows == [(188, 88, 224, 224)] and d.window == [188.0, 88.0, 224.0, 224.0]
    assert d.boxes[0][:2] == [300.0, 200.0] and core.windowed == 1
    assert Detections.decode(d.encode(), "k").window == d.window
    whole = core.update(_frame(9))
    assert det.windows[-1] is None and whole.window == [] and core.windowed == 1

    det.window_input = 0  # an expert without a window network ignores a schedule's window
    core = ExpertCore("far", det)
    assert core.window_centre(_frame(8), Schedule(seq=8, trial="t", window=[300.0, 200.0]), True) is None
    assert core.update(_frame(8), window_centre=[300.0, 200.0]).window == []
