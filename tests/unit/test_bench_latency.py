"""bench.latency's pooling and report: what it counts of the landings it flew (the landings themselves are the
benchmark's, run by hand: README)."""
from __future__ import annotations

from bench import latency
from bench.latency import _max_gap, merge, print_report, split_by_ran, too_slow


def _report(frames: int, unseen: int, far_seqs: list[int]) -> dict:
    return {"samples": {"end to end": [50.0, 70.0], "far inference": [60.0]}, "frames": frames,
            "dropped": {"far": frames - len(far_seqs), "near": 0}, "max_gap": {"far": _max_gap(far_seqs), "near": 0},
            "unseen": unseen}


def test_merge_pools_the_landings_and_counts_unseen_targets(capsys):
    rep = merge([_report(10, 2, [0, 1, 3, 4, 6]), _report(6, 1, [0, 2, 3])])
    assert rep["frames"] == 16 and rep["unseen"] == 3
    assert rep["dropped"]["far"] == 8 and rep["max_gap"]["far"] == 1
    assert rep["rows"]["end to end"]["n"] == 4 and rep["rows"]["end to end"]["p50"] == 60.0
    print_report(None, rep)
    out = capsys.readouterr().out
    assert "far expert: 8 of 16 frames not processed, at most 1 in a row" in out
    assert "fusion: 3 of 16 Targets unseen (no box, and an expert never answered" in out


def test_end_to_end_is_split_by_how_many_experts_ran_the_frame():
    rows = split_by_ran({1: 20.0, 2: 45.0, 3: 30.0, 4: 99.0}, {1: {"far"}, 2: {"far", "near"}, 3: {"near"}})
    assert rows == {"e2e, one expert": [20.0, 30.0], "e2e, both experts": [45.0]}  # seq 4: nobody said it ran


def test_an_expert_slower_than_the_frame_period_is_named():
    rep = merge([_report(10, 0, list(range(10)))])  # far inference 60 ms a frame
    assert too_slow(rep, 10.0) == []  # a 100 ms period: it keeps up
    assert too_slow(rep, 20.0) == ["far expert: inference p50 60.0 ms over the 20 Hz camera's 50 ms period: "
                                   "this host cannot keep up at this rate"]


def test_the_size_rule_reaches_fusion_only_with_the_gated_schedule():
    from experiments.trials import schedule_env

    a = latency.parse_args(["--schedule", "gated", "--schedule-rule", "size"])
    assert schedule_env(a) == {"FUSION_SCHEDULE": "gated", "FUSION_SCHEDULE_RULE": "size"}
    assert schedule_env(latency.parse_args(["--schedule-rule", "size"])) == {}  # both: the paper, no rule


def test_the_window_reaches_fusion_and_the_far_expert_only_with_the_gated_schedule():
    from experiments.trials import FAR_WINDOW_INPUT, schedule_env

    a = latency.parse_args(["--schedule", "gated", "--schedule-window", "--expert-threads", "2"])
    assert schedule_env(a) == {"FUSION_SCHEDULE": "gated", "FUSION_SCHEDULE_WINDOW": "true"}
    env = latency.service_env(a)
    assert env["far_expert"] == {"EXPERT_WINDOW_INPUT": str(FAR_WINDOW_INPUT), "EXPERT_THREADS": "2"}
    assert env["near_expert"] == {"EXPERT_THREADS": "2"}  # the near expert reads whole frames
    plain = latency.parse_args(["--schedule-window"])  # both: the paper, no window
    assert schedule_env(plain) == {} and latency.service_env(plain) == {"far_expert": {}, "near_expert": {}}
