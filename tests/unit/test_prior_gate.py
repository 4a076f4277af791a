"""The prior gate: a track starts only near where the mission's prior of the pad projects."""
from __future__ import annotations

import pytest

from common.geometry import pixel_of
from common.messages import Detections, Event, PadPrior, VehicleState
from services.fusion.core import Fusion, FusionConfig
from services.fusion.gates import Candidate, prior_pick

PAD = (-80.0, 75.0, 20.0)  # the true pad, world frame, m
TWIN = (-40.0, 75.0, 20.0)  # a genuine second pad 40 m east
POSE = (-70.0, 75.0, 120.0, 0.0, 0.0, 0.0)  # 100 m over the roofs, between them but nearer the pad


def box_of(point, pose=POSE, side=14.0, conf=0.8):
    u, v, _ = pixel_of(point, pose, 224.0, 224.0, 224.0, 224.0)
    return [u, v, side, side, conf]


def fly(core, frames, pose=POSE):
    out = []
    for seq, boxes in enumerate(frames):
        core.on_state(VehicleState(seq=seq, t=seq / 10, trial="t", x=pose[0], y=pose[1], z=pose[2]))
        det = Detections(seq=seq, t=seq / 10, trial="t", expert="far", boxes=boxes, fx=224.0, fy=224.0, cx=224.0,
                         cy=224.0)
        out += core.on_detections(det, 0.0)
        out += core.on_detections(Detections(seq=seq, t=seq / 10, trial="t", expert="near", boxes=[]), 0.0)
    return out


def prior_core(prior_xy, sigma=5.0):
    core = Fusion(FusionConfig(gate="prior", smoothing="none"))
    core.set_expected(["far", "near"])
    core.on_event(Event(kind="reset", trial="t"))
    core.on_prior(PadPrior(trial="t", x=prior_xy[0], y=prior_xy[1], z=PAD[2], sigma_m=sigma))
    return core


def test_the_projection_puts_a_point_below_the_camera_at_the_centre():
    u, v, depth = pixel_of((-70.0, 75.0, 20.0), POSE, 224.0, 224.0, 224.0, 224.0)
    assert (u, v, depth) == pytest.approx((224.0, 224.0, 100.0))
    east = pixel_of((-60.0, 75.0, 20.0), POSE, 224.0, 224.0, 224.0, 224.0)
    assert east[0] == pytest.approx(224.0) and east[1] < 224.0  # facing east: east is image up (forward)


def test_the_twin_nearer_the_centre_loses_to_the_pad_the_prior_names():
    over_twin = (-45.0, 75.0, 120.0, 0.0, 0.0, 0.0)  # the twin nearly under the camera, the pad 35 m off
    frames = [[box_of(TWIN, over_twin, conf=0.95), box_of(PAD, over_twin, conf=0.6)]] * 5
    paper = Fusion(FusionConfig(smoothing="none"))
    paper.set_expected(["far", "near"])
    paper.on_event(Event(kind="reset", trial="t"))
    assert all(t.raw_box[0] == pytest.approx(frames[0][0][0]) for t in fly(paper, frames, over_twin))  # the twin
    core = prior_core((PAD[0] + 4.0, PAD[1] - 3.0))  # 5 m off: the mission's survey and GNSS error
    chosen = fly(core, frames, over_twin)
    assert len(chosen) == 5 and all(t.raw_box[0] == pytest.approx(frames[0][1][0]) for t in chosen)  # the pad


def test_a_prior_off_by_three_sigma_still_locks_and_the_track_then_follows_the_pad():
    sigma = 4.0
    core = prior_core((PAD[0] + 3 * sigma * 0.8, PAD[1] + 3 * sigma * 0.6), sigma)  # 3 sigma off
    pad = box_of(PAD)
    targets = fly(core, [[pad, box_of(TWIN)]] * 4)
    assert all(t.valid and t.raw_box[:2] == pytest.approx(pad[:2]) for t in targets)
    far_off = prior_core((PAD[0] + 12 * sigma, PAD[1]), sigma)  # 12 sigma off: no box is near it
    assert not any(t.valid for t in fly(far_off, [[pad]] * 3))


def test_without_a_prior_or_a_pose_no_track_starts():
    core = Fusion(FusionConfig(gate="prior", smoothing="none"))
    core.set_expected(["far", "near"])
    core.on_event(Event(kind="reset", trial="t"))
    assert not any(t.valid for t in fly(core, [[box_of(PAD)]] * 3))
    assert core.counts["no_prior"] == 3


def test_prior_pick_keeps_to_its_radius():
    near = Candidate("far", 110.0, 100.0, 10.0, 10.0, 0.5)
    assert prior_pick([near], 100.0, 100.0, 6.0) is near      # 10 px: within 6 + 5
    assert prior_pick([near], 100.0, 100.0, 4.0) is None      # 10 px: beyond 4 + 5


def test_the_pad_prior_option_takes_x_y_and_an_optional_roof_height():
    assert (FusionConfig(pad_prior="-80,75").prior().z, FusionConfig(pad_prior="-80,75,22").prior().z) == (0.0, 22.0)


@pytest.mark.parametrize("text", ["1", "1,2,3,4", "a,b,c", "1,2,nan"])
def test_a_bad_pad_prior_is_one_line(text):
    with pytest.raises(ValueError, match="--pad-prior") as e:
        FusionConfig(gate="prior", pad_prior=text)
    assert "\n" not in str(e.value)
