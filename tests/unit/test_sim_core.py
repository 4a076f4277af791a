"""SimCore without Zenoh: determinism, refused resets, and how trials end."""
from __future__ import annotations

import hashlib
import math

import msgpack
import pytest

from common.messages import Event, MessageError, ResetRequest, VelocityCommand
from services.sim.core import SimCore
from services.sim.dynamics import GEAR_HEIGHT_M
from world.scene import make_scene

SEED = 4  # circle_h pad on a 15.5 m roof
PAD = make_scene(SEED).pad
KEY = "test/core/sim/reset"


def request(**kw) -> ResetRequest:
    base = dict(trial="t1", scene_seed=SEED, x=PAD.x + 3.0, y=PAD.y - 2.0, z=PAD.z + 40.0, yaw=0.4)
    return ResetRequest(**(base | kw))


def scripted(seq: int, trial: str) -> VelocityCommand:
    """A wandering descent: every axis and the yaw rate change over time."""
    return VelocityCommand(seq=seq, trial=trial, vx=0.8 * math.sin(seq / 7.0), vy=0.6 * math.cos(seq / 5.0),
                           vz=-1.0 + 0.5 * math.sin(seq / 11.0), yaw_rate=0.1 * math.sin(seq / 9.0), phase="test")


def lockstep(core: SimCore, req: ResetRequest, steps: int) -> list[tuple]:
    """Reset, then ``steps`` times observe and advance: (state, frame digest, events) per step."""
    core.reset(req)
    out = []
    for _ in range(steps):
        st, frame = core.observe()
        assert st.seq == frame.seq == core.seq and st.trial == frame.trial == req.trial
        events = core.advance(scripted(st.seq, req.trial))
        out.append((st, hashlib.sha256(frame.data).hexdigest(), events))
    return out


def reset_from_payload(core: SimCore, payload: bytes) -> None:
    """What the service does with a reset query: decode, then reset."""
    core.reset(ResetRequest.decode(payload, KEY), KEY)


def fly_until_end(core: SimCore, vz: float, max_steps: int = 2000) -> list[Event]:
    for _ in range(max_steps):
        events = core.advance(VelocityCommand(seq=core.seq, trial=core.req.trial, vz=vz))
        if events:
            return events
    raise AssertionError(f"no event after {max_steps} steps")


@pytest.fixture(scope="module")
def core() -> SimCore:
    return SimCore()


# ----------------------------------------------------------------- determinism


def test_one_seed_and_one_script_give_identical_runs():
    """Two cores, and one core again after another trial, fly the same 50 steps
    in wind and turbulence: identical states and identical frames."""
    req = request(wind_mps=5.0, wind_dir_deg=30.0, gust_mps=1.0, weather="noise")
    a, b = SimCore(), SimCore()
    run_a = lockstep(a, req, 50)
    run_b = lockstep(b, req, 50)
    lockstep(a, request(trial="other", gust_mps=2.0), 5)
    run_a2 = lockstep(a, req, 50)
    for step, (sa, sb, sa2) in enumerate(zip(run_a, run_b, run_a2)):
        assert sa[0] == sb[0] == sa2[0], f"state differs at step {step}"
        assert sa[1] == sb[1] == sa2[1], f"frame differs at step {step}"
        assert sa[2] == sb[2] == sa2[2] == []
    moved = run_a[-1][0]
    assert moved.z < req.z - 2.0 and len({s[1] for s in run_a}) == 50  # it flew, and every frame is new
    # The turbulence is live: without it the same script flies elsewhere.
    calm = lockstep(b, request(wind_mps=5.0, wind_dir_deg=30.0, weather="noise"), 50)
    assert calm[-1][0] != moved


def test_trial_id_changes_the_noise_not_the_flight():
    a = lockstep(SimCore(), request(trial="a", weather="noise"), 3)
    b = lockstep(SimCore(), request(trial="b", weather="noise"), 3)
    assert [(s.x, s.y, s.z) for s, _, _ in a] == [(s.x, s.y, s.z) for s, _, _ in b]
    assert a[0][1] != b[0][1]


# ----------------------------------------------------------------- refused resets


def _payload(**fields) -> bytes:
    d = msgpack.unpackb(request(trial="bad").encode(), raw=False) | fields
    return msgpack.packb(d, use_bin_type=True)


BAD_RESETS = [
    (dict(x=PAD.x, y=PAD.y, z=PAD.z - 1.0), "ResetRequest.z"),  # inside the pad's building
    (dict(x=PAD.x, y=PAD.y, z=PAD.z + 0.5), "ResetRequest.z"),  # on the roof
    (dict(z=-5.0), "ResetRequest.z"),
    (dict(z=math.nan), "ResetRequest.z"),
    (dict(x=math.inf), "ResetRequest.x"),
    (dict(wind_mps=math.nan), "ResetRequest.wind_mps"),
    (dict(mode="warp"), "ResetRequest.mode"),
    (dict(weather="fog"), "ResetRequest.weather"),
    (dict(x=1e6), "ResetRequest.x"),
    (dict(scene_seed=-1), "ResetRequest.scene_seed"),
    (dict(trial=""), "ResetRequest.trial"),
    (dict(time_limit_s=0.0), "ResetRequest.time_limit_s"),
    (dict(camera_hz="10"), "ResetRequest.camera_hz"),
]


def test_a_bad_reset_names_the_field_and_leaves_the_trial_running():
    """Each refused reset raises MessageError naming the field; the running trial
    goes on exactly as an undisturbed one does."""
    req = request(wind_mps=3.0, gust_mps=0.5)
    core, reference = SimCore(), SimCore()
    first = lockstep(core, req, 5)
    ref = lockstep(reference, req, 10)
    before = core.state()
    for fields, name in BAD_RESETS:
        with pytest.raises(MessageError) as e:
            reset_from_payload(core, _payload(**fields))
        assert str(e.value).startswith(f"{KEY}: ") and name in str(e.value), (fields, str(e.value))
        assert core.req is req and core.seq == 5 and not core.done
        assert core.state() == before
    for step in range(5, 10):
        st, frame = core.observe()
        assert st == ref[step][0] and hashlib.sha256(frame.data).hexdigest() == ref[step][1]
        core.advance(scripted(st.seq, req.trial))
    assert [s for s, _, _ in first] == [s for s, _, _ in ref[:5]]


@pytest.mark.parametrize("fields,name", [
    (dict(mode="warp"), "ResetRequest.mode"),
    (dict(weather="fog"), "ResetRequest.weather"),
    (dict(z=math.nan), "ResetRequest.z"),
    (dict(helipad_x=math.inf), "ResetRequest.helipad_x"),
    (dict(camera_hz=0.0), "ResetRequest.camera_hz"),
])
def test_a_request_built_in_code_is_checked_too(core, fields, name):
    """reset() takes ResetRequest objects, not only decoded ones (a harness
    can build them), and must refuse the same bad values."""
    core.reset(request(trial="ok"))
    with pytest.raises(MessageError, match=rf"^reset: {name}"):
        core.reset(request(**fields))
    assert core.req.trial == "ok" and core.req.mode == "lockstep"


# ----------------------------------------------------------------- episode ends


def test_a_descent_onto_the_roof_ends_in_a_touchdown_with_the_pad_error(core):
    req = request(trial="land", x=PAD.x + 2.0, y=PAD.y - 1.5, z=PAD.z + 30.0, yaw=0.0)
    core.reset(req)
    assert core.observe()[0].agl == pytest.approx(30.0, abs=0.01)
    (event,) = fly_until_end(core, vz=-2.0)
    st = core.state()
    assert event.kind == "touchdown" and event.source == "sim" and event.trial == "land"
    assert event.error_m == pytest.approx(math.hypot(event.x - req.helipad_x, event.y - req.helipad_y), abs=1e-9)
    assert event.error_m == pytest.approx(2.5, abs=0.15)  # it came straight down
    assert (event.x, event.y, event.z) == pytest.approx((st.x, st.y, st.z))
    assert event.z == pytest.approx(PAD.z + GEAR_HEIGHT_M, abs=0.05)  # on the roof, not the street
    assert event.vz == pytest.approx(-2.0, abs=0.3) and event.seq == core.seq
    assert event.t == pytest.approx(15.0, abs=1.5) and st.on_ground
    assert core.done and core.advance(VelocityCommand(seq=core.seq, trial="land", vz=-2.0)) == []


def test_a_fast_descent_is_a_crash(core):
    core.reset(request(trial="fast", x=PAD.x, y=PAD.y, z=PAD.z + 20.0))
    (event,) = fly_until_end(core, vz=-6.0)
    assert event.kind == "crash" and event.vz < -3.0 and event.error_m == pytest.approx(0.0, abs=0.3)


def test_the_time_limit_ends_in_a_timeout(core):
    req = request(trial="slow", time_limit_s=3.0)
    core.reset(req)
    events = []
    for _ in range(29):
        assert core.advance(None) == []  # no command: hover
    events = core.advance(None)
    assert [e.kind for e in events] == ["timeout"]
    (event,) = events
    assert event.seq == 30 and event.t == pytest.approx(3.0) and event.trial == "slow"
    assert event.z == pytest.approx(req.z, abs=0.3)
    assert event.error_m == pytest.approx(math.hypot(event.x - req.helipad_x, event.y - req.helipad_y))
    assert core.done and core.advance(None) == []
    core.reset(request(trial="again"))  # a new trial after the end
    assert not core.done and core.seq == 0 and core.reset_event().kind == "reset"
