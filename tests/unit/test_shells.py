"""The service shells in-process: each wired to a Zenoh peer session on loopback, no router, no processes.

Two peer sessions in this process (one listens on a free 127.0.0.1 port, the
other connects to it) stand in for the network: the test publishes a
service's inputs on one and reads its outputs on the other, while the shell
under test (FusionService, ControllerService, ExpertNode, SimNode) runs on
the first. The same shells run as processes in the live tests; here a shell
bug shows in a second.
"""
from __future__ import annotations

import contextlib
import threading
import time

import numpy as np
import pytest

from common.keys import Keys
from common.launch import free_port
from common.messages import (Detections, Event, Frame, ResetReply, ResetRequest, Schedule, Target, VehicleState,
                             VelocityCommand)
from common.session import make_config, open_session
from services.controller.__main__ import ControllerService
from services.controller.core import ControllerConfig
from services.expert.node import ExpertCore, ExpertNode
from services.fusion.__main__ import FusionService
from services.fusion.core import FusionConfig
from services.sim.__main__ import SimNode
from services.sim.core import SimConfig, SimCore

KEYS = Keys("unit/shell")
WAIT_S = 10.0


@pytest.fixture(scope="module")
def peers():
    """(the shells' session, the test's session): two peers on loopback."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    a = open_session(make_config("peer", listen=[endpoint]), max_wait_s=10)
    b = open_session(make_config("peer", connect=[endpoint]), max_wait_s=10)
    try:
        yield a, b
    finally:
        b.close()
        a.close()


class Inbox:
    """Decoded messages of one key, as they arrive."""

    def __init__(self, session, key: str, cls):
        self.items: list = []
        self.sub = session.declare_subscriber(key, lambda s: self.items.append(cls.decode(s.payload.to_bytes())))

    def wait(self, n: int, tick=None) -> list:
        deadline = time.monotonic() + WAIT_S
        while len(self.items) < n and time.monotonic() < deadline:
            if tick is not None:
                tick()
            time.sleep(0.01)
        return self.items


def _eventually(pred) -> bool:
    deadline = time.monotonic() + WAIT_S
    while not pred() and time.monotonic() < deadline:
        time.sleep(0.01)
    return pred()


def _put_when_matched(session, key: str, payloads: list[bytes]) -> None:
    _put_all_when_matched(session, {key: payloads})


def _put_all_when_matched(session, by_key: dict[str, list[bytes]]) -> None:
    """Publish on every key once each has a subscriber (so no put waits on another key's matching)."""
    pubs = {key: session.declare_publisher(key) for key in by_key}
    deadline = time.monotonic() + WAIT_S
    while not all(p.matching_status.matching for p in pubs.values()) and time.monotonic() < deadline:
        time.sleep(0.01)
    for key, payloads in by_key.items():
        for p in payloads:
            pubs[key].put(p)
    for p in pubs.values():
        p.undeclare()


def test_fusion_shell_pairs_both_experts_into_one_target_and_drops_a_mislabelled_one(peers):
    a, b = peers
    # Both experts alive (their liveliness tokens), so the frame waits for both; pairing waits longer than
    # the test does, so a slow machine cannot turn this into a one-expert frame.
    tokens = [b.liveliness().declare_token(KEYS.alive(f"{e}_expert")) for e in ("far", "near")]
    svc = FusionService(a, KEYS, FusionConfig(deadline_s=2 * WAIT_S))
    targets = Inbox(b, KEYS.target, Target)
    try:
        assert _eventually(lambda: svc.core.expected == {"far", "near"})
        far = Detections(seq=0, t=0.0, trial="s", expert="far", boxes=[[230.0, 224.0, 20.0, 20.0, 0.9]])
        near = Detections(seq=0, t=0.0, trial="s", expert="near", boxes=[[300.0, 224.0, 40.0, 40.0, 0.8]])
        liar = Detections(seq=1, t=0.1, trial="s", expert="near", boxes=[])
        _put_all_when_matched(b, {KEYS.detections("far"): [far.encode(), liar.encode()],  # near's on far's key
                                  KEYS.detections("near"): [near.encode()]})
        got = targets.wait(1, tick=svc.poll)
        assert len(got) == 1 and got[0].seq == 0 and got[0].expert == "far" and got[0].raw_box[0] == 230.0
        assert got[0].distances_px == {"far": 6.0, "near": 76.0}  # both experts' boxes were gated
        assert _eventually(lambda: svc.inbox.by_key[KEYS.detections("far")] == 1)  # the mislabelled one
    finally:
        targets.sub.undeclare()
        svc.close()
        for t in tokens:
            t.undeclare()


def test_controller_shell_answers_a_target_with_a_command_of_its_seq(peers):
    a, b = peers
    svc = ControllerService(a, KEYS, ControllerConfig())
    cmds = Inbox(b, KEYS.cmd, VelocityCommand)
    try:
        _put_when_matched(b, KEYS.state, [VehicleState(seq=4, trial="c", z=30.0, agl=30.0).encode()])
        target = Target(seq=4, t=0.4, trial="c", expert="near", raw_box=[200.0, 224.0, 30.0, 30.0],
                        box=[200.0, 224.0, 30.0, 30.0], conf=0.9, valid=True)
        _put_when_matched(b, KEYS.target, [target.encode(), target.encode()])  # the repeat is not answered
        got = cmds.wait(1)
        assert _eventually(lambda: svc.core.counts["duplicate"] == 1)
        assert [(c.seq, c.trial, c.phase) for c in got] == [(4, "c", "acquire")]
    finally:
        cmds.sub.undeclare()
        svc.close()


class _Detector:
    """A detector that boxes the brightest pixel (the shell is under test, not the network)."""

    input_size = 64

    def detect(self, img: np.ndarray, with_sigma: bool = False, window=None) -> np.ndarray:
        v, u = np.unravel_index(np.argmax(img[..., 0]), img.shape[:2])
        return np.array([[u, v, 4.0, 4.0, 0.9]])


@contextlib.contextmanager
def _running_expert(peers):
    """The near expert's shell running on its own thread in the first peer; its Detections as the second sees them."""
    a, b = peers
    node = ExpertNode(a, KEYS, ExpertCore("near", _Detector()), "camera")
    stop = threading.Event()
    worker = threading.Thread(target=node.run, args=(stop,), daemon=True)
    worker.start()
    dets = Inbox(b, KEYS.detections("near"), Detections)
    try:
        yield node, dets
    finally:
        stop.set()
        worker.join(2)
        dets.sub.undeclare()


def test_expert_shell_answers_the_newest_frame_with_its_seq_and_drops_a_bad_one(peers):
    a, b = peers
    with _running_expert(peers) as (node, dets):
        img = np.zeros((48, 64, 3), np.uint8)
        img[30, 10] = 255
        good = Frame.from_image(img, seq=3, t=0.3, trial="e", fx=32.0, fy=32.0, cx=32.0, cy=24.0)
        _put_when_matched(b, KEYS.camera_frame, [b"not msgpack"])
        assert _eventually(lambda: node.inbox.dropped == 1)  # one slot: the next frame would overwrite it
        _put_when_matched(b, KEYS.camera_frame, [good.encode()])
        got = dets.wait(1)
        assert len(got) == 1 and got[0].seq == 3 and got[0].boxes[0][:2] == [10.0, 30.0] and got[0].fx == 32.0
        assert node.inbox.dropped == 1


def test_sim_shell_answers_a_reset_and_steps_in_lock_step(peers):
    a, b = peers
    node = SimNode(a, KEYS, SimCore(SimConfig(width=64, height=64)), cmd_timeout_s=2.0)
    stop = threading.Event()
    worker = threading.Thread(target=node.run, args=(stop,), daemon=True)
    worker.start()
    frames, events = Inbox(b, KEYS.frame, Frame), Inbox(b, KEYS.event, Event)
    try:
        req = ResetRequest(trial="r", x=-80.0, y=75.0, z=60.0, scene_seed=3)
        # Ask once the sim's queryable is known to this peer (its declaration travels as a put's would).
        querier = b.declare_querier(KEYS.reset, timeout=WAIT_S)
        assert _eventually(lambda: querier.matching_status.matching), "the sim's reset queryable never matched"
        replies = list(querier.get(payload=req.encode()))
        assert ResetReply.decode(replies[0].ok.payload.to_bytes()).ok
        first = frames.wait(1)[0]
        assert (first.seq, first.trial, first.width) == (0, "r", 64)
        _put_when_matched(b, KEYS.cmd, [VelocityCommand(seq=0, trial="r").encode()])
        assert [f.seq for f in frames.wait(2)][:2] == [0, 1]  # the next frame only after command 0
        assert events.wait(1)[0].kind == "reset"
    finally:
        stop.set()
        worker.join(5)
        frames.sub.undeclare()
        events.sub.undeclare()


def test_expert_shell_follows_a_live_fusions_schedule_and_drops_a_bad_one(peers):
    a, b = peers
    with _running_expert(peers) as (node, dets):
        token = b.liveliness().declare_token(KEYS.alive("fusion"))
        assert _eventually(lambda: node.fusion_alive)
        img = np.zeros((48, 64, 3), np.uint8)
        img[30, 10] = 255
        _put_when_matched(b, KEYS.schedule, [b"\x93garbage", Schedule(seq=1, trial="g", run=["far"]).encode()])
        assert _eventually(lambda: node.schedule is not None and node.inbox.dropped == 1)
        _put_when_matched(b, KEYS.camera_frame, [Frame.from_image(img, seq=1, t=0.1, trial="g").encode()])
        assert dets.wait(1)[0].skipped and dets.items[0].boxes == []  # not asked for frame 1
        _put_when_matched(b, KEYS.schedule, [Schedule(seq=2, trial="g", run=["near"]).encode()])
        assert _eventually(lambda: node.schedule.seq == 2)
        _put_when_matched(b, KEYS.camera_frame, [Frame.from_image(img, seq=2, t=0.2, trial="g").encode()])
        got = dets.wait(2)
        assert not got[1].skipped and got[1].boxes[0][:2] == [10.0, 30.0] and got[1].cpu_ms >= 0.0
        token.undeclare()  # fusion gone: the old schedule is void, every frame runs
        assert _eventually(lambda: not node.fusion_alive and node.schedule is None)
        _put_when_matched(b, KEYS.camera_frame, [Frame.from_image(img, seq=3, t=0.3, trial="g").encode()])
        assert not dets.wait(3)[2].skipped
