"""An expert service as a real process on a real router.

    python -m services.near_expert --connect <router> --namespace test/exp

The test publishes camera frames on ``test/exp/sim/frame`` the way the sim
does and reads ``test/exp/expert/near/detections``: a good frame is
answered with Detections of its seq, in frame pixels; malformed frames
(wrong size, not msgpack, a JPEG that does not decode) are dropped with a
log line naming the key and the reason, and the service goes on answering;
a burst of frames is answered only in part, ending with the newest (the
subscriber keeps one frame). A missing weights file stops the service at
start-up with one line naming ``--weights``.
"""
from __future__ import annotations

import os
import subprocess
import sys
import time

import msgpack
import numpy as np
import pytest
import zenoh

from common.keys import Keys
from common.messages import Detections, Frame
from world.camera import CameraModel, Renderer, Weather, pad_box
from world.scene import make_scene
from tests.conftest import ROOT, spawn, stop_process
from experiments.coco import iou

NAMESPACE = "test/exp"
KEYS = Keys(NAMESPACE)
READY_S = 60.0  # start-up: torch, the weights, a Zenoh session, on two busy cores
ANSWER_S = 20.0  # one frame through the detector and back, with margin for load
LOG_S = 10.0  # a dropped frame's log line reaches the file
QUIET_S = 2.0  # how long "no answer" is watched for after a bad frame
SEED = 3  # a trial-range city (never in training); circle_h pad
CAM = CameraModel()


def _pose():
    """Camera level 15 m above the pad, offset so the pad sits off-centre (frame px != input px)."""
    pad = make_scene(SEED).pad
    return pad, (pad.x + 6.0, pad.y - 4.0, pad.z + 15.0, 0.0, 0.0, 0.0)


@pytest.fixture(scope="module")
def scene_frame():
    """(448x448 RGB image with the pad, the pad's true box in frame px)."""
    pad, pose = _pose()
    r = Renderer(make_scene(SEED), CAM, noise_seed=SEED)
    img = r.render(pose, Weather(), np.random.default_rng(0))
    truth = pad_box(r.scene.pad, pose, CAM)
    assert truth is not None
    return img, truth


def frame(img: np.ndarray, seq: int, trial: str = "x") -> bytes:
    return Frame.from_image(img, seq=seq, t=seq * 0.1, trial=trial, fx=CAM.fx, fy=CAM.fy, cx=CAM.cx,
                            cy=CAM.cy).encode()


def raw_frame(seq: int, width: int, height: int, data: bytes, encoding: str = "rgb8") -> bytes:
    """A Frame map packed by hand, so it can say anything (Frame.encode would, too; decode checks)."""
    return msgpack.packb({"v": 1, "seq": seq, "t": seq * 0.1, "trial": "x", "stamp_ns": time.time_ns(),
                          "width": width, "height": height, "encoding": encoding, "data": data,
                          "fx": CAM.fx, "fy": CAM.fy, "cx": CAM.cx, "cy": CAM.cy}, use_bin_type=True)


class Link:
    """The sim's side of the expert: a frame publisher and a detections subscriber."""

    def __init__(self, session, proc, log_path, keys: Keys = KEYS):
        self.proc, self.log_path, self.keys = proc, log_path, keys
        self.pub = session.declare_publisher(keys.frame, congestion_control=zenoh.CongestionControl.BLOCK)
        self.sub = session.declare_subscriber(keys.detections("near"))

    def close(self) -> None:
        self.sub.undeclare()
        self.pub.undeclare()

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def drain(self) -> list[Detections]:
        out = []
        while (s := self.sub.try_recv()) is not None:
            out.append(Detections.decode(s.payload.to_bytes(), self.keys.detections("near")))
        return out

    def collect(self, timeout_s: float, until=None) -> list[Detections]:
        """Detections arriving within ``timeout_s`` (stops early once ``until(all so far)`` holds)."""
        got, deadline = [], time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            assert self.proc.poll() is None, f"expert exited with {self.proc.returncode}:\n{self.log()[-3000:]}"
            got += self.drain()
            if until is not None and until(got):
                break
            time.sleep(0.02)
        return got

    def answer(self, payload: bytes, seq: int) -> Detections:
        self.drain()
        self.pub.put(payload)
        got = self.collect(ANSWER_S, until=lambda g: any(d.seq == seq for d in g))
        match = [d for d in got if d.seq == seq]
        assert match, f"no Detections for seq {seq} within {ANSWER_S} s (got seqs {[d.seq for d in got]}):\n" \
                      f"{self.log()[-2000:]}"
        return match[0]

    def wait_log(self, *phrases: str) -> str:
        """The first log line holding every phrase, waiting up to LOG_S for it."""
        deadline = time.monotonic() + LOG_S
        while True:
            for line in self.log().splitlines():
                if all(p in line for p in phrases):
                    return line
            assert time.monotonic() < deadline, f"no log line with {phrases}:\n{self.log()[-3000:]}"
            time.sleep(0.1)


@pytest.fixture(scope="module")
def link(router, client, tmp_path_factory):
    log_path = tmp_path_factory.mktemp("near_expert") / "near_expert.log"
    proc = spawn(["-m", "services.near_expert", "--connect", router, "--namespace", NAMESPACE], log_path)
    try:
        deadline = time.monotonic() + READY_S
        key = KEYS.alive("near_expert")
        assert key == "test/exp/alive/near_expert"
        while not any(r.ok is not None for r in client.liveliness().get(key, timeout=1.0)):
            assert proc.poll() is None, f"near_expert exited with {proc.returncode}:\n{log_path.read_text()[-3000:]}"
            assert time.monotonic() < deadline, f"near_expert not alive after {READY_S} s:\n{log_path.read_text()[-3000:]}"
            time.sleep(0.2)
        yield Link(client, proc, log_path)
    finally:
        stop_process(proc)


def test_a_frame_is_answered_with_detections_in_frame_pixels(link, scene_frame):
    img, truth = scene_frame
    payload = frame(img, seq=5)
    sent_ns = Frame.decode(payload).stamp_ns
    det = link.answer(payload, seq=5)
    assert det.expert == "near" and det.trial == "x" and det.seq == 5 and det.t == pytest.approx(0.5)
    assert det.input_size == 512 and det.inference_ms > 0
    # Transport as the expert saw it: the frame's own stamp, and a receipt after it
    # and before the answer was published (one machine, one wall clock).
    assert det.frame_stamp_ns == sent_ns and sent_ns < det.received_ns < det.stamp_ns
    assert det.boxes, "no box on a frame that shows the pad 15 m below"
    best = max(det.boxes, key=lambda b: b[4])
    # Frame px, not the 512 px network input: a box left in input px would sit ~14 % off
    # (the pad is off-centre) and be 14 % too large.
    assert iou(best[:4], truth) >= 0.6, f"best box {np.round(best, 1)} vs pad {np.round(truth, 1)}"
    assert abs(best[0] - truth[0]) < 0.1 * truth[2] and abs(best[1] - truth[1]) < 0.1 * truth[3]
    for u, v, w, h, conf in det.boxes:
        assert 0 <= u <= CAM.width and 0 <= v <= CAM.height and 0 < w <= 1.2 * CAM.width and 0 < h <= 1.2 * CAM.height
        assert 0.0 <= conf <= 1.0


def _bad_inputs(img):
    jpeg = Frame.from_image(img, encoding="jpeg").data
    rng = np.random.default_rng(1)
    return [
        # (name, payload, seq it claims, phrases of its log line besides the key)
        ("wrong size", raw_frame(6, 448, 448, img[:100].tobytes()), 6, ("Frame.data", "expected 448x448x3")),
        ("not msgpack", rng.integers(0, 256, 5000, dtype=np.uint8).tobytes(), None, ("not a msgpack Frame",)),
        ("corrupt JPEG", raw_frame(8, 448, 448, jpeg[:200] + bytes(rng.integers(0, 256, 3000, dtype=np.uint8)),
                                   encoding="jpeg"), 8, ("JPEG does not decode",)),
    ]


@pytest.mark.parametrize("which", [0, 1, 2], ids=["wrong-size", "not-msgpack", "corrupt-jpeg"])
def test_bad_frames_are_dropped_logged_and_the_next_is_answered(link, scene_frame, which):
    img, _ = scene_frame
    name, payload, seq, phrases = _bad_inputs(img)[which]
    link.drain()
    link.pub.put(payload)
    line = link.wait_log("dropped", KEYS.frame, *phrases)
    assert line.count("\n") == 0 and "Traceback" not in link.log()
    quiet = link.collect(QUIET_S)
    assert not quiet, f"{name}: got Detections {[d.seq for d in quiet]} for a dropped frame"
    det = link.answer(frame(img, seq=9, trial=f"next-{name}"), seq=9)  # the service still serves (a new trial: seq 9 is not a duplicate)
    assert det.expert == "near" and det.boxes
    assert link.proc.poll() is None


def test_only_the_newest_frame_is_kept(link, scene_frame):
    img, _ = scene_frame
    link.drain()
    seqs = list(range(20, 25))
    payloads = [frame(img, seq=s, trial="burst") for s in seqs]
    for p in payloads:  # back to back, faster than one inference
        link.pub.put(p)
    got = link.collect(ANSWER_S, until=lambda g: any(d.seq == seqs[-1] for d in g))
    got += link.collect(1.0)  # anything still in flight
    answered = [d.seq for d in got if d.trial == "burst"]
    assert answered, "no answer to a burst of frames"
    assert answered[-1] == seqs[-1], f"last answer is seq {answered[-1]}, not the newest frame {seqs[-1]}"
    assert len(answered) <= 3, f"{len(answered)} of {len(seqs)} frames answered: stale frames were queued ({answered})"
    assert answered == sorted(set(answered)), f"answers out of order or repeated: {answered}"


def test_missing_weights_exit_with_one_line_naming_the_option(router):
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "services.near_expert", "--weights", "/nonexistent.pt",
                        "--connect", router, "--namespace", NAMESPACE],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode != 0
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, f"expected one line on stderr, got:\n{r.stderr}"
    assert "--weights" in lines[0] and "/nonexistent.pt" in lines[0], lines[0]
    assert time.monotonic() - t0 < 120


def test_claim_cpu_keeps_the_process_on_its_cpus():
    """In a child process (the affinity is the whole process's, inherited by its threads)."""
    code = ("import os; from services.expert.node import claim_cpu; cpu = min(os.sched_getaffinity(0)); "
            "claim_cpu({cpu}); print(sorted(os.sched_getaffinity(0)) == [cpu])")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "True", out.stdout + out.stderr


@pytest.mark.parametrize("pin", ["split", "shared", None])
def test_bench_latency_pins_the_experts_as_asked(pin):
    """bench.latency's CPU layouts: split = far alone on the last CPU; shared = both there; none = unpinned."""
    from bench.latency import expert_env

    env = expert_env(pin, "idle")
    last = str(max(os.sched_getaffinity(0)))
    assert all(e["EXPERT_POLICY"] == "idle" for e in env.values())
    if pin is None:
        assert not any("EXPERT_CPUS" in e for e in env.values())
        return
    assert env["far_expert"]["EXPERT_CPUS"] == last
    near = env["near_expert"]["EXPERT_CPUS"].split(",")
    others = [str(c) for c in sorted(os.sched_getaffinity(0))[:-1]] or [last]
    assert near == ([last] if pin == "shared" else others)


def test_bench_latency_sets_the_experts_backend_as_asked():
    from bench.latency import expert_env

    assert expert_env(None, None, "openvino:bf16")["far_expert"] == {"EXPERT_BACKEND": "openvino",
                                                                      "EXPERT_PRECISION": "bf16"}
    assert expert_env(None, None, "onnxruntime")["near_expert"] == {"EXPERT_BACKEND": "onnxruntime",
                                                                     "EXPERT_PRECISION": "f32"}
    assert expert_env(None, None) == {"far_expert": {}, "near_expert": {}}  # compose.yaml's


# backend, precision, the largest box difference from torch's (px), a library only that runtime maps
EXPORTED = [("onnxruntime", "f32", 1e-3, "onnxruntime"), ("openvino", "bf16", 1.0, "libopenvino")]


@pytest.mark.parametrize("backend,precision,max_px,library", EXPORTED)
def test_an_exported_backend_answers_torchs_boxes_without_loading_torch(router, client, link, scene_frame, tmp_path,
                                                                        backend, precision, max_px, library):
    """The same frame through a second near expert, ``--backend B``, in its own namespace: the boxes equal
    the torch service's (f32: the parity bound, 1e-3 px; bf16: the same boxes within a px), and the process
    never maps torch."""
    img, _ = scene_frame
    ns = f"test/exp-{backend}"
    log_path = tmp_path / f"near_expert_{backend}.log"
    proc = spawn(["-m", "services.near_expert", "--connect", router, "--namespace", ns, "--backend", backend,
                  "--precision", precision], log_path)
    try:
        keys = Keys(ns)
        deadline = time.monotonic() + READY_S
        while not any(r.ok is not None for r in client.liveliness().get(keys.alive("near_expert"), timeout=1.0)):
            assert proc.poll() is None, f"exited with {proc.returncode}:\n{log_path.read_text()[-3000:]}"
            assert time.monotonic() < deadline, f"not alive after {READY_S} s:\n{log_path.read_text()[-3000:]}"
            time.sleep(0.2)
        exported = Link(client, proc, log_path, keys)
        got = exported.answer(frame(img, seq=31, trial=backend), seq=31)
        exported.close()
        want = link.answer(frame(img, seq=31, trial=backend), seq=31)
        assert len(got.boxes) == len(want.boxes) > 0
        assert np.abs(np.asarray(got.boxes)[:, :4] - np.asarray(want.boxes)[:, :4]).max() <= max_px
        maps = open(f"/proc/{proc.pid}/maps").read()
        assert "libtorch" not in maps, f"the {backend} expert loaded torch"
        assert library in maps
        assert f"backend {backend} " in log_path.read_text()  # the ready line says what runs, at which precision
    finally:
        stop_process(proc)


def test_a_window_named_by_a_live_fusions_schedule_is_read_and_the_whole_frame_once_fusion_is_gone(
        router, client, link, scene_frame, tmp_path):
    """An expert with ``--window-input`` reads only the window a standing Schedule names (reported in its
    Detections, the pad's box in frame px as on the whole frame), and the whole frame once fusion's
    liveliness token is gone."""
    from common.messages import Schedule

    img, truth = scene_frame
    ns = "test/exp-window"
    keys, log_path = Keys(ns), tmp_path / "near_expert_window.log"
    proc = spawn(["-m", "services.near_expert", "--connect", router, "--namespace", ns, "--backend", "openvino",
                  "--window-input", "256"], log_path)
    try:
        deadline = time.monotonic() + READY_S
        while not any(r.ok is not None for r in client.liveliness().get(keys.alive("near_expert"), timeout=1.0)):
            assert proc.poll() is None, f"exited with {proc.returncode}:\n{log_path.read_text()[-3000:]}"
            assert time.monotonic() < deadline, f"not alive after {READY_S} s:\n{log_path.read_text()[-3000:]}"
            time.sleep(0.2)
        assert "window input 256" in log_path.read_text()
        windowed = Link(client, proc, log_path, keys)
        fusion = client.liveliness().declare_token(keys.alive("fusion"))
        time.sleep(0.5)  # the expert's liveliness subscriber sees fusion arrive
        centre = [float(truth[0]) + 15.0, float(truth[1]) - 10.0]
        client.put(keys.schedule, Schedule(seq=41, trial="win", run=["near"], window=centre).encode())
        time.sleep(0.3)
        got = windowed.answer(frame(img, seq=41, trial="win"), seq=41)
        whole = link.answer(frame(img, seq=41, trial="win-whole"), seq=41)
        assert got.window and got.window[2:] == [224.0, 224.0]  # 256 / 512 of each side of the 448 px frame
        assert got.boxes and iou(got.boxes[0][:4], whole.boxes[0][:4]) > 0.8
        fusion.undeclare()
        time.sleep(0.5)
        client.put(keys.schedule, Schedule(seq=42, trial="win", run=["near"], window=centre).encode())
        assert windowed.answer(frame(img, seq=42, trial="win"), seq=42).window == []  # fusion gone: all of it
        windowed.close()
    finally:
        stop_process(proc)
