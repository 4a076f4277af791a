"""common.geometry: the one tilt formula of the sim and the controller; a pixel back onto the ground."""
from __future__ import annotations

import math

import pytest

from common.geometry import ground_point, pixel_of, tilt_rad


@pytest.mark.parametrize("roll, pitch", [(0.3, 0.0), (0.0, -0.4), (-1.2, 0.0)])
def test_tilt_of_one_axis_is_that_angle(roll, pitch):
    assert tilt_rad(roll, pitch) == pytest.approx(abs(roll) + abs(pitch), abs=1e-12)


def test_tilt_level_upside_down_and_nan():
    assert tilt_rad(0.0, 0.0) == 0.0
    assert tilt_rad(math.pi, 0.0) == pytest.approx(math.pi)
    assert tilt_rad(0.2, 0.3) == pytest.approx(math.acos(math.cos(0.2) * math.cos(0.3)))
    assert math.isnan(tilt_rad(math.nan, 0.0))


@pytest.mark.parametrize("pose", [(3.0, -2.0, 30.0, 0.0, 0.0, 0.0), (3.0, -2.0, 30.0, 0.08, -0.05, 1.1),
                                  (-40.0, 12.0, 8.0, -0.2, 0.15, -2.5)])
def test_a_ground_point_seen_in_a_pixel_is_found_again_from_it_whatever_the_attitude(pose):
    roof = 5.0
    for point in [(pose[0] + 1.5, pose[1] - 0.7, roof), (pose[0] - 3.0, pose[1] + 2.0, roof)]:
        u, v, _ = pixel_of(point, pose, 300.0, 310.0, 224.0, 220.0)
        x, y = ground_point(u, v, pose, 300.0, 310.0, 224.0, 220.0, pose[2] - roof)
        assert (x, y) == pytest.approx(point[:2], abs=1e-9)


def test_a_ray_that_does_not_point_down_meets_no_ground():
    upside_down = (0.0, 0.0, 10.0, math.pi, 0.0, 0.0)
    assert ground_point(224.0, 224.0, upside_down, 300.0, 300.0, 224.0, 224.0, 10.0) is None
    assert ground_point(math.nan, 224.0, (0.0, 0.0, 10.0, 0.0, 0.0, 0.0), 300.0, 300.0, 224.0, 224.0, 10.0) is None
