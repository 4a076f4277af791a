"""The sim's benchmark options (ResetRequest schema 3): each changes what it should, and only that."""
from __future__ import annotations

import math

import numpy as np
import pytest

from common.messages import MessageError, ResetRequest, VelocityCommand
from services.sim.core import SimCore, pose_at
from world.scene import SceneConfig, make_scene

PAD = (-80.0, 75.0)
SEED = 4


def fly(core, req, steps, cmd=(0.5, -0.3, -1.0, 0.1)):
    """(states, frames or None) of ``steps`` camera periods under one command."""
    core.reset(req)
    out = []
    for k in range(steps):
        out.append(core.observe())
        if core.advance(VelocityCommand(seq=k, trial=req.trial, vx=cmd[0], vy=cmd[1], vz=cmd[2], yaw_rate=cmd[3])):
            break
    return out


def start(**kw):
    return ResetRequest(trial="bench", x=-78.0, y=73.0, z=70.0, scene_seed=SEED, **kw)


def test_options_at_their_defaults_are_the_old_trial_bit_for_bit():
    a, b = SimCore(), SimCore()
    plain = fly(a, start(), 25)
    same = fly(b, start(frame_drop=0.0, camera_latency_ms=0.0, occlusion=0.0, twin_pad=False, pad_style=""), 25)
    for (sa, fa), (sb, fb) in zip(plain, same):
        assert sa == sb and fa.data == fb.data


def test_frames_are_lost_at_the_asked_rate_and_the_flight_goes_on():
    core = SimCore()
    steps = fly(core, start(frame_drop=0.3, time_limit_s=300.0), 400, cmd=(0.0, 0.0, 0.0, 0.0))
    lost = sum(f is None for _, f in steps)
    n = len(steps)
    sigma = math.sqrt(n * 0.3 * 0.7)
    assert abs(lost - 0.3 * n) < 4 * sigma, f"{lost} of {n} lost, expected about {0.3 * n:.0f}"
    assert core.dropped == lost and [s.seq for s, _ in steps] == list(range(n))  # the sim steps every period
    again = fly(SimCore(), start(frame_drop=0.3, time_limit_s=300.0), 400, cmd=(0.0, 0.0, 0.0, 0.0))
    assert [f is None for _, f in again] == [f is None for _, f in steps]  # the trial fixes which


def test_lockstep_latency_renders_the_pose_of_that_long_ago():
    core = SimCore()
    late = fly(core, start(camera_latency_ms=150.0), 12)
    states = [s for s, _ in late]
    poses = [(s.t, (s.x, s.y, s.z, s.roll, s.pitch, s.yaw)) for s in states]
    k = 8
    want = pose_at(poses[:k + 1], states[k].t - 0.15)
    assert want != poses[k][1]
    ref = SimCore()
    ref.reset(start())
    img = ref.renderer.render(want, ref.weather, np.random.default_rng([SEED, 0]))  # the noise aside:
    got = np.frombuffer(late[k][1].data, np.uint8).reshape(img.shape).astype(int)
    assert np.abs(got - img.astype(int)).mean() < 4.0  # the same view (only sensor noise differs)
    now = ref.renderer.render(poses[k][1], ref.weather, np.random.default_rng([SEED, 0])).astype(int)
    assert np.abs(got - img.astype(int)).mean() < 0.5 * np.abs(got - now).mean()


def test_pose_at_interpolates_angles_the_short_way_round():
    poses = [(0.0, (0, 0, 10, 0, 0, 3.1)), (0.1, (1, 0, 10, 0, 0, -3.1))]
    x, _, _, _, _, yaw = pose_at(poses, 0.05)
    assert x == pytest.approx(0.5) and abs(abs(yaw) - math.pi) < 0.01


def test_a_touchdown_on_the_twin_pad_is_a_decoy_landing():
    twin = make_scene(SEED, PAD, SceneConfig(twin_pad=True)).twin
    core = SimCore()
    req = ResetRequest(trial="twin", x=twin.x, y=twin.y, z=twin.z + 3.0, scene_seed=SEED, twin_pad=True,
                       time_limit_s=30.0)
    core.reset(req)
    events = []
    for k in range(300):
        core.observe()
        events = core.advance(VelocityCommand(seq=k, trial="twin", vz=-0.5))
        if events:
            break
    assert events and events[0].kind == "decoy_landing", events
    assert events[0].error_m == pytest.approx(math.hypot(twin.x - PAD[0], twin.y - PAD[1]), abs=1.0)


@pytest.mark.parametrize("field, value", [("frame_drop", 1.5), ("occlusion", 0.9), ("camera_latency_ms", -1.0),
                                          ("frame_drop", float("nan")), ("pad_style", "banana")])
def test_bad_benchmark_fields_are_refused_naming_the_field(field, value):
    with pytest.raises(MessageError, match=f"ResetRequest.{field}"):
        SimCore().reset(start(**{field: value}))


def test_truth_says_where_the_pad_and_the_twin_are_in_each_frame():
    core = SimCore()
    core.reset(ResetRequest(trial="truth", x=PAD[0], y=PAD[1], z=100.0, scene_seed=SEED, twin_pad=True))
    _, frame = core.observe()
    t = core.truth
    assert (t.seq, t.trial) == (frame.seq, frame.trial)
    u, v, w, h = t.pad_box
    assert abs(u - core.cam.cx) < 3 and abs(v - core.cam.cy) < 3 and w > 4  # straight over it: the centre
    assert len(t.twin_box) == 4 and math.hypot(t.twin_box[0] - u, t.twin_box[1] - v) > 20  # in view, elsewhere
    core.reset(start(twin_pad=False))
    core.observe()
    assert core.truth.twin_box == [] and len(core.truth.pad_box) == 4
    away = SimCore()
    away.reset(ResetRequest(trial="away", x=PAD[0] + 150.0, y=PAD[1], z=30.0, scene_seed=SEED))
    away.observe()
    assert away.truth.pad_box == []  # out of view
    dropped = SimCore()
    steps = fly(dropped, start(frame_drop=1.0), 3)
    assert all(f is None for _, f in steps) and dropped.truth is None  # no frame, no truth
