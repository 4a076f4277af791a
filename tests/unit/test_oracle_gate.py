"""The oracle gate: the expert whose box lies nearest the true pad (the upper bound of any gate);
harness only."""
from __future__ import annotations

import pytest

from common.messages import Detections, Event, Truth
from services.fusion.core import Fusion, FusionConfig
from services.fusion.gates import Candidate, oracle_gate, paper_gate

CX = CY = 224.0


def test_the_oracle_picks_the_box_on_the_pad_where_the_paper_picks_the_centre():
    decoy = Candidate("far", 226.0, 222.0, 30.0, 30.0, 0.9)   # a decoy at the image centre
    pad = Candidate("near", 300.0, 180.0, 40.0, 40.0, 0.6)    # the real pad, off centre
    assert paper_gate({"far": decoy, "near": pad}, CX, CY) is decoy
    assert oracle_gate([decoy, pad], [302.0, 178.0, 42.0, 42.0]) is pad
    assert oracle_gate([decoy, pad], []) is None  # the pad out of view: every box is a false one
    assert oracle_gate([], [302.0, 178.0, 42.0, 42.0]) is None
    second = Candidate("far", 301.0, 179.0, 40.0, 40.0, 0.3)  # the far expert's weaker box, on the pad
    assert oracle_gate([decoy, pad, second], [302.0, 178.0, 42.0, 42.0]) is second  # any box, not only the best


def frame(core, seq, truth_box, far, near):
    core.on_truth(Truth(seq=seq, t=seq / 10, trial="t", pad_box=truth_box))
    out = core.on_detections(Detections(seq=seq, t=seq / 10, trial="t", expert="far", boxes=[far]), 0.0)
    return out + core.on_detections(Detections(seq=seq, t=seq / 10, trial="t", expert="near", boxes=[near]), 0.0)


def test_fusion_with_the_oracle_gate_follows_the_truth_of_each_frame():
    core = Fusion(FusionConfig(gate="oracle", smoothing="none"))
    core.set_expected(["far", "near"])
    core.on_event(Event(kind="reset", trial="t"))
    far, near = [226.0, 222.0, 30.0, 30.0, 0.9], [300.0, 180.0, 40.0, 40.0, 0.6]
    (t0,) = frame(core, 0, [301.0, 181.0, 40.0, 40.0], far, near)
    (t1,) = frame(core, 1, [225.0, 223.0, 30.0, 30.0], far, near)
    assert (t0.expert, t1.expert) == ("near", "far")
    # Detections whose truth never came: nothing chosen (counted), never a guess.
    out = core.on_detections(Detections(seq=2, t=0.2, trial="t", expert="far", boxes=[far]), 0.0)
    out += core.on_detections(Detections(seq=2, t=0.2, trial="t", expert="near", boxes=[near]), 0.0)
    assert out[0].expert == "none" and core.counts["no_truth"] == 1


def test_other_gates_ignore_the_truth():
    core = Fusion(FusionConfig())
    core.set_expected(["far", "near"])
    core.on_event(Event(kind="reset", trial="t"))
    (t0,) = frame(core, 0, [301.0, 181.0, 40.0, 40.0], [226.0, 222.0, 30.0, 30.0, 0.9], [300.0, 180.0, 40, 40, 0.6])
    assert t0.expert == "far"  # the paper's: nearest the image centre


def test_the_oracle_is_refused_outside_the_harness(monkeypatch, capsys):
    from services.fusion.__main__ import parse_args

    monkeypatch.delenv("AAV_HARNESS", raising=False)
    with pytest.raises(SystemExit):
        parse_args(["--gate", "oracle"])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "--gate oracle" in err and "harness" in err
    monkeypatch.setenv("FUSION_GATE", "oracle")
    with pytest.raises(SystemExit):
        parse_args([])
    monkeypatch.setenv("AAV_HARNESS", "1")
    assert parse_args([]).gate == "oracle"
