"""bench.workers: its configurations parse or are refused in one line; the overhead per trial is what it says."""
from __future__ import annotations

import argparse
import json

import pytest

from bench.workers import configs, summarise


def test_configs_parse_and_bad_ones_are_refused():
    assert configs("parallel:1, workers:4") == [("parallel", 1), ("workers", 4)]
    for bad in ("parallel", "workers:0", "gpu:2", "workers:x", ","):
        with pytest.raises(argparse.ArgumentTypeError, match="--configs"):
            configs(bad)


def test_overhead_is_the_wall_per_slot_beyond_flying(tmp_path):
    rows = [{"trial": f"t{i}", "wall_time_s": 30.0, "success": True} for i in range(4)]
    (tmp_path / "trials.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    s = summarise("workers", 2, 70.0, tmp_path)  # 4 trials of 30 s on 2 slots would take 60 s: 5 s each beyond
    assert s["overhead_per_trial_s"] == 5.0 and s["trials_per_min"] == round(60 * 4 / 70, 3) and s["landed"] == 4
