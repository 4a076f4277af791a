"""A landing's diagnosis: frame verdicts against the sim's truth, and a failed trial's cause."""
from __future__ import annotations

from experiments.landing.diagnosis import CAUSES, cause, on_box, summarize, verdict

PAD = [200.0, 220.0, 40.0, 40.0]


def test_a_frame_is_a_hit_a_wrong_pick_a_miss_or_out_of_view():
    on, off = [205.0, 215.0, 30.0, 30.0], [60.0, 60.0, 30.0, 30.0]
    assert verdict(PAD, {"far": [off], "near": [on]}, on) == "h"
    assert verdict(PAD, {"far": [off], "near": [on]}, off) == "w"   # the gate took the wrong expert's box
    assert verdict(PAD, {"far": [off, on]}, []) == "w"              # or none at all
    assert verdict(PAD, {"far": [off]}, off) == "m"                 # nobody found the pad
    assert verdict([], {"far": [on]}, on) == "o"
    assert on_box([219.0, 239.0, 5, 5], PAD) and not on_box([221.0, 220.0, 5, 5], PAD)


def test_a_failed_trials_cause_comes_from_its_frames():
    tracked = summarize("o" * 5 + "h" * 90 + "m" * 5, on_twin=0)
    assert tracked["hit"] == 90 and tracked["miss"] == 5 and tracked["out_of_view"] == 5
    assert cause("timeout", tracked) == "controller"
    assert cause("timeout", tracked, latency=True) == "latency"
    assert cause("abort", summarize("h" * 30 + "m" * 60, 0)) == "detector"
    assert cause("abort", summarize("h" * 30 + "w" * 50 + "m" * 10, 0)) == "gate"
    assert cause("decoy_landing", summarize("h" * 90 + "w" * 10, 40)) == "gate"  # even when mostly tracked
    assert cause("timeout", summarize("o" * 50, 0)) == "start"
    assert set(CAUSES) == {"start", "detector", "gate", "controller", "latency"}


def test_the_gate_is_measured_against_the_oracle():
    from experiments.landing.diagnosis import gate_metrics, oracle

    pad = [200.0, 200.0, 40.0, 40.0]
    far, near = [230.0, 200.0, 30.0, 30.0, 0.9], [204.0, 203.0, 30.0, 30.0, 0.7]
    far_weak = [201.0, 200.0, 30.0, 30.0, 0.3]  # the far expert's second box, right on the pad
    assert oracle(pad, {"far": [far], "near": [near]}) == ("near", near)
    assert oracle(pad, {"far": [far, far_weak], "near": [near]}) == ("far", far_weak)  # any box, not only the best
    assert oracle([], {"far": [far]}) is None and oracle(pad, {"far": [], "near": []}) is None
    frames = [[0, pad, "near", near[:4], [far], [near]],   # agrees, no regret
              [1, pad, "far", far[:4], [far], [near]],     # the confidently wrong expert: 30 - 5 px of regret
              [2, [], "far", far[:4], [far], [near]],      # pad out of view: not counted
              [3, pad, "none", [], [far], []]]             # chose nothing: disagrees, no regret
    g = gate_metrics(frames, ["far", "near"])
    assert g["frames"] == 3 and g["agreement"] == round(1 / 3, 4)
    assert g["regret_px"] == round((0.0 + 30.0 - 5.0) / 2, 3)
    assert gate_metrics([], ["far", "near"]) == {"frames": 0, "agreement": None, "regret_px": None}
    d = summarize("hh", 0, frames[:2], ["far", "near"])
    assert d["gate"]["frames"] == 2 and d["per_frame"][1][2] == "far"
