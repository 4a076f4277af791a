"""Duplicate, stale and out-of-order inputs are ignored, counted and logged once.

Pure cores, no Zenoh: the controller answers a Target only if its seq is
newer than the last one it answered in that trial (a second command for an
old frame would be a duplicate command to a lock-step sim); an expert skips
a frame whose (trial, seq) is not newer than the last it processed. A new
trial id starts its seqs again. Fusion's own stale/duplicate handling is
covered in test_fusion.py.
"""
from __future__ import annotations

import logging

import numpy as np
import pytest

from common.messages import Event, Frame, Target
from services.controller.core import Controller
from services.expert.node import ExpertCore


def target(seq: int, trial: str = "A", box=(224.0, 224.0, 40.0, 40.0), **kw) -> Target:
    return Target(seq=seq, t=seq * 0.1, trial=trial, expert="far", raw_box=list(box), box=list(box), conf=0.9,
                  valid=True, **kw)


def answer(c: Controller, tg: Target):
    """What the controller shell does with one Target: None if not admitted."""
    if not c.admit(tg):
        return None
    cmd, _ = c.update(tg, None, tg.t)
    return cmd


def warnings_with(caplog, phrase: str) -> list[logging.LogRecord]:
    return [r for r in caplog.records if r.levelno >= logging.WARNING and phrase in r.getMessage()]


# -- controller -------------------------------------------------------------------


def test_controller_answers_each_seq_once():
    c = Controller()
    assert answer(c, target(0)).seq == 0
    assert answer(c, target(1)).seq == 1
    assert answer(c, target(1)) is None  # duplicate
    assert answer(c, target(0)) is None  # out of order
    assert answer(c, target(5)).seq == 5  # a gap is fine: frames may be skipped
    assert answer(c, target(3)) is None
    assert dict(c.counts) == {"duplicate": 1, "out_of_order": 2}


def test_controller_first_target_of_a_trial_is_admitted_at_any_seq():
    c = Controller()
    assert answer(c, target(7)).seq == 7
    assert answer(c, target(7)) is None


def test_controller_a_new_trial_starts_its_seqs_again():
    c = Controller()
    for s in range(4):
        answer(c, target(s, "A"))
    cmd = answer(c, target(0, "B"))  # a new trial id: seq 0 is new
    assert cmd is not None and (cmd.trial, cmd.seq) == ("B", 0)
    assert answer(c, target(0, "B")) is None
    assert answer(c, target(3, "A")) is None  # A has ended: its late Targets are not answered either
    assert c.counts["duplicate"] == 1 and c.counts["ended_trial"] == 1 and c.trial == "B"


def test_controller_a_reset_event_starts_the_seqs_again_even_for_the_same_trial_id():
    c = Controller()
    c.on_event(Event(kind="reset", trial="A"))
    for s in range(3):
        answer(c, target(s, "A"))
    c.on_event(Event(kind="reset", trial="B"))
    c.on_event(Event(kind="reset", trial="A"))  # A flown again (an explicit reset may reuse an id)
    assert answer(c, target(0, "A")).seq == 0


def test_controller_reset_event_after_its_targets_does_not_forget_the_last_seq():
    c = Controller()
    answer(c, target(0, "A"))
    answer(c, target(1, "A"))
    c.on_event(Event(kind="reset", trial="A"))  # the sim's reset Event, later than the trial's first Targets
    assert answer(c, target(1, "A")) is None


def test_controller_logs_one_warning_per_kind_for_many_duplicates(caplog):
    c = Controller()
    answer(c, target(10))
    with caplog.at_level(logging.DEBUG, logger="controller"):
        for _ in range(500):
            assert answer(c, target(10)) is None
        for s in range(10):
            assert answer(c, target(s)) is None
    assert c.counts["duplicate"] == 500 and c.counts["out_of_order"] == 10
    assert len(warnings_with(caplog, "duplicate so far")) == 1
    assert len(warnings_with(caplog, "out_of_order so far")) == 1
    debug = [r for r in caplog.records if r.levelno == logging.DEBUG and "so far" in r.getMessage()]
    assert len(debug) == 499 + 9
    assert "(duplicate so far: 500)" in debug[498].getMessage()


# -- expert ---------------------------------------------------------------------------


class CountingDetector:
    input_size = 64

    def __init__(self):
        self.calls = 0

    def detect(self, img, with_sigma=False, window=None):
        self.calls += 1
        return np.zeros((0, 5))


def frame(seq: int, trial: str = "A") -> Frame:
    return Frame.from_image(np.zeros((8, 8, 3), np.uint8), seq=seq, t=seq * 0.1, trial=trial)


def process(core: ExpertCore, f: Frame):
    return core.update(f) if core.admit(f) else None


def test_expert_skips_duplicate_and_older_frames():
    core = ExpertCore("near", CountingDetector())
    assert process(core, frame(0)).seq == 0
    assert process(core, frame(2)).seq == 2
    assert process(core, frame(2)) is None
    assert process(core, frame(1)) is None
    assert process(core, frame(3)).seq == 3
    assert dict(core.counts) == {"duplicate": 1, "out_of_order": 1}
    assert core.detector.calls == 3


def test_expert_a_new_trial_starts_its_seqs_again():
    core = ExpertCore("far", CountingDetector())
    for s in range(5):
        process(core, frame(s, "A"))
    det = process(core, frame(0, "B"))
    assert det is not None and (det.trial, det.seq) == ("B", 0)
    assert process(core, frame(0, "B")) is None
    assert core.counts["duplicate"] == 1


def test_expert_a_frame_that_failed_to_decode_does_not_count_as_processed():
    core = ExpertCore("near", CountingDetector())
    bad = Frame(seq=4, trial="A", width=8, height=8, encoding="jpeg", data=b"\xff\xd8 not a jpeg")
    assert core.admit(bad)
    with pytest.raises(Exception):
        core.update(bad)
    assert process(core, frame(4)).seq == 4  # the good copy of seq 4 is still new


def test_expert_logs_one_warning_for_many_duplicates(caplog):
    core = ExpertCore("near", CountingDetector())
    process(core, frame(3))
    with caplog.at_level(logging.DEBUG, logger="expert"):
        for _ in range(300):
            assert process(core, frame(3)) is None
    assert core.counts["duplicate"] == 300 and core.detector.calls == 1
    assert len(warnings_with(caplog, "duplicate so far")) == 1
    assert sum("duplicate so far" in r.getMessage() for r in caplog.records) == 300
