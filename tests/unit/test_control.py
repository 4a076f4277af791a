"""experiments.control: the controller and the vehicle alone (perfect boxes, JSBSim, no camera, no experts)."""
from __future__ import annotations

import dataclasses

import pytest

from experiments.landing import control
from services.controller.core import ControllerConfig


def test_the_same_trial_is_drawn_for_every_configuration_and_lands_on_the_pad():
    a, b = control.start(0, 3, 8.0, 2.0), control.start(0, 3, 8.0, 2.0)
    assert a == b and a.trial == "c003" and a.gust_mps == 2.0 and abs(a.x - control.PAD_XY[0]) <= 15.0
    assert control.start(1, 3, 8.0, 2.0).scene_seed != a.scene_seed or control.start(1, 3, 8.0, 2.0).x != a.x
    core = control.SimCore(control.SimConfig())
    calm = dataclasses.replace(control.start(0, 0, 0.0, 0.0), z=40.0)  # low: a short flight (roofs reach 27 m)
    row = control.fly(core, calm, ControllerConfig())
    assert row["outcome"] == "touchdown" and row["error_m"] < 0.1 and 0 < row["sim_time_s"] < control.TIME_LIMIT_S


@pytest.mark.parametrize("argv, phrase", [(["--set", "no_such=1"], "ControllerConfig field"),
                                          (["--set", "kp_lat_mps=fast"], "not a number"),
                                          (["--set", "max_retries=1.5"], "not an integer"),
                                          (["--set", "kp_lat_mps=-1"], "CONTROLLER_KP_LAT_MPS"),
                                          (["--winds", "4,x"], "--winds"), (["--winds", "40"], "--winds"),
                                          (["--trials", "0"], "--trials")])
def test_bad_options_are_one_line_errors(argv, phrase, capsys):
    with pytest.raises(SystemExit):
        control.parse_args(argv)
    assert phrase in capsys.readouterr().err.strip().splitlines()[-1]


def test_a_configuration_the_controller_refuses_is_named():
    with pytest.raises(SystemExit, match="--set: ControllerConfig"):
        control.config([("align_tol", 5.0)], "--set")  # above realign_tol
    (_, retries), = control.parse_args(["--set", "max_retries=2"]).set
    assert retries == 2 and isinstance(retries, int)  # an int field stays an int
