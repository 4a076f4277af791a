"""The uncertainty gate: calibrated confidence picks, agreeing experts are fused by inverse variance."""
from __future__ import annotations

import math

import pytest

from common.messages import Detections, Event
from services.fusion.core import Fusion, FusionConfig
from services.fusion.gates import (Candidate, UncertaintyParams, agreement_chi2, inverse_variance, paper_gate,
                                   uncertainty_gate)

P = UncertaintyParams()


def cand(expert, u, v, side=20.0, conf=0.8, sigma=2.0, conf_cal=-1.0):
    return Candidate(expert, u, v, side, side, conf, sigma, conf_cal)


def test_a_confidently_wrong_expert_at_the_edge_of_its_scale_loses_to_a_calibrated_one():
    far = cand("far", 230.0, 226.0, side=300.0, conf=0.92, sigma=40.0, conf_cal=0.35)  # a frame-filling pad: far's edge
    near = cand("near", 150.0, 180.0, side=260.0, conf=0.7, sigma=6.0, conf_cal=0.93)
    assert paper_gate({"far": far, "near": near}, 224.0, 224.0) is far  # nearer the centre
    assert uncertainty_gate([far, near], P) is near


def test_the_decoy_at_the_centre_loses_to_the_pad_the_calibration_believes():
    decoy = cand("near", 224.0, 224.0, side=16.0, conf=0.6, sigma=3.0, conf_cal=0.52)
    pad = cand("far", 300.0, 120.0, side=18.0, conf=0.9, sigma=1.5, conf_cal=0.97)
    assert paper_gate({"far": pad, "near": decoy}, 224.0, 224.0) is decoy
    assert uncertainty_gate([decoy, pad], P) is pad


def test_agreeing_experts_are_fused_by_inverse_variance():
    far = cand("far", 200.0, 200.0, side=30.0, sigma=1.0, conf_cal=0.9)
    near = cand("near", 203.0, 204.0, side=34.0, sigma=2.0, conf_cal=0.8)
    assert agreement_chi2(far, near, P.sigma_floor_px) == pytest.approx(25.0 / 5.0)
    fused = uncertainty_gate([far, near], P)
    assert fused.u == pytest.approx((200.0 * 1 + 203.0 * 0.25) / 1.25)  # weights 1/1 and 1/4
    assert fused.v == pytest.approx((200.0 + 204.0 * 0.25) / 1.25)
    assert fused.w == pytest.approx((30.0 + 34.0 * 0.25) / 1.25)
    assert fused.expert == "far" and fused.sigma == pytest.approx(1.0 / math.sqrt(1.25))
    assert fused.conf_cal == 0.9


def test_experts_that_disagree_are_not_fused_and_the_more_likely_wins():
    far = cand("far", 100.0, 100.0, sigma=2.0, conf_cal=0.7)
    near = cand("near", 140.0, 100.0, sigma=2.0, conf_cal=0.8)
    assert agreement_chi2(far, near, 1.0) == pytest.approx(1600 / 8)
    assert uncertainty_gate([far, near], P) is near


def test_an_unknown_sigma_is_never_agreement_and_the_floor_bounds_a_zero_one():
    a, b = cand("far", 100.0, 100.0, sigma=0.0), cand("near", 100.0, 100.0, sigma=2.0)
    assert agreement_chi2(a, b, 1.0) == math.inf
    assert inverse_variance(cand("far", 0.0, 0.0, sigma=0.01), cand("near", 10.0, 0.0, sigma=1.0), 1.0).u == \
        pytest.approx(5.0)  # both at the 1 px floor: equal weights


def test_a_missing_expert_or_an_unlikely_box_leaves_the_other():
    near = cand("near", 100.0, 100.0, conf_cal=0.9)
    assert uncertainty_gate([near], P) is near
    assert uncertainty_gate([cand("far", 1.0, 1.0, conf_cal=0.2), near], P) is near  # under min_p
    assert uncertainty_gate([cand("far", 1.0, 1.0, conf_cal=0.2)], P) is None
    assert uncertainty_gate([], P) is None


def test_each_experts_most_likely_box_is_its_candidate():
    low, high = cand("far", 10.0, 10.0, conf=0.95, conf_cal=0.6), cand("far", 300.0, 300.0, conf=0.7, conf_cal=0.9)
    assert uncertainty_gate([low, high], P) is high  # calibration by size can reorder one expert's boxes


def test_without_calibration_the_raw_confidence_decides():
    a, b = cand("far", 10.0, 10.0, conf=0.6), cand("near", 300.0, 300.0, conf=0.9)
    assert a.p == 0.6 and uncertainty_gate([a, b], P) is b


def test_fusion_uses_the_calibrated_confidences_of_the_detections():
    core = Fusion(FusionConfig(gate="uncertainty", smoothing="none"))
    core.set_expected(["far", "near"])
    core.on_event(Event(kind="reset", trial="t"))
    core.on_detections(Detections(seq=0, trial="t", expert="far", boxes=[[224.0, 224.0, 300.0, 300.0, 0.9]],
                                  sigma_px=[40.0], conf_cal=[0.3]), 0.0)
    near = Detections(seq=0, trial="t", expert="near", boxes=[[150.0, 180.0, 250.0, 250.0, 0.7]], sigma_px=[5.0],
                      conf_cal=[0.95])
    (target,) = core.on_detections(near, 0.0)
    assert target.valid and target.expert == "near" and target.raw_box[0] == pytest.approx(150.0)
    assert target.sigma_px == pytest.approx(5.0)


def test_the_bounds_are_checked():
    with pytest.raises(ValueError, match="min_p"):
        UncertaintyParams(min_p=1.5)
    with pytest.raises(ValueError, match="agree_chi2"):
        FusionConfig(uncertainty=UncertaintyParams(agree_chi2=0.0))
