"""The harness's per-trial recorder: what a trial is, whatever the arrival order.

After a controller's terminal Event (an abort at seq k) the sim keeps flying
and publishing states; those are not part of the trial. Where it ended is
the state of frame k, not whichever state happened to arrive last (that was
a race: two runs of the same trial could record different end points).
"""
from __future__ import annotations

import time

import pytest

from common.messages import Event, VehicleState
from experiments.landing.runner import _Recorder


def state(seq: int, z: float) -> VehicleState:
    return VehicleState(seq=seq, t=seq / 10, trial="t", x=1.0, y=2.0, z=z)


def test_states_after_a_controller_abort_are_not_part_of_the_trial():
    rec = _Recorder("t")
    for k in range(6):
        rec.on_state(state(k, 50.0 + k))
    rec.on_event(Event(kind="abort", seq=5, t=0.5, trial="t", source="controller", reason="not reacquired"))
    for k in (6, 7):
        rec.on_state(state(k, 60.0 + k))  # the sim flies on until the next reset
    assert rec.done.is_set() and rec.result_event.kind == "abort"
    assert len(rec.r_track) == 6 and rec.last_state.seq == 5
    assert rec.by_seq[5].z == 55.0 and 6 not in rec.by_seq


def test_other_trials_states_are_ignored():
    rec = _Recorder("t")
    rec.on_state(VehicleState(seq=0, trial="other", z=9.0))
    assert rec.last_state is None and rec.r_track == []


def test_a_controller_abort_settles_only_once_its_frame_and_command_are_in():
    from common.messages import Event, Target, VehicleState, VelocityCommand
    from experiments.landing.runner import _Recorder

    rec = _Recorder("t")
    rec.on_event(Event(kind="abort", seq=5, trial="t", source="controller"))  # overtook its frame's messages
    assert rec.done.is_set() and not rec.settled()
    rec.on_state(VehicleState(seq=5, trial="t"))
    assert not rec.settled()
    rec.on_cmd(VelocityCommand(seq=5, trial="t", phase="abort"))
    assert not rec.settled()
    rec.on_target(Target(seq=5, trial="t"))
    assert rec.settled() and rec.r_phases[-1][1] == "abort" and len(rec.r_track) == 1
    rec.on_target(Target(seq=6, trial="t"))  # fusion decides on after the abort: not part of the trial
    assert sum(rec.selections.values()) == 1
    sim = _Recorder("u")
    sim.on_event(Event(kind="touchdown", seq=9, trial="u", source="sim"))
    assert sim.settled()  # the sim's own Event, no frame flown: nothing to wait for


def test_a_sim_event_settles_once_the_last_commanded_frames_target_is_in():
    from common.messages import Event, Target, VelocityCommand
    from experiments.landing.runner import _Recorder

    rec = _Recorder("u")
    for k in range(8):
        rec.on_target(Target(seq=k, trial="u", expert="near"))
        rec.on_cmd(VelocityCommand(seq=k, trial="u", phase="descend"))
    rec.on_cmd(VelocityCommand(seq=8, trial="u", phase="descend"))  # its Target is still on its way
    rec.on_event(Event(kind="touchdown", seq=9, trial="u", source="sim"))
    assert rec.done.is_set() and not rec.settled()
    rec.on_target(Target(seq=8, trial="u", expert="none"))
    assert rec.settled() and rec.selections == {"near": 8, "none": 1}


def test_in_lock_step_a_sim_event_waits_for_the_last_published_frames_command_and_target():
    """The last frame (seq 8) was published (its Truth is in), so the sim waited for its command: when the
    Event overtakes both its command and its Target, the trial waits for them instead of counting one choice
    too few (13 of 430 benchmark rows, and four vehicles on one router against each alone)."""
    from common.messages import Event, Target, Truth, VelocityCommand

    def flown(lockstep: bool) -> _Recorder:
        rec = _Recorder("u", lockstep=lockstep)
        for k in range(9):
            rec.on_truth(Truth(seq=k, trial="u"))
        for k in range(8):
            rec.on_target(Target(seq=k, trial="u", expert="near"))
            rec.on_cmd(VelocityCommand(seq=k, trial="u", phase="descend"))
        rec.on_event(Event(kind="touchdown", seq=9, trial="u", source="sim"))
        return rec

    rec = flown(lockstep=True)
    assert rec.done.is_set() and not rec.settled()
    rec.on_target(Target(seq=8, trial="u", expert="none"))
    assert not rec.settled()  # its command too
    rec.on_cmd(VelocityCommand(seq=8, trial="u", phase="final"))
    assert rec.settled() and rec.selections == {"near": 8, "none": 1}
    assert flown(lockstep=False).settled()  # real time: the sim waits for no command, nor does the harness
    dropped = _Recorder("d")  # the last frame lost by the camera (frame_drop): no Truth, nothing to wait for
    dropped.on_truth(Truth(seq=7, trial="d"))
    dropped.on_target(Target(seq=7, trial="d"))
    dropped.on_cmd(VelocityCommand(seq=7, trial="d"))
    dropped.on_event(Event(kind="touchdown", seq=9, trial="d", source="sim"))
    assert dropped.settled()


def test_the_recorder_diagnoses_each_frame_against_the_sims_truth():
    from common.messages import Detections, Target, Truth

    rec = _Recorder("t")
    pad = [224.0, 224.0, 40.0, 40.0]
    for k in range(3):
        rec.on_truth(Truth(seq=k, trial="t", pad_box=pad if k < 2 else []))
        rec.on_detections(Detections(seq=k, trial="t", expert="far", boxes=[[60.0, 60.0, 20.0, 20.0, 0.9]]))
        rec.on_detections(Detections(seq=k, trial="t", expert="near", boxes=[[226.0, 222.0, 38.0, 38.0, 0.6]]))
    rec.on_target(Target(seq=0, trial="t", expert="near", raw_box=[226.0, 222.0, 38.0, 38.0]))
    rec.on_target(Target(seq=1, trial="t", expert="far", raw_box=[60.0, 60.0, 20.0, 20.0]))
    rec.on_truth(Truth(seq=9, trial="other", pad_box=pad))  # another trial's: not this one's
    d = rec.diagnosis()
    assert d["frames"] == "hwo" and d["gate"]["frames"] == 2 and d["gate"]["agreement"] == 0.5
    # each box with its sigma (0: not sent) and calibrated confidence (-1: not sent)
    assert d["per_frame"][0] == [0, pad, "near", [226.0, 222.0, 38.0, 38.0], [[60.0, 60.0, 20.0, 20.0, 0.9, 0.0, -1.0]],
                                 [[226.0, 222.0, 38.0, 38.0, 0.6, 0.0, -1.0]]]
    assert d["experts"] == ["far", "near"] and d["per_frame"][2][2] == "none"


def test_the_recorder_sums_each_experts_cpu_time_and_skipped_frames():
    from common.messages import Detections

    rec = _Recorder("t")
    rec.on_detections(Detections(seq=0, trial="t", expert="far", cpu_ms=40.0))
    rec.on_detections(Detections(seq=1, trial="t", expert="far", cpu_ms=42.5))
    rec.on_detections(Detections(seq=1, trial="t", expert="near", skipped=True))
    rec.on_detections(Detections(seq=1, trial="u", expert="near", cpu_ms=99.0))  # another trial's
    assert rec.cpu_ms == {"far": 82.5, "near": 0.0} and rec.skipped == {"far": 0, "near": 1}


def test_a_trial_whose_service_is_left_down_raises_instead_of_timing_out(monkeypatch):
    """A service down for good mid-trial (its restarts used up, or its exit not one to restart) ends the wait
    at once with an error naming it: the trial would otherwise end by timeout and be recorded as the model's."""
    from types import SimpleNamespace

    from experiments.landing import runner

    monkeypatch.setattr(runner, "DOWN_CHECK_S", 0.01)
    down: list[str] = []
    fake = SimpleNamespace(stack=SimpleNamespace(down=lambda: list(down)))
    rec = _Recorder("t")
    assert runner.LandingRunner._wait_done(fake, rec, "t", time.monotonic() + 0.05) is False  # the deadline
    down.append("sim")
    with pytest.raises(RuntimeError, match="trial t: sim exited and will not be restarted"):
        runner.LandingRunner._wait_done(fake, rec, "t", time.monotonic() + 60.0)
    rec.done.set()
    assert runner.LandingRunner._wait_done(fake, rec, "t", time.monotonic() + 60.0) is True
