"""Whole landings: the real stack in lock-step, and the in-process loop with the real detectors.

- dual, through a router and every service as its own process
  (:class:`experiments.landing.runner.LandingRunner`, wired by compose.yaml), from
  (-70, 65, 40) over scene 3: touches down within 1.5 m of the pad at (-80, 75);
- near only from 110 m above the pad: whatever it does, the trial ends with a
  clear outcome (a touchdown or a failure Event) within a wall-time bound; the
  outcome is printed and recorded, not judged (the paper's near expert lost
  every 110 m start);
- moving the pad moves the touchdown point: the in-process loop
  (:func:`experiments.landing.replay.fly`, the same cores, the trained detectors, no
  oracle) flown from the same start relative to the pad with the pad at
  (-80, 75) and at (-60, 95) lands next to each pad.

Starts are low (40 m through the stack, 23 m above the pad's 16.7 m roof in
scene 3; 30 m in process, 13 m above it) to bound the run time, except the
near-only 110 m start, whose sim time limit bounds it. Scene 3 (a trial seed,
never seen in training) because the issue's start (-70, 65, 40) must see the
pad: in a city whose pad roof is 25-28 m high (seeds 0, 7, 11) it is 12-14 m
above the roof and 14 m to the side, with the pad at or beyond the edge of the
90 deg view.
"""
from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest

from common.messages import FAILURE_KINDS, ResetRequest
from experiments.landing.replay import fly, load_experts
from experiments.landing.runner import TERMINAL, LandingRunner, ModelConfig, result_dict
from services.fusion.core import FusionConfig
from tests.conftest import ROOT

SCENE_SEED = 3
PAD = (-80.0, 75.0)
MAX_ERROR_M = 1.5
DUAL_START = (-70.0, 65.0, 40.0)
NEAR_START = (-80.0, 75.0, 110.0)
TIME_LIMIT_S = 90.0  # simulated seconds per trial: a 15-85 m descent, or the lost -> abort path (~30 s)
TRIAL_WALL_S = 300.0  # wall-clock bound on one lock-step trial on two busy cores
REPLAY_WALL_S = 240.0  # wall-clock bound on one in-process flight
MOVED_PAD = (-60.0, 95.0)
REPLAY_OFFSET = (4.0, -3.0, 30.0)  # start relative to the pad (x, y) and absolute z (13 m over the roof), m


def _request(trial: str, start, pad=PAD) -> ResetRequest:
    return ResetRequest(trial=trial, x=start[0], y=start[1], z=start[2], scene_seed=SCENE_SEED,
                        helipad_x=pad[0], helipad_y=pad[1], time_limit_s=TIME_LIMIT_S)


def _summary(r) -> str:
    d = result_dict(r, with_track=False)
    return json.dumps({k: d[k] for k in ("trial", "model", "outcome", "error_m", "touchdown", "reason",
                                         "sim_time_s", "wall_time_s", "frames", "selections", "phases")})


def _fly_stack(mode: str, start, tmp_path, record_property):
    log_path = tmp_path / f"{mode}.log"
    t0 = time.monotonic()
    with LandingRunner(ModelConfig(mode, mode), compose=ROOT / "compose.yaml", namespace=f"test/e2e/{mode}",
                       log_path=log_path) as runner:
        r = runner.fly(_request(f"e2e-{mode}", start), wall_timeout_s=TRIAL_WALL_S)
    wall = time.monotonic() - t0
    print(f"\n{mode} from {start}: {_summary(r)} (stack up and down: {wall:.0f} s)")
    record_property(f"{mode}_outcome", _summary(r))
    return r, log_path


def test_dual_lands_within_1p5_m_through_the_real_stack(tmp_path, record_property):
    r, log_path = _fly_stack("dual", DUAL_START, tmp_path, record_property)
    assert r.outcome in TERMINAL, f"trial did not end within {TRIAL_WALL_S} s wall ({r.outcome}); see {log_path}"
    assert r.outcome == "touchdown" and r.success, f"dual ended in {r.outcome}: {r.reason}"
    assert r.error_m <= MAX_ERROR_M, f"dual touched down {r.error_m:.2f} m from the pad at {r.touchdown}"
    assert r.frames > 10 and set(r.selections) - {"none"}, f"no expert was ever chosen: {r.selections}"


def test_near_only_from_110_m_ends_with_a_clear_outcome(tmp_path, record_property):
    t0 = time.monotonic()
    r, log_path = _fly_stack("near", NEAR_START, tmp_path, record_property)
    assert time.monotonic() - t0 < TRIAL_WALL_S + 120, "near trial (with stack start-up) ran past its wall bound"
    assert r.outcome in TERMINAL, f"trial never ended ({r.outcome}) within {TRIAL_WALL_S} s wall; see {log_path}"
    kinds = [e["kind"] for e in r.events]
    if r.outcome == "touchdown":
        assert r.success and math.isfinite(r.error_m) and "touchdown" in kinds
    else:
        assert r.outcome in FAILURE_KINDS and r.outcome in kinds, f"outcome {r.outcome} without its Event: {r.events}"
        assert r.reason, f"failure {r.outcome} without a reason"
    assert r.sim_time_s <= TIME_LIMIT_S + 1.0


@pytest.fixture(scope="module")
def experts():
    return load_experts("dual")  # the trained detectors from weights/, not the oracle


def test_moving_the_pad_moves_the_touchdown_point(experts):
    ends = {}
    for pad in (PAD, MOVED_PAD):
        start = (pad[0] + REPLAY_OFFSET[0], pad[1] + REPLAY_OFFSET[1], REPLAY_OFFSET[2])
        t0 = time.monotonic()
        end, steps = fly(_request("replay-moved", start, pad), experts, FusionConfig(mode="dual"))
        wall = time.monotonic() - t0
        chosen = {e: sum(s.expert == e for s in steps) for e in ("far", "near", "none")}
        print(f"\npad {pad}: {end.kind if end else None} at "
              f"{None if end is None else (round(end.x, 2), round(end.y, 2))}, {len(steps)} frames, "
              f"{wall:.0f} s wall, chosen {chosen}")
        assert wall < REPLAY_WALL_S
        assert end is not None and end.kind == "touchdown", f"pad {pad}: ended in {end and end.kind}: {end and end.reason}"
        err = math.hypot(end.x - pad[0], end.y - pad[1])
        assert err <= MAX_ERROR_M, f"pad {pad}: touched down at ({end.x:.2f}, {end.y:.2f}), {err:.2f} m off"
        ends[pad] = np.array([end.x, end.y])
    moved = ends[MOVED_PAD] - ends[PAD]
    offset = np.subtract(MOVED_PAD, PAD)
    assert np.linalg.norm(moved - offset) <= 2 * MAX_ERROR_M, f"touchdown moved by {moved}, the pad by {offset}"
