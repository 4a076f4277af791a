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
