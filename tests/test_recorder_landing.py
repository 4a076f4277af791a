"""One short landing through the real stack, recorded, replayed and watched.

The dual stack (router and every service as its own process, wired by
compose.yaml, lock-step) flies a short trial from (-70, 65, 40) over scene 3
(the start of test_landing_e2e), ended by the sim's time limit, while
``experiments.runner`` records it with ``services.recorder``. Then:

- the MCAP opens with the mcap reader (summary and footer): every channel
  has its schema; frames recorded = frames the sim published (its states) =
  images = calibrations; each expert's annotations per frame = its
  detections per frame; poses monotonic in time;
- ``python -m experiments.replay_mcap`` with the services' weights and gate
  reproduces every recorded Target exactly (``differing=0``).
"""
from __future__ import annotations

import subprocess
import sys
import time

import pytest
from mcap.reader import make_reader

from common.keys import EXPERTS
from common.messages import Detections, Frame, ResetRequest, Target, VehicleState
from experiments.runner import LandingRunner, ModelConfig
from services.recorder.core import IMAGE, annotations_topic
from services.recorder.mcap_file import read_messages
from tests.conftest import ROOT
from tests.test_recorder import _annotations

NS = "test/recorded"
START = (-70.0, 65.0, 40.0)
SCENE_SEED = 3
TIME_LIMIT_S = 3.0  # simulated seconds: 30 frames, then the sim's timeout Event ends the trial
TRIAL_WALL_S = 240.0
REPLAY_WALL_S = 180.0


@pytest.fixture(scope="module")
def landing(tmp_path_factory):
    """(TrialResult, path of its MCAP, seconds the flight took)."""
    d = tmp_path_factory.mktemp("recorded")
    out = d / "landing.mcap"
    req = ResetRequest(trial="recorded", x=START[0], y=START[1], z=START[2], scene_seed=SCENE_SEED,
                       time_limit_s=TIME_LIMIT_S)
    t0 = time.monotonic()
    with LandingRunner(ModelConfig("dual"), compose=ROOT / "compose.yaml", namespace=NS,
                       log_path=d / "services.log") as runner:
        t1 = time.monotonic()
        r = runner.fly(req, wall_timeout_s=TRIAL_WALL_S, record_mcap=out)
    print(f"\nrecorded landing: {r.outcome} after {r.frames} frames, stack up {t1 - t0:.0f} s, "
          f"flight {r.wall_time_s:.0f} s, {out.stat().st_size / 1e6:.1f} MB")
    assert r.outcome == "timeout", f"{r.outcome}: {r.reason}; see {d / 'services.log'}"
    return r, out


def raw(path, topic, cls):
    return [cls.decode(m.data) for _, ch, m in read_messages(path) if ch.topic == topic]


def test_the_recording_opens_with_schemas_and_counts_what_was_published(landing):
    r, out = landing
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()
    for ch in summary.channels.values():
        assert ch.schema_id in summary.schemas and summary.schemas[ch.schema_id].data, f"{ch.topic}: no schema"
    frames = [f for f in raw(out, f"{NS}/sim/frame", Frame) if f.trial == r.trial]
    assert len(frames) == r.frames > 10 and [f.seq for f in frames] == list(range(r.frames))
    counts = {c.topic: summary.statistics.channel_message_counts[c.id] for c in summary.channels.values()}
    assert counts[IMAGE] == counts["/camera/calibration"] == r.frames
    for e in EXPERTS:
        dets = raw(out, f"{NS}/expert/{e}/detections", Detections)
        anns = [_annotations(m.data) for _, ch, m in read_messages(out) if ch.topic == annotations_topic(e)]
        assert [len(a.points) for a in anns] == [len(d.boxes) for d in dets] and len(dets) == r.frames, e
    assert sum(len(d.boxes) for e in EXPERTS for d in raw(out, f"{NS}/expert/{e}/detections", Detections)) > 0
    states = raw(out, f"{NS}/sim/state", VehicleState)
    poses = [m for _, ch, m in read_messages(out) if ch.topic == "/vehicle/pose"]
    assert [s.t for s in states] == sorted(s.t for s in states) and len(set(s.t for s in states)) == len(states)
    assert [m.log_time for m in poses] == sorted(m.log_time for m in poses) and len(poses) == len(states)


def test_replaying_with_the_same_weights_and_gate_reproduces_every_target(landing):
    r, out = landing
    targets = [t for t in raw(out, f"{NS}/fusion/target", Target) if t.trial == r.trial]
    assert len(targets) == r.frames and any(t.valid for t in targets)
    p = subprocess.run([sys.executable, "-m", "experiments.replay_mcap", str(out), "--model", "dual:paper"],
                       cwd=ROOT, capture_output=True, text=True, timeout=REPLAY_WALL_S)
    assert p.returncode == 0, p.stderr[-3000:]
    assert p.stdout.splitlines()[-1] == f"frames={len(targets)} differing=0", p.stdout[-3000:]
