"""One short landing through the real stack, recorded, replayed and watched.

The dual stack (router and every service as its own process, wired by
compose.yaml, lock-step) flies a short trial from (-70, 65, 40) over scene 3
(the start of test_landing_e2e), ended by the sim's time limit, while
``experiments.landing.runner`` records it with ``services.recorder``. Then:

- the MCAP opens with the mcap reader (summary and footer): every channel
  has its schema; frames recorded = frames the sim published (its states) =
  images = calibrations; each expert's annotations per frame = its
  detections per frame; poses monotonic in time;
- ``python -m experiments.replay_mcap`` with the services' weights and gate
  reproduces every recorded Target exactly (``differing=0``);
- ``services.viewer``, live on the same stack, in real headless Chromium:
  the page drew the frames, boxes and targets, its camera panel shows the
  rendered city (not a blank panel), its console has no errors. The
  screenshot is kept as an artefact: ``runs/test-artefacts/viewer_landing.png``.
"""
from __future__ import annotations

import contextlib
import shutil
import subprocess
import sys
import time

import pytest
from mcap.reader import make_reader

from common.keys import EXPERTS
from common.messages import Detections, Frame, ResetRequest, Target, VehicleState
from experiments.landing.runner import LandingRunner, ModelConfig
from services.recorder.core import IMAGE, annotations_topic
from recording.mcap_file import read_messages
from tests.conftest import ROOT, stop_process
from tests.live.test_recorder import _annotations
from tests.live.test_viewer import Browser, camera_shows_a_picture, start_viewer, stop_viewer

NS = "test/recorded"
START = (-70.0, 65.0, 40.0)
SCENE_SEED = 3
TIME_LIMIT_S = 3.0  # simulated seconds: 30 frames, then the sim's timeout Event ends the trial
TRIAL_WALL_S = 240.0
REPLAY_WALL_S = 180.0
ARTEFACTS = ROOT / "runs" / "test-artefacts"
VIEWER_LOGIN = {"ZENOH_USER": "viewer", "ZENOH_PASSWORD": "demo-viewer-change-me"}  # zenoh/users.txt (demo)


@pytest.fixture(scope="module")
def landing(tmp_path_factory):
    """(TrialResult, path of its MCAP, what the viewer's page showed)."""
    d = tmp_path_factory.mktemp("recorded")
    out = d / "landing.mcap"
    req = ResetRequest(trial="recorded", x=START[0], y=START[1], z=START[2], scene_seed=SCENE_SEED,
                       time_limit_s=TIME_LIMIT_S)
    t0 = time.monotonic()
    with LandingRunner(ModelConfig("dual"), compose=ROOT / "compose.yaml", namespace=NS,
                       log_path=d / "services.log") as runner:
        t1 = time.monotonic()
        with watched(runner.stack.endpoint, d) as page:
            r = runner.fly(req, wall_timeout_s=TRIAL_WALL_S, record_mcap=out)
            page.update(look(page["browser"], d, r.frames))
    print(f"\nrecorded landing: {r.outcome} after {r.frames} frames, stack up {t1 - t0:.0f} s, "
          f"flight {r.wall_time_s:.0f} s, {out.stat().st_size / 1e6:.1f} MB; page {page['stats']}")
    assert r.outcome == "timeout", f"{r.outcome}: {r.reason}; see {d / 'services.log'}"
    return r, out, page


@contextlib.contextmanager
def watched(endpoint: str, d):
    """The viewer, live on the stack, and a headless Chromium on its page."""
    proc, url = start_viewer(["--connect", endpoint, "--namespace", NS, "--scene-seed", str(SCENE_SEED)],
                             d / "viewer.log", env=VIEWER_LOGIN)
    browser = None
    try:
        browser = Browser(d)
        browser.open(url)
        browser.wait_for("document.getElementById('status').textContent === 'live'", 30)
        yield {"browser": browser}
        browser.close()
        browser = None
        stop_viewer(proc, d / "viewer.log")
    finally:
        if browser is not None:
            browser.close()
        stop_process(proc)


def look(browser, d, frames: int) -> dict:
    """Screenshot the page once it has drawn the trial's last frames; what it shows."""
    browser.wait_for(f"viewerStats.lastSeq >= {frames - 2} && viewerStats.targets > 0", 30)
    time.sleep(0.5)  # the last boxes and plots
    shot = browser.screenshot(d / "viewer_landing.png")
    ARTEFACTS.mkdir(parents=True, exist_ok=True)
    shutil.copy(d / "viewer_landing.png", ARTEFACTS / "viewer_landing.png")
    return {"panel": camera_shows_a_picture(shot, browser.element_box("camera")), "errors": list(browser.errors),
            "stats": browser.evaluate("JSON.stringify(viewerStats)")}


def raw(path, topic, cls):
    return [cls.decode(m.data) for _, ch, m in read_messages(path) if ch.topic == topic]


def test_the_recording_opens_with_schemas_and_counts_what_was_published(landing):
    r, out, _ = landing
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
    r, out, _ = landing
    targets = [t for t in raw(out, f"{NS}/fusion/target", Target) if t.trial == r.trial]
    assert len(targets) == r.frames and any(t.valid for t in targets)
    p = subprocess.run([sys.executable, "-m", "experiments.replay_mcap", str(out), "--model", "dual:paper"],
                       cwd=ROOT, capture_output=True, text=True, timeout=REPLAY_WALL_S)
    assert p.returncode == 0, p.stderr[-3000:]
    assert p.stdout.splitlines()[-1] == f"frames={len(targets)} differing=0", p.stdout[-3000:]


def test_the_viewer_showed_the_landing_in_chromium_without_console_errors(landing):
    _, _, page = landing
    assert page["errors"] == [], page["errors"]
    assert page["panel"]["std"] > 20 and page["panel"]["colours"] > 200, page["panel"]  # a blank panel: ~0 and 1
