"""Controller core: axis mapping, gain scheduling, descent law, clipping, every
state transition, target loss, retries, safety limits, resets, and the
command line. Pure core: no Zenoh."""
from __future__ import annotations

import dataclasses
import math

import pytest

from common.messages import Event, Target, VehicleState
from services.controller.__main__ import config_from, parse_args
from services.controller.core import (ABORT, ACQUIRE, ALIGN, DESCEND, FINAL, LOST, Controller,
                                      ControllerConfig)

DT = 0.1  # one camera frame, s


def target(u=224.0, v=224.0, w=40.0, h=40.0, seq=0, t=0.0, trial="", valid=True, sigma=0.0,
           unseen=False) -> Target:
    if not valid or unseen:
        return Target(seq=seq, t=t, trial=trial, unseen=unseen)
    return Target(seq=seq, t=t, trial=trial, expert="far", raw_box=[u, v, w, h], box=[u, v, w, h],
                  conf=0.9, valid=True, sigma_px=sigma)


class Run:
    """Feeds a Controller one target per frame with advancing time."""

    def __init__(self, cfg: ControllerConfig = ControllerConfig(), trial: str = ""):
        self.c = Controller(cfg)
        self.seq = 0
        self.trial = trial
        self.events: list[Event] = []

    @property
    def t(self) -> float:
        return self.seq * DT

    def step(self, state: VehicleState | None = None, valid=True, **box):
        tg = target(seq=self.seq, t=self.t, trial=self.trial, valid=valid, **box)
        cmd, events = self.c.update(tg, state, self.t)
        self.events += events
        assert cmd.seq == tg.seq and cmd.trial == tg.trial and cmd.t == tg.t
        assert cmd.phase == self.c.state
        self.seq += 1
        return cmd

    def steps(self, n: int, **kw):
        return [self.step(**kw) for _ in range(n)]

    def to_align(self, **box):
        self.steps(ControllerConfig().acquire_frames, **box)
        assert self.c.state == ALIGN

    def to_descend(self, **box):
        self.to_align(**box)
        self.steps(ControllerConfig().align_frames, **box)
        assert self.c.state == DESCEND


# -- axis mapping and gains -----------------------------------------------------------


@pytest.mark.parametrize("box,sign_vx,sign_vy", [
    (dict(u=300.0), 0, -1),   # pad right of centre -> go right (vy < 0)
    (dict(u=150.0), 0, +1),   # pad left -> go left (vy > 0)
    (dict(v=150.0), +1, 0),   # pad above centre (ahead) -> go forward (vx > 0)
    (dict(v=300.0), -1, 0),   # pad below centre (behind) -> go back (vx < 0)
])
def test_image_axes_map_to_vehicle_axes(box, sign_vx, sign_vy):
    r = Run()
    r.to_align(**box)
    cmd = r.step(**box)
    for value, sign in ((cmd.vx, sign_vx), (cmd.vy, sign_vy)):
        if sign == 0:
            assert value == pytest.approx(0.0, abs=1e-9)
        else:
            assert math.copysign(1.0, value) == sign and abs(value) > 0.05
    assert cmd.yaw_rate == 0.0 and cmd.vz == 0.0  # ALIGN: lateral only


def test_lateral_error_is_normalised_by_the_box_size():
    cfg = ControllerConfig(ki_lat_mps_s=0.0)
    c = Controller(cfg)
    # The same offset in pad widths at two heights (box 200 px and 400 px) gives the same speed.
    assert c.lateral_gain(200.0) * 60.0 == pytest.approx(c.lateral_gain(400.0) * 120.0)
    assert c.lateral_gain(400.0) * 120.0 == pytest.approx(cfg.kp_lat_mps * 0.3)
    # High up (small box) the per-pixel gain is capped for the body-fixed camera's tilt loop.
    assert c.lateral_gain(10.0) == cfg.kpx_max_mps_per_px


def test_lateral_velocity_is_clipped():
    r = Run(ControllerConfig(max_lateral_mps=3.0))
    r.to_align(u=440.0, v=5.0, w=100.0, h=100.0)
    for _ in range(30):
        cmd = r.step(u=440.0, v=5.0, w=100.0, h=100.0)
        assert math.hypot(cmd.vx, cmd.vy) <= 3.0 + 1e-9
    assert math.hypot(cmd.vx, cmd.vy) == pytest.approx(3.0)


def test_integral_term_removes_a_steady_offset_and_is_bounded():
    cfg = ControllerConfig(ki_lat_mps_s=0.08)
    r = Run(cfg)
    r.to_align(u=236.0, w=100.0, h=100.0)
    first = r.step(u=236.0, w=100.0, h=100.0).vy
    later = r.steps(600, u=236.0, w=100.0, h=100.0)[-1].vy
    assert later < first < 0
    assert later >= first - cfg.int_lat_max_mps - 1e-9


# -- descent law --------------------------------------------------------------------------


def test_descent_is_faster_when_the_box_is_small():
    c = Controller()
    rates = [c.descent_rate(a) for a in (400.0, 2500.0, 10000.0, 30000.0, 40000.0)]
    assert all(a > b for a, b in zip(rates, rates[1:]))
    assert rates[0] == ControllerConfig().max_descent_mps       # clipped at 4 m/s
    assert rates[-1] == ControllerConfig().descent_min_mps      # A = A_ref
    # sqrt(A_ref/A) is height/height_ref: doubling the height adds descent_gain
    cfg = ControllerConfig()
    assert c.descent_rate(cfg.a_ref_px2 / 4) - c.descent_rate(cfg.a_ref_px2) == pytest.approx(cfg.descent_gain_mps)


def test_descend_commands_scale_with_box_size_and_are_clipped():
    small, large = Run(), Run()
    small.to_descend(w=20.0, h=20.0)
    large.to_descend(w=150.0, h=150.0)
    vz_small = small.step(w=20.0, h=20.0).vz
    vz_large = large.step(w=150.0, h=150.0).vz
    assert vz_small < vz_large < 0
    assert vz_small >= -ControllerConfig().max_descent_mps


# -- state machine ----------------------------------------------------------------------------


def test_acquire_align_descend_final():
    cfg = ControllerConfig()
    r = Run(cfg)
    assert r.step(valid=False).vz == 0.0 and r.c.state == ACQUIRE
    cmds = r.steps(cfg.acquire_frames, u=300.0)
    assert all(c.vx == c.vy == c.vz == 0.0 for c in cmds)      # ACQUIRE hovers
    assert r.c.state == ALIGN
    # off-centre: stays in ALIGN, no vertical motion
    assert all(c.vz == 0.0 for c in r.steps(20, u=300.0)) and r.c.state == ALIGN
    # centred for align_frames frames -> DESCEND
    r.steps(cfg.align_frames, u=226.0)
    assert r.c.state == DESCEND
    assert r.step(u=226.0).vz < -1.0
    # the box reaches A_ref -> FINAL with the slow constant descent
    side = math.sqrt(cfg.a_ref_px2) + 1.0
    cmd = r.step(u=226.0, w=side, h=side)
    assert r.c.state == FINAL and cmd.vz == -cfg.final_descent_mps
    assert [(a, b) for _, a, b in r.c.transitions] == [(ACQUIRE, ALIGN), (ALIGN, DESCEND), (DESCEND, FINAL)]
    assert r.events == []


def test_an_uncertain_box_slows_the_descent_and_a_very_uncertain_one_holds_height():
    cfg = ControllerConfig()
    r = Run(cfg)
    r.to_descend(w=100.0, h=100.0)
    sure = r.step(w=100.0, h=100.0, sigma=0.05 * 100.0).vz   # r = 0.05: as boxes on the pad are
    unknown = r.step(w=100.0, h=100.0).vz                     # no sigma sent: not slowed
    half = r.step(w=100.0, h=100.0, sigma=(cfg.sigma_slow_rel + cfg.sigma_stop_rel) / 2 * 100.0).vz
    held = r.step(w=100.0, h=100.0, sigma=0.3 * 100.0).vz
    full = -r.c.descent_rate(100.0 ** 2)
    assert sure == unknown == pytest.approx(full) and half == pytest.approx(full / 2) and held == 0.0
    assert r.c.state == DESCEND  # it waits for a surer box; it does not realign
    with pytest.raises(ValueError, match="sigma_slow_rel"):
        ControllerConfig(sigma_slow_rel=0.3, sigma_stop_rel=0.2)


def test_descend_only_while_aligned_otherwise_realign():
    cfg = ControllerConfig()
    r = Run(cfg)
    r.to_descend(w=150.0, h=150.0)
    # error between align_tol and realign_tol: descent fades but continues
    mid = 224.0 + 0.45 * 150.0
    vz_mid = r.step(u=mid, w=150.0, h=150.0).vz
    assert -r.c.descent_rate(150.0 ** 2) < vz_mid < 0.0
    # beyond realign_tol: stop descending, back to ALIGN
    cmd = r.step(u=224.0 + 0.8 * 150.0, w=150.0, h=150.0)
    assert r.c.state == ALIGN and cmd.vz == 0.0 and cmd.vy < 0.0


def test_a_small_far_pad_descends_while_a_few_pad_widths_off_but_not_when_far_off_in_the_frame():
    cfg = ControllerConfig()
    floor = cfg.align_floor_frac * 448.0
    r = Run(cfg)
    r.to_descend(w=20.0, h=20.0)
    # a whole pad width off, but only 20 px: inside the cone, full descent
    assert r.step(u=224.0 + 20.0, w=20.0, h=20.0).vz == pytest.approx(-r.c.descent_rate(400.0))
    # far off in the frame (well beyond realign_tol x the floor): back to ALIGN
    cmd = r.step(u=224.0 + 0.8 * floor, w=20.0, h=20.0)
    assert r.c.state == ALIGN and cmd.vz == 0.0


def test_final_continues_lateral_correction_and_holds_it_decaying_when_the_pad_overflows():
    cfg = ControllerConfig()
    r = Run(cfg)
    big = math.sqrt(cfg.a_ref_px2) + 10.0
    r.to_descend(w=big, h=big)
    r.step(w=big, h=big)
    assert r.c.state == FINAL
    cmd = r.step(u=250.0, w=230.0, h=230.0)  # pad right, half the frame: still trusted
    assert cmd.vy < 0 and cmd.vz == -cfg.final_descent_mps
    held = cmd.vy
    # A box past final_trust_frac of the frame is a clipped close-up: ignored, descend blind.
    blind = r.step(u=400.0, w=400.0, h=400.0)
    assert r.c.state == FINAL and held < blind.vy < 0 and blind.vz == -cfg.final_descent_mps
    lost = r.steps(100, valid=False)        # 10 s: the pad overflows the frame
    assert r.c.state == FINAL and all(c.vz == -cfg.final_descent_mps for c in lost)
    assert held < lost[0].vy < 0 and abs(lost[-1].vy) < 0.01 * abs(held)
    assert all(abs(a.vy) >= abs(b.vy) for a, b in zip(lost, lost[1:]))


def test_blind_final_steers_onto_where_trusted_boxes_put_the_pad_not_the_wind():
    cfg = ControllerConfig()
    c = Controller(cfg)
    big = math.sqrt(cfg.a_ref_px2) + 10.0

    def step(k, state, **box):
        tg = target(seq=k, t=k * DT, **box)
        tg.fx, tg.fy, tg.cx, tg.cy = 300.0, 300.0, 224.0, 224.0
        return c.update(tg, state, k * DT)[0]

    over_pad = VehicleState(x=10.0, y=20.0, z=16.0, agl=6.0, yaw=0.4)
    k = 0
    while c.state != FINAL:  # the pad straight below, in the frame's centre
        step(k, over_pad, w=big, h=big)
        k += 1
    assert c.fix.xy == pytest.approx((10.0, 20.0))
    # The pad overflows the frame, and a gust has carried the vehicle 1 m east and 0.5 m south.
    drifted = VehicleState(x=11.0, y=19.5, z=15.0, agl=5.0, yaw=0.4)
    cmd = step(k, drifted, w=400.0, h=400.0)
    east, north = -cfg.final_hold_gain_per_s * 1.0, cfg.final_hold_gain_per_s * 0.5  # back onto the fix
    cy, sy = math.cos(0.4), math.sin(0.4)
    assert (cmd.vx, cmd.vy) == pytest.approx((cy * east + sy * north, -sy * east + cy * north))
    assert cmd.vz == -cfg.final_descent_mps and c.state == FINAL
    after = step(k + 1, over_pad, valid=False)  # back over the fix: nothing left to correct
    assert (after.vx, after.vy) == pytest.approx((0.0, 0.0), abs=1e-9)


def test_a_tilted_camera_gives_the_same_pad_fix():
    level, tilted = Controller(), Controller()
    for c, roll in ((level, 0.0), (tilted, 0.1)):
        tg = target(u=224.0 + 300.0 * math.tan(roll), w=60.0, h=60.0)  # rolled right: the pad seems to the right
        tg.fx, tg.fy, tg.cx, tg.cy = 300.0, 300.0, 224.0, 224.0
        c.update(tg, VehicleState(x=1.0, y=2.0, z=30.0, agl=30.0, roll=roll), 0.0)
    assert tilted.fix.xy == pytest.approx(level.fix.xy, abs=1e-9) and level.fix.xy == pytest.approx((1.0, 2.0))


def test_without_intrinsics_or_with_gain_zero_blind_final_lets_the_last_command_decay():
    for cfg, with_fx in ((ControllerConfig(), False), (ControllerConfig(final_hold_gain_per_s=0.0), True)):
        c = Controller(cfg)
        big = math.sqrt(cfg.a_ref_px2) + 10.0
        state = VehicleState(x=0.0, y=0.0, z=10.0, agl=6.0)
        k = 0
        while c.state != FINAL or k < 20:
            tg = target(seq=k, t=k * DT, u=250.0, w=big, h=big)
            if with_fx:
                tg.fx, tg.fy, tg.cx, tg.cy = 300.0, 300.0, 224.0, 224.0
            held = c.update(tg, state, k * DT)[0]
            k += 1
        blind = [c.update(target(seq=k + i, t=(k + i) * DT, valid=False), state, (k + i) * DT)[0] for i in range(5)]
        assert held.vy < 0 and all(held.vy < b.vy < 0 for b in blind)  # decaying toward 0, never reversed


def test_final_goes_lost_if_the_target_vanishes_while_still_small():
    cfg = ControllerConfig(a_ref_px2=10000.0)
    r = Run(cfg)
    r.to_descend(w=101.0, h=101.0)
    r.step(w=101.0, h=101.0)
    assert r.c.state == FINAL
    r.steps(int(cfg.t_lost_s / DT) + 2, valid=False)
    assert r.c.state == LOST and [e.kind for e in r.events] == ["lost"]


def test_lost_hover_then_climb_then_reacquire():
    cfg = ControllerConfig()
    r = Run(cfg, trial="T")
    r.to_align()
    gap = r.steps(int(cfg.t_lost_s / DT) + 1, valid=False)
    assert all(c.vz == 0.0 for c in gap)
    assert r.c.state == LOST
    (ev,) = r.events
    assert ev.kind == "lost" and ev.source == "controller" and ev.trial == "T"
    hover = r.steps(int(cfg.lost_hover_s / DT) - 1, valid=False)
    assert all(c.vz == 0.0 and c.vx == 0.0 and c.vy == 0.0 for c in hover)
    climb = r.steps(10, valid=False)[-1]
    assert climb.vz == cfg.lost_climb_mps
    r.steps(cfg.acquire_frames)
    assert r.c.state == ALIGN
    assert r.c.retries == 1


def test_abort_after_max_retries():
    cfg = ControllerConfig(max_retries=2)
    r = Run(cfg)
    r.to_align()
    for _ in range(cfg.max_retries):
        r.steps(int(cfg.t_lost_s / DT) + 2, valid=False)
        assert r.c.state == LOST
        r.steps(cfg.acquire_frames)
        assert r.c.state == ALIGN
    r.steps(int(cfg.t_lost_s / DT) + 2, valid=False)
    assert r.c.state == ABORT
    assert [e.kind for e in r.events] == ["lost", "lost", "abort"]
    cmds = r.steps(50)  # ABORT is terminal: hover even with a target
    assert r.c.state == ABORT and all(c.vx == c.vy == c.vz == 0.0 for c in cmds)


def test_abort_when_a_lost_episode_times_out():
    cfg = ControllerConfig()
    r = Run(cfg)
    r.to_align()
    r.steps(int((cfg.t_lost_s + cfg.lost_timeout_s) / DT) + 5, valid=False)
    assert r.c.state == ABORT and [e.kind for e in r.events] == ["lost", "abort"]


def test_acquire_timeout_goes_lost():
    cfg = ControllerConfig()
    r = Run(cfg)
    r.steps(int(cfg.acquire_timeout_s / DT) + 2, valid=False)
    assert r.c.state == LOST and [e.kind for e in r.events] == ["lost"]


@pytest.mark.parametrize("reach", [ACQUIRE, ALIGN, DESCEND])
def test_no_valid_target_never_descends(reach):
    r = Run()
    if reach == ALIGN:
        r.to_align()
    elif reach == DESCEND:
        r.to_descend()
    cmds = r.steps(400, valid=False) + [r.c.update(None, None, r.t + 1.0)[0]]
    assert all(c.vz >= 0.0 for c in cmds)
    assert r.c.state in (LOST, ABORT)


def test_short_gap_in_align_decays_the_lateral_command_without_descent():
    r = Run()
    r.to_descend(u=230.0)
    before = r.step(u=230.0)
    gap = r.steps(5, valid=False)
    assert r.c.state == DESCEND and all(c.vz == 0.0 for c in gap)
    assert abs(gap[-1].vy) < abs(gap[0].vy) < abs(before.vy)


def test_unseen_frames_repeat_the_last_command_then_count_as_a_gap():
    r = Run()
    r.to_descend(u=230.0)
    before = r.step(u=230.0)
    assert before.vz < 0.0
    held = r.steps(ControllerConfig().unseen_hold_frames, unseen=True)
    assert all((c.vx, c.vy, c.vz) == (before.vx, before.vy, before.vz) for c in held)
    assert r.step(unseen=True).vz == 0.0  # one more in a row: a frame without a target
    assert r.c.counts["unseen_flown_on"] == len(held) and r.c.state == DESCEND
    assert r.step(u=230.0).vz < 0.0  # a seen frame: descending again, the run of unseen ones over
    assert r.step(unseen=True).vz < 0.0


def test_an_unseen_frame_is_a_gap_with_hold_zero_and_a_repeat_obeys_the_safety_limits():
    r = Run(ControllerConfig(unseen_hold_frames=0))
    r.to_descend(u=230.0)
    assert r.step(u=230.0).vz < 0.0 and r.step(unseen=True).vz == 0.0
    r = Run()
    r.to_descend(u=230.0)
    assert r.step(u=230.0).vz < 0.0
    assert r.step(unseen=True, state=VehicleState(agl=50.0, roll=math.radians(30))).vz == 0.0  # tilted: no descent


# -- safety limits from VehicleState ---------------------------------------------------------


def test_descent_capped_near_the_surface_and_stopped_when_tilted():
    cfg = ControllerConfig()
    r = Run(cfg)
    r.to_descend(w=20.0, h=20.0)
    free = r.step(w=20.0, h=20.0).vz
    low = r.step(state=VehicleState(agl=5.0), w=20.0, h=20.0).vz
    tilted = r.step(state=VehicleState(agl=50.0, roll=math.radians(30)), w=20.0, h=20.0).vz
    assert free == -cfg.max_descent_mps
    assert low == pytest.approx(-cfg.agl_descent_gain * 5.0)
    assert tilted == 0.0
    floor = r.step(state=VehicleState(agl=0.5), w=20.0, h=20.0).vz
    assert floor == -cfg.final_descent_mps  # never slower than the final descent


# -- trials -----------------------------------------------------------------------------------


def test_reset_and_new_trial_start_over():
    r = Run(trial="A")
    r.to_descend()
    r.c.on_event(Event(kind="reset", trial="B"))
    assert r.c.state == ACQUIRE and r.c.trial == "B"
    r.trial = "C"
    r.to_align()                      # a Target of trial C resets on its own...
    assert r.c.trial == "C"
    r.c.on_event(Event(kind="reset", trial="C"))
    assert r.c.state == ALIGN         # ...and C's late reset Event does not clear it again
    r.c.on_event(Event(kind="touchdown", trial="C"))
    assert r.c.state == ALIGN


def test_identical_inputs_give_identical_commands():
    def rollout():
        r = Run()
        return [(c.vx, c.vy, c.vz, c.phase) for c in
                [r.step(u=224.0 + 40 * math.sin(k / 7), w=30.0 + k, h=30.0 + k, valid=k % 11 != 0) for k in range(150)]]
    assert rollout() == rollout()


# -- command line -------------------------------------------------------------------------------


@pytest.mark.parametrize("argv", [
    ["--kp-lat", "-1"], ["--kp-lat", "fast"], ["--a-ref-px2", "0"], ["--a-ref-px2", "nan"],
    ["--max-retries", "1.5"], ["--max-retries", "-1"], ["--final-descent-mps", "9"],
    ["--max-lateral-mps", "inf"], ["--t-lost-s", "0"],
])
def test_bad_cli_values_are_rejected(argv):
    with pytest.raises(SystemExit) as e:
        parse_args(argv)
    assert e.value.code == 2


def test_cli_and_env_build_the_config(monkeypatch):
    monkeypatch.setenv("CONTROLLER_A_REF_PX2", "30000")
    cfg = config_from(parse_args(["--kp-lat", "1.2", "--max-retries", "5"]))
    assert (cfg.a_ref_px2, cfg.kp_lat_mps, cfg.max_retries) == (30000.0, 1.2, 5)
    monkeypatch.setenv("CONTROLLER_KP_LAT_MPS", "-2")
    with pytest.raises(SystemExit):
        parse_args([])


def test_default_a_ref_is_about_45_percent_of_the_frame_width():
    side = math.sqrt(ControllerConfig().a_ref_px2)
    assert 0.4 * 448 <= side <= 0.5 * 448
    with pytest.raises(ValueError):
        dataclasses.replace(ControllerConfig(), align_tol=0.7)  # above realign_tol


def test_ended_trials_are_recognised():
    c = Controller()
    c.update(target(trial="A"), None, 0.0)
    c.update(target(trial="B"), None, 0.0)
    assert c.is_ended_trial("A") and not c.is_ended_trial("B") and not c.is_ended_trial("C")
    c.on_event(Event(kind="reset", trial="A"))
    assert c.trial == "A" and c.is_ended_trial("B") and not c.is_ended_trial("A")


def test_states_are_an_enum_with_an_explicit_transition_table():
    from services.controller.core import TRANSITIONS, Phase
    assert set(TRANSITIONS) == set(Phase) and TRANSITIONS[ABORT] == frozenset()
    c = Controller()
    assert set(c._runs) == set(Phase)  # one run method per state
    c.state_entry_t = c._t = 0.0
    c._events, c._state_now = [], None
    with pytest.raises(RuntimeError, match="no transition acquire -> final"):
        c._switch_to(FINAL, "a bug")
    c._switch_to(ALIGN, "valid")
    assert c.state is ALIGN and c.transitions == [(0.0, "acquire", "align")]


def test_a_box_whose_area_underflows_is_no_target_even_with_a_sigma():
    from services.controller.core import measure

    assert measure(target(w=1e-200, h=1e-200, sigma=2.0)) is None  # w * h = 0: never divided by
    assert measure(target(w=1e300, h=1e300, sigma=2.0)) is None
    assert measure(target(w=50.0, h=50.0, sigma=5.0)).rel_sigma == pytest.approx(0.1)
