"""The sim as a real process on a real router, driven like the controller drives it.

    python -m services.sim --connect <router> --namespace test/sim

The test session resets a trial through the queryable, reads state and frame
for every step, answers each frame with the VelocityCommand of its seq
(lock-step), and waits for the touchdown Event. Bad resets are refused with
a reply that names the field, garbage on the command key is dropped, and the
sim keeps serving through all of it.
"""
from __future__ import annotations

import math
import time

import msgpack
import pytest

from common.keys import Keys
from common.messages import Event, Frame, ResetReply, ResetRequest, VehicleState, VelocityCommand
from services.sim.dynamics import GEAR_HEIGHT_M
from world.scene import make_scene
from tests.conftest import spawn, stop_process

NAMESPACE = "test/sim"
KEYS = Keys(NAMESPACE)
SEED = 10  # circle_h pad on a 10.7 m roof: short descents
PAD = make_scene(SEED).pad
START_ABOVE_M = 15.0  # reset this far above the pad's roof
CMD_TIMEOUT_S = 2.0  # the sim's lock-step wait for a command
READY_S = 40.0  # start-up of the sim (imports JSBSim, OpenCV) on two busy cores
REPLY_S = 20.0  # a first reset builds the city
DESCENT_S = 60.0  # wall-clock bound on a 15 m descent at 3 m/s (about 55 lock-step frames)


def _samples(sub) -> list:
    out = []
    while (s := sub.try_recv()) is not None:
        out.append(s)
    return out


class Link:
    """The test's side of the sim's keys: subscribers, and the calls a controller makes."""

    def __init__(self, session):
        self.session = session
        self.subs = {name: session.declare_subscriber(getattr(KEYS, name)) for name in ("state", "frame", "event")}
        self.cmd = session.declare_publisher(KEYS.cmd)
        self.pending: list[Frame] = []  # frames polled while waiting for an event
        self.states: dict[tuple[str, int], VehicleState] = {}
        self.events: list[Event] = []

    def drain(self) -> None:
        for sub in self.subs.values():
            _samples(sub)
        self.states.clear()
        self.events.clear()
        self.pending = []

    def poll(self) -> list[Frame]:
        """Collect states and events; return the frames that arrived."""
        for s in _samples(self.subs["state"]):
            st = VehicleState.decode(s.payload.to_bytes(), KEYS.state)
            self.states[(st.trial, st.seq)] = st
        for s in _samples(self.subs["event"]):
            self.events.append(Event.decode(s.payload.to_bytes(), KEYS.event))
        kept, self.pending = self.pending, []
        return kept + [Frame.decode(s.payload.to_bytes(), KEYS.frame) for s in _samples(self.subs["frame"])]

    def reset(self, payload: bytes) -> ResetReply:
        replies = [r for r in self.session.get(KEYS.reset, payload=payload, timeout=REPLY_S)]
        oks = [r.ok for r in replies if r.ok is not None]
        assert len(oks) == 1, f"expected one reply from the sim, got {len(replies)} ({len(oks)} ok)"
        return ResetReply.decode(oks[0].payload.to_bytes(), KEYS.reset)

    def wait(self, what, timeout_s: float):
        """Poll until ``what(frames)`` returns something truthy; frames are handed to it."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            result = what(self.poll())
            if result:
                return result
            time.sleep(0.002)
        raise AssertionError(f"timed out after {timeout_s} s; events so far: {[e.kind for e in self.events]}")

    def event(self, kind: str, trial: str, timeout_s: float) -> Event:
        """Wait for an event; frames that arrive meanwhile are kept for the next ``wait``."""
        def found(frames):
            self.pending += frames
            return next((e for e in self.events if e.kind == kind and e.trial == trial), None)
        return self.wait(found, timeout_s)

    def fly(self, trial: str, vz: float, timeout_s: float = DESCENT_S) -> tuple[Event, list[Frame]]:
        """Answer every frame of ``trial`` with a descent command until the trial ends."""
        frames: list[Frame] = []
        end = ("touchdown", "crash", "timeout")

        def step(new):
            for f in new:
                if f.trial == trial:
                    frames.append(f)
                    self.cmd.put(VelocityCommand(seq=f.seq, trial=trial, vz=vz, phase="test").encode())
            return next((e for e in self.events if e.trial == trial and e.kind in end), None)

        return self.wait(step, timeout_s), frames


@pytest.fixture(scope="module")
def sim(router, tmp_path_factory):
    """The sim process (and its log file), once its liveliness token is up."""
    log_path = tmp_path_factory.mktemp("sim") / "sim.log"
    proc = spawn(["-m", "services.sim", "--connect", router, "--namespace", NAMESPACE,
                  "--cmd-timeout-s", str(CMD_TIMEOUT_S)], log_path)
    try:
        yield proc, log_path
    finally:
        stop_process(proc)


@pytest.fixture(scope="module")
def link(sim, client) -> Link:
    proc, log_path = sim
    deadline = time.monotonic() + READY_S
    while not any(r.ok is not None for r in client.liveliness().get(KEYS.alive("sim"), timeout=1.0)):
        assert proc.poll() is None, f"sim exited with {proc.returncode}:\n{log_path.read_text()[-3000:]}"
        assert time.monotonic() < deadline, f"sim not alive after {READY_S} s:\n{log_path.read_text()[-3000:]}"
        time.sleep(0.2)
    return Link(client)


def request(trial: str, **kw) -> ResetRequest:
    base = dict(trial=trial, scene_seed=SEED, x=PAD.x + 1.0, y=PAD.y + 1.0, z=PAD.z + START_ABOVE_M,
                helipad_x=PAD.x, helipad_y=PAD.y)
    return ResetRequest(**(base | kw))


def test_a_reset_then_a_lockstep_descent_ends_in_a_touchdown(sim, link):
    link.drain()
    req = request("descent-1")
    reply = link.reset(req.encode())
    assert reply.ok and reply.trial == "descent-1" and reply.error == ""
    first = link.wait(lambda frames: [f for f in frames if f.trial == "descent-1"], REPLY_S)[0]
    assert first.seq == 0 and (first.width, first.height, first.encoding) == (448, 448, "rgb8")
    assert first.image().shape == (448, 448, 3) and (first.cx, first.cy) == (224.0, 224.0)
    state0 = link.states[("descent-1", 0)]  # published before its frame
    assert (state0.x, state0.y) == pytest.approx((req.x, req.y), abs=0.05)
    assert state0.agl == pytest.approx(START_ABOVE_M, abs=0.05) and not state0.on_ground
    reset_ev = link.event("reset", "descent-1", 5.0)
    assert reset_ev.source == "sim"

    # Frame 0 is still unanswered: answer it and every frame after it.
    link.cmd.put(VelocityCommand(seq=0, trial="descent-1", vz=-3.0).encode())
    end, frames = link.fly("descent-1", vz=-3.0)
    assert end.kind == "touchdown", end
    assert end.z == pytest.approx(PAD.z + GEAR_HEIGHT_M, abs=0.05)  # on the pad's roof
    assert end.error_m == pytest.approx(math.hypot(end.x - PAD.x, end.y - PAD.y), abs=1e-9)
    assert end.error_m == pytest.approx(math.sqrt(2.0), abs=0.2)
    seqs = [f.seq for f in frames]
    assert seqs == list(range(1, len(seqs) + 1)), "lock-step: one frame per command, none skipped"
    assert end.seq == seqs[-1] + 1 and 40 <= len(seqs) <= 80
    assert not [e for e in link.events if e.kind == "cmd_timeout"]
    assert all(("descent-1", s) in link.states for s in seqs)
    assert sim[0].poll() is None


@pytest.mark.parametrize("payload,field", [
    (request("bad", z=-5.0).encode(), "ResetRequest.z"),
    (request("bad", z=PAD.z - 2.0, x=PAD.x, y=PAD.y).encode(), "ResetRequest.z"),  # inside the building
    (request("bad", mode="warp").encode(), "ResetRequest.mode"),
    (msgpack.packb({**msgpack.unpackb(request("bad").encode()), "x": math.nan}), "ResetRequest.x"),
    (b"\x93not a reset", "ResetRequest"),
])
def test_a_bad_reset_is_refused_with_the_field_named(sim, link, payload, field):
    reply = link.reset(payload)
    assert not reply.ok and field in reply.error, reply.error
    assert sim[0].poll() is None


def test_the_sim_keeps_serving_after_bad_input(sim, link):
    """A good reset after refused ones works, garbage and stale commands on
    the command key are dropped, and an unanswered frame times out into a hover."""
    link.drain()
    assert not link.reset(request("bad", mode="warp").encode()).ok
    assert link.reset(request("descent-2").encode()).ok
    first = link.wait(lambda frames: [f for f in frames if f.trial == "descent-2"], REPLY_S)[0]
    assert first.seq == 0
    for garbage in (b"", b"\xff\x00garbage", msgpack.packb([1, 2, 3]),
                    msgpack.packb({**msgpack.unpackb(VelocityCommand(trial="descent-2").encode()), "vz": math.inf}),
                    msgpack.packb({**msgpack.unpackb(VelocityCommand(trial="descent-2").encode()), "v": 99})):
        link.cmd.put(garbage)
    link.cmd.put(VelocityCommand(seq=0, trial="someone-else", vz=3.0).encode())  # another trial's: ignored
    # Nobody answers frame 0: after the command timeout the sim hovers one step and says so.
    timeout = link.event("cmd_timeout", "descent-2", CMD_TIMEOUT_S + 10.0)
    assert timeout.seq == 0
    second = link.wait(lambda frames: [f for f in frames if f.trial == "descent-2"], 10.0)[0]
    assert second.seq == 1
    assert link.states[("descent-2", 1)].z == pytest.approx(PAD.z + START_ABOVE_M, abs=0.3)  # hovered

    link.cmd.put(VelocityCommand(seq=1, trial="descent-2", vz=-3.0).encode())
    end, _ = link.fly("descent-2", vz=-3.0)
    assert end.kind == "touchdown"
    assert sim[0].poll() is None
    log = sim[1].read_text()
    assert f"dropped message on {KEYS.cmd}" in log
    assert "ignored command seq 0 of trial 'someone-else'" in log
