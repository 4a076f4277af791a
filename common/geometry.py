"""Small pure geometry shared by the services (no service imports another).

Angles in rad unless a name says otherwise.
"""
from __future__ import annotations

import math


def tilt_rad(roll_rad: float, pitch_rad: float) -> float:
    """Tilt, rad: the angle between the body z axis and the vertical, in 0..pi.

    ``roll_rad`` and ``pitch_rad`` are ZYX Euler angles in rad (yaw does not
    tilt the body): cos(tilt) = cos(roll) cos(pitch). The product is clipped
    to [-1, 1] against rounding; a NaN angle gives a NaN tilt.
    """
    c = math.cos(roll_rad) * math.cos(pitch_rad)
    return math.acos(-1.0 if c < -1.0 else 1.0 if c > 1.0 else c)
