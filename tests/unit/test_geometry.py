"""common.geometry: the one tilt formula of the sim and the controller."""
from __future__ import annotations

import math

import pytest

from common.geometry import tilt_rad


@pytest.mark.parametrize("roll, pitch", [(0.3, 0.0), (0.0, -0.4), (-1.2, 0.0)])
def test_tilt_of_one_axis_is_that_angle(roll, pitch):
    assert tilt_rad(roll, pitch) == pytest.approx(abs(roll) + abs(pitch), abs=1e-12)


def test_tilt_level_upside_down_and_nan():
    assert tilt_rad(0.0, 0.0) == 0.0
    assert tilt_rad(math.pi, 0.0) == pytest.approx(math.pi)
    assert tilt_rad(0.2, 0.3) == pytest.approx(math.acos(math.cos(0.2) * math.cos(0.3)))
    assert math.isnan(tilt_rad(math.nan, 0.0))
