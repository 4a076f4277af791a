"""A rendered flight video through camera -> far/near experts -> fusion, every service a real process.

The descent is written by the project's own renderer as a Motion-JPEG video (experiments.render_descent,
a city never used in training); fusion's chosen box is compared with the sim's true pad box frame by frame.
The camera's core and sources: tests/unit/test_camera_service.py.
"""
from __future__ import annotations

import subprocess
import sys
import time

import pytest

from common.keys import Keys
from common.messages import Event, Target
from experiments.landing.render_descent import render
from experiments.training.coco import iou
from tests.conftest import ROOT, spawn, stop_process, wait_alive

NAMESPACE = "test/cam"
KEYS = Keys(NAMESPACE)
READY_S = 90.0  # two experts load torch and their weights on two busy cores
PLAY_S = 120.0  # the whole video through the stack, with margin for load
SCENE_SEED = 7  # a trial-range city (0..9999 are never used in training)
FRAMES = 30
FPS = 4.0  # slow enough for both experts on two cores to answer every frame

# ----------------------------------------------------------------- live: video -> camera -> experts -> fusion


@pytest.fixture(scope="module")
def descent(tmp_path_factory):
    out = tmp_path_factory.mktemp("video") / "descent.avi"
    truth = render(out, SCENE_SEED, from_m=55.0, to_m=6.0, frames=FRAMES, offset_m=4.0, fps=FPS)
    return out, truth


def test_camera_cli_refuses_a_missing_source_in_one_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "services.camera", "--source", str(tmp_path / "none.mp4")], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "--source" in lines[0] and "none.mp4" in lines[0]


def test_a_rendered_flight_video_through_camera_experts_and_fusion_finds_the_true_pad(router, client, descent,
                                                                                      tmp_path):
    video, truth = descent
    common = ["--connect", router, "--namespace", NAMESPACE]
    targets: dict[int, Target] = {}
    events: list[Event] = []
    subs = [client.declare_subscriber(KEYS.target, lambda s: _keep(targets, Target.decode(s.payload.to_bytes()))),
            client.declare_subscriber(KEYS.camera_event, lambda s: events.append(Event.decode(s.payload.to_bytes())))]
    procs = []
    try:
        for name, extra in (("far_expert", ["--frame-source", "camera", "--nice", "0"]),
                            ("near_expert", ["--frame-source", "camera", "--nice", "0"]),
                            ("fusion", ["--smoothing", "none", "--deadline-s", "2.0"])):
            log = tmp_path / f"{name}.log"
            procs.append((spawn(["-m", f"services.{name}", *common, *extra], log), log, name))
        for proc, log, name in procs:
            wait_alive(client, KEYS.alive(name), READY_S, proc, log)
        cam_log = tmp_path / "camera.log"
        cam = spawn(["-m", "services.camera", "--source", str(video), "--rate", str(FPS), "--trial", "flight-1",
                     *common], cam_log)
        procs.append((cam, cam_log, "camera"))
        assert cam.wait(PLAY_S) == 0, cam_log.read_text()[-2000:]
        deadline = time.monotonic() + 20
        while len(targets) < FRAMES and time.monotonic() < deadline:
            time.sleep(0.1)
    finally:
        for s in subs:
            s.undeclare()
        for proc, _, _ in procs:
            stop_process(proc)
    assert [e.kind for e in events] == ["source_end"] and f"after {FRAMES} frames" in events[0].reason
    in_view = [k for k, row in enumerate(truth["frames"]) if row["box"] is not None]
    good = [k for k in in_view if k in targets and targets[k].valid
            and iou(targets[k].raw_box, truth["frames"][k]["box"]) >= 0.7]
    assert len(in_view) >= FRAMES - 2
    assert len(good) >= 0.9 * len(in_view), (f"{len(good)} of {len(in_view)} frames boxed at IoU >= 0.7; targets for "
                                             f"{len(targets)} frames: {sorted(set(in_view) - set(good))} missed")
    t = targets[in_view[0]]
    assert (t.fx, t.fy, t.cx, t.cy) == pytest.approx((truth["fx"], truth["fy"], truth["cx"], truth["cy"]))
    assert {tg.trial for tg in targets.values()} == {"flight-1"}


def _keep(store: dict, target: Target) -> None:
    store[target.seq] = target
