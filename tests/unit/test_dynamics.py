"""Flight dynamics + autopilot: conventions, tracking, landing, determinism, stability."""
from __future__ import annotations

import dataclasses
import math
import random

import pytest

from common.geometry import tilt_rad
from services.sim.autopilot import Autopilot, AutopilotGains, VehicleParams
from services.sim.dynamics import GEAR_HEIGHT_M, Dynamics, DynamicsConfig, DynamicsState

FRAME_S = 0.1  # one camera frame at 10 Hz
ROOF_M = 15.0
FLOAT_FIELDS = ("x_m", "y_m", "z_m", "vx_mps", "vy_mps", "vz_mps", "roll_rad", "pitch_rad", "yaw_rad", "agl_m")


def flat(x: float, y: float) -> float:
    return 0.0


def rooftop(x: float, y: float) -> float:
    """A 40 m x 40 m roof 15 m high around the origin, street level elsewhere."""
    return ROOF_M if abs(x) < 20.0 and abs(y) < 20.0 else 0.0


def fly(dyn: Dynamics, cmd: tuple[float, float, float, float], seconds: float) -> list[DynamicsState]:
    """States after each frame of ``seconds`` flown on ``cmd``."""
    states = []
    for _ in range(int(round(seconds / FRAME_S))):
        dyn.step(*cmd, FRAME_S)
        states.append(dyn.state())
    return states


def heading_velocity(s: DynamicsState) -> tuple[float, float]:
    """(forward, left) velocity of a state in its level-heading frame, m/s."""
    c, si = math.cos(s.yaw_rad), math.sin(s.yaw_rad)
    return c * s.vx_mps + si * s.vy_mps, -si * s.vx_mps + c * s.vy_mps


def tilt_deg(s: DynamicsState) -> float:
    return math.degrees(tilt_rad(s.roll_rad, s.pitch_rad))


def land(dyn: Dynamics, vz: float, limit_s: float = 60.0) -> str | None:
    result = None
    while result is None and dyn.t < limit_s:
        result = dyn.step(0.0, 0.0, vz, 0.0, FRAME_S)
    return result


@pytest.fixture(scope="module")
def dyn() -> Dynamics:
    return Dynamics()


@pytest.mark.parametrize("yaw", [0.0, 1.2, -2.5, 3.1])
def test_reset_starts_level_hover_at_requested_pose(dyn, yaw):
    dyn.reset(12.0, -7.0, 90.0, yaw, ground_height_fn=rooftop)
    s = dyn.state()
    assert isinstance(s, DynamicsState)
    assert [f.name for f in dataclasses.fields(s)] == [*FLOAT_FIELDS, "on_ground"]
    assert isinstance(s.on_ground, bool) and not s.on_ground
    assert all(isinstance(getattr(s, k), float) for k in FLOAT_FIELDS)
    assert (s.x_m, s.y_m, s.z_m) == pytest.approx((12.0, -7.0, 90.0), abs=1e-6)
    assert s.yaw_rad == pytest.approx(yaw, abs=1e-9)
    assert (s.roll_rad, s.pitch_rad, s.vx_mps, s.vy_mps, s.vz_mps) == pytest.approx((0,) * 5, abs=1e-9)
    assert s.agl_m == pytest.approx(90.0 - ROOF_M, abs=1e-6)
    assert dyn.t == 0.0 and math.isnan(dyn.touchdown_vz)


@pytest.mark.parametrize("physics_hz", [300.0, 250.0])
def test_hover_holds_altitude_30s(physics_hz):
    dyn = Dynamics(DynamicsConfig(physics_hz=physics_hz))
    dyn.reset(0.0, 0.0, 80.0, 0.4, ground_height_fn=flat)
    states = fly(dyn, (0.0, 0.0, 0.0, 0.0), 30.0)
    assert dyn.t == pytest.approx(30.0)
    assert max(abs(s.z_m - 80.0) for s in states) < 0.5
    assert max(math.hypot(s.x_m, s.y_m) for s in states) < 0.1
    assert abs(states[-1].yaw_rad - 0.4) < 0.01


@pytest.mark.parametrize("yaw", [0.0, 0.8, -2.4])
@pytest.mark.parametrize("fwd, left", [(2.0, 0.0), (0.0, 2.0)])
def test_velocity_step_reached_in_3s_without_overshoot(dyn, fwd, left, yaw):
    dyn.reset(0.0, 0.0, 80.0, yaw, ground_height_fn=flat)
    states = fly(dyn, (fwd, left, 0.0, 0.0), 6.0)
    along = [heading_velocity(s)[0 if fwd else 1] for s in states]
    across = [heading_velocity(s)[1 if fwd else 0] for s in states]
    reached = next(i for i, v in enumerate(along) if v >= 0.95 * 2.0)
    assert (reached + 1) * FRAME_S <= 3.0
    assert all(abs(v - 2.0) < 0.1 for v in along[30:])  # stays there after 3 s
    assert max(along) < 1.2 * 2.0
    assert max(abs(v) for v in across) < 0.2
    assert max(abs(s.z_m - 80.0) for s in states) < 0.3


@pytest.mark.parametrize("yaw, cmd, axis, sign", [
    (0.0, (2.0, 0.0, 0.0), "x", +1),          # yaw 0 faces +x (east)
    (math.pi / 2, (2.0, 0.0, 0.0), "y", +1),  # yaw 90 deg faces +y (north)
    (0.0, (0.0, 2.0, 0.0), "y", +1),          # left of east is north
    (math.pi, (0.0, 2.0, 0.0), "y", -1),      # left of west is south
    (0.0, (0.0, 0.0, 1.0), "z", +1),          # vz up
])
def test_world_frame_conventions(dyn, yaw, cmd, axis, sign):
    dyn.reset(0.0, 0.0, 80.0, yaw, ground_height_fn=flat)
    start = dyn.state()
    end = fly(dyn, (*cmd, 0.0), 3.0)[-1]
    moved = {k: getattr(end, f"{k}_m") - getattr(start, f"{k}_m") for k in ("x", "y", "z")}
    assert sign * moved[axis] > 2.0
    assert all(abs(v) < 0.2 for k, v in moved.items() if k != axis)


@pytest.mark.parametrize("rate_sp, raised", [
    ((1.0, 0.0, 0.0), {"AL", "FL"}),   # roll right: lift the left side
    ((0.0, 1.0, 0.0), {"FR", "FL"}),   # pitch up: lift the front
    ((0.0, 0.0, 1.0), {"FR", "AL"}),   # nose right: speed up the sense +1 props
])
def test_mixer_raises_the_right_motors(rate_sp, raised):
    ap = Autopilot(AutopilotGains(), VehicleParams(), math.radians(25.0), 0.01, 1.0 / 300.0)
    ap.rate_sp = rate_sp
    u = dict(zip(("FR", "AL", "FL", "AR"), ap.update_rate(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)))
    hover = ap.hover_throttle()
    assert all(u[m] > hover for m in raised)
    assert all(u[m] < hover for m in set(u) - raised)


def test_attitude_signs_when_accelerating(dyn):
    dyn.reset(0.0, 0.0, 80.0, 0.0, ground_height_fn=flat)
    assert fly(dyn, (3.0, 0.0, 0.0, 0.0), 0.5)[-1].pitch_rad < -0.1  # forward: nose down
    dyn.reset(0.0, 0.0, 80.0, 0.0, ground_height_fn=flat)
    assert fly(dyn, (0.0, 3.0, 0.0, 0.0), 0.5)[-1].roll_rad < -0.1  # left: left wing down


@pytest.mark.parametrize("rate", [0.5, -0.5])
def test_yaw_rate_turns_ccw_positive(dyn, rate):
    dyn.reset(0.0, 0.0, 80.0, 0.3, ground_height_fn=flat)
    end = fly(dyn, (0.0, 0.0, 0.0, rate), 2.0)[-1]
    assert end.yaw_rad - 0.3 == pytest.approx(2.0 * rate, abs=0.15)
    assert abs(end.z_m - 80.0) < 0.1


def test_descent_touches_down_on_rooftop(dyn):
    dyn.reset(0.0, 0.0, 40.0, 0.3, ground_height_fn=rooftop)
    assert land(dyn, -1.0) == "touchdown"
    assert dyn.touchdown_vz == pytest.approx(-1.0, abs=0.1)
    s = dyn.state()
    assert s.on_ground
    assert s.agl_m == pytest.approx(GEAR_HEIGHT_M, abs=0.02)
    assert s.z_m == pytest.approx(ROOF_M + GEAR_HEIGHT_M, abs=0.02)
    assert tilt_deg(s) < 2.0


def test_no_integration_after_contact(dyn):
    dyn.reset(0.0, 0.0, 20.0, 0.0, ground_height_fn=rooftop)
    assert land(dyn, -1.5) == "touchdown"
    t, s = dyn.t, dyn.state()
    assert dyn.step(2.0, 0.0, 1.0, 0.0, 1.0) is None
    assert dyn.t == t and dyn.state() == s


def test_fast_descent_crashes(dyn):
    dyn.reset(0.0, 0.0, 60.0, 0.0, ground_height_fn=rooftop)
    assert land(dyn, -6.0) == "crash"
    assert dyn.touchdown_vz == pytest.approx(-6.0, abs=0.5)
    assert dyn.state().on_ground


def test_flying_into_roof_edge_crashes(dyn):
    dyn.reset(-30.0, 0.0, 12.0, 0.0, ground_height_fn=rooftop)  # below roof level, street under
    result = None
    while result is None and dyn.t < 20.0:
        result = dyn.step(3.0, 0.0, 0.0, 0.0, FRAME_S)
    assert result == "crash"
    assert dyn.state().x_m == pytest.approx(-20.0, abs=0.2)


def _trajectory(dyn: Dynamics, seed: int) -> list[tuple]:
    dyn.reset(3.0, 4.0, 60.0, 0.4, ground_height_fn=rooftop, wind_mps=6.0,
              wind_dir_deg=200.0, gust_mps=1.5, seed=seed)
    out = []
    for k in range(100):
        dyn.step(math.sin(k / 10), 0.5, -0.3, 0.2 * math.cos(k / 7), FRAME_S)
        out.append(dataclasses.astuple(dyn.state()))
    return out


def test_same_inputs_give_bitwise_identical_runs():
    first, second = Dynamics(), Dynamics()
    reference = _trajectory(first, seed=5)
    assert _trajectory(second, seed=5) == reference   # another instance
    _trajectory(first, seed=9)
    assert _trajectory(first, seed=5) == reference    # the same instance, reused
    assert _trajectory(first, seed=6) != reference    # the seed drives the turbulence


@pytest.mark.parametrize("wind, gust, max_drift_m", [(8.0, 0.0, 1.5), (8.0, 1.0, 3.0)])
def test_zero_command_holds_position_in_wind(dyn, wind, gust, max_drift_m):
    dyn.reset(0.0, 0.0, 80.0, 0.0, ground_height_fn=flat, wind_mps=wind,
              wind_dir_deg=30.0, gust_mps=gust, seed=3)
    states = fly(dyn, (0.0, 0.0, 0.0, 0.0), 30.0)
    assert max(math.hypot(s.x_m, s.y_m) for s in states) < max_drift_m
    assert max(abs(s.z_m - 80.0) for s in states) < 1.0
    late = states[-50:]
    assert sum(math.hypot(s.vx_mps, s.vy_mps) for s in late) / len(late) < 0.1


def test_wind_pushes_downwind_before_the_integrator_catches_up(dyn):
    dyn.reset(0.0, 0.0, 80.0, 0.0, ground_height_fn=flat, wind_mps=10.0, wind_dir_deg=90.0)
    s = fly(dyn, (0.0, 0.0, 0.0, 0.0), 1.0)[-1]
    assert s.y_m > 0.05 and abs(s.x_m) < 0.02  # blows towards +y (north)


def test_strongest_benchmark_wind_saturates_the_autopilot_without_divergence(dyn):
    """12 m/s with 2 m/s gusts (the benchmark's hardest wind): flying 12 m/s into it and then
    downwind, the autopilot leans to its limit and no further, holds altitude, and stays finite."""
    dyn.reset(0.0, 0.0, 80.0, 0.0, ground_height_fn=flat, wind_mps=12.0, wind_dir_deg=30.0, gust_mps=2.0, seed=3)
    hold = fly(dyn, (0.0, 0.0, 0.0, 0.0), 30.0)
    assert max(math.hypot(s.x_m, s.y_m) for s in hold) < 6.0  # blown off a few metres, then held
    assert max(abs(s.z_m - 80.0) for s in hold) < 2.5
    dyn.reset(0.0, 0.0, 80.0, 0.0, ground_height_fn=flat, wind_mps=12.0, wind_dir_deg=180.0,
              gust_mps=2.0, seed=4)
    states = fly(dyn, (12.0, 0.0, 0.0, 0.0), 15.0) + fly(dyn, (-12.0, 0.0, 0.0, 0.0), 15.0)
    for s in hold + states:
        assert all(math.isfinite(getattr(s, k)) for k in FLOAT_FIELDS)
    assert max(tilt_deg(s) for s in hold + states) < 25.0 + 3.0
    assert max(abs(s.z_m - 80.0) for s in states) < 4.0  # at full tilt thrust is short: it sags, and recovers
    assert max(math.hypot(s.vx_mps, s.vy_mps) for s in states) < 12.0 + 1.5
    late_up, late_down = states[len(states) // 2 - 20:len(states) // 2], states[-20:]
    assert sum(s.vx_mps for s in late_up) / 20 > 8.0      # it makes way against the wind
    assert sum(s.vx_mps for s in late_down) / 20 < -8.0   # and turns back


def test_tilt_limit_holds_on_large_commands(dyn):
    dyn.reset(0.0, 0.0, 80.0, 0.3, ground_height_fn=flat)
    states = fly(dyn, (12.0, -5.0, 0.0, 0.0), 8.0) + fly(dyn, (-12.0, 5.0, 0.0, 1.5), 4.0)
    assert max(tilt_deg(s) for s in states) < 25.0 + 3.0
    assert max(abs(s.z_m - 80.0) for s in states) < 1.0
    # 13 m/s asked, the autopilot's 12 m/s speed clip holds
    assert math.hypot(states[79].vx_mps, states[79].vy_mps) == pytest.approx(12.0, abs=0.3)


def test_random_commands_in_turbulence_stay_stable(dyn):
    rng = random.Random(1)
    for trial in range(2):
        dyn.reset(0.0, 0.0, 100.0, rng.uniform(-3, 3), ground_height_fn=flat,
                  wind_mps=rng.uniform(0, 12), wind_dir_deg=rng.uniform(0, 360),
                  gust_mps=rng.uniform(0, 3), seed=trial)
        for _ in range(30):
            cmd = (rng.uniform(-10, 10), rng.uniform(-10, 10), rng.uniform(-2, 2),
                   rng.uniform(-2, 2))
            for s in fly(dyn, cmd, 1.0):
                assert all(math.isfinite(getattr(s, k)) for k in FLOAT_FIELDS)
                assert tilt_deg(s) < 35.0
                assert not s.on_ground


def test_rejects_bad_arguments(dyn):
    with pytest.raises(ValueError):
        dyn.reset(0.0, 0.0, 10.0, 0.0, ground_height_fn=rooftop)  # inside the building
    with pytest.raises(ValueError):
        Dynamics(DynamicsConfig(physics_hz=100.0))
    dyn.reset(0.0, 0.0, 80.0, 0.0, ground_height_fn=flat)
    with pytest.raises(ValueError):
        dyn.step(0.0, 0.0, 0.0, 0.0, 0.0)



@pytest.mark.parametrize("cfg", [dict(physics_hz=math.nan), dict(physics_hz=math.inf), dict(physics_hz=0.0),
                                 dict(outer_hz=0.0), dict(outer_hz=math.nan), dict(outer_hz=-math.inf)])
def test_rejects_bad_rates_before_using_them(cfg):
    with pytest.raises(ValueError, match="physics_hz" if "physics_hz" in cfg else "outer_hz"):
        Dynamics(DynamicsConfig(**cfg))


def test_construction_loads_no_jsbsim_and_state_needs_a_reset(monkeypatch):
    def no_load(dt_s):
        raise AssertionError("JSBSim loaded before the first reset")

    monkeypatch.setattr("services.sim.dynamics._load_fdm", no_load)
    dyn = Dynamics()
    with pytest.raises(RuntimeError, match="before the first reset"):
        dyn.state()
