"""Where the pad is on the ground, for the last metres where the camera can no longer say.

Below a few metres the pad overflows the frame and its box stops locating its
centre (FINAL then ignores boxes). Holding the last *command* then leaves the
vehicle to the wind: in turbulence it drifts a metre or more over those
seconds. Instead, while boxes are trusted, each one is turned into the pad's
position on the ground (the ray through the box centre, the vehicle's attitude
taken out, met with the surface ``agl`` below: :func:`common.geometry.ground_point`)
and averaged; once blind, FINAL steers the vehicle's own position (GNSS/EKF on a
real vehicle, ``sim/state`` here) to that fix. PX4's precision landing does the
same with its landing-target estimator. The true pad is never read.
"""
from __future__ import annotations

import math

from common.geometry import ground_point
from common.messages import Target, VehicleState


class PadFix:
    """An exponential average of the pad's world position (x, y, m) over trusted boxes.

    ``tau_s``: time constant of the average, s (0: the latest box alone).
    """

    def __init__(self, tau_s: float):
        self.tau_s = float(tau_s)
        self.clear()

    def clear(self) -> None:
        self.xy: tuple[float, float] | None = None

    def observe(self, target: Target, state: VehicleState | None, dt_s: float) -> None:
        """Fold in the pad position that ``target``'s smoothed box gives from ``state`` (skipped without the
        frame's intrinsics, a state or a usable height)."""
        if state is None or not (target.fx > 0 and target.fy > 0) or len(target.box) != 4:
            return
        if not (math.isfinite(state.agl) and state.agl > 0):
            return
        pose = (state.x, state.y, state.z, state.roll, state.pitch, state.yaw)
        p = ground_point(target.box[0], target.box[1], pose, target.fx, target.fy, target.cx, target.cy, state.agl)
        if p is None or not all(map(math.isfinite, p)):
            return
        if self.xy is None:
            self.xy = p
            return
        a = 1.0 - math.exp(-dt_s / self.tau_s) if self.tau_s > 0 else 1.0
        self.xy = (self.xy[0] + a * (p[0] - self.xy[0]), self.xy[1] + a * (p[1] - self.xy[1]))

    def velocity(self, state: VehicleState | None, gain_per_s: float, max_mps: float) -> tuple[float, float] | None:
        """The command (vx forward, vy left, m/s, in the heading frame) that steers the vehicle onto the fix:
        ``gain_per_s`` x the offset, clipped to ``max_mps`` in norm; None without a fix or a state."""
        if self.xy is None or state is None:
            return None
        dx, dy = gain_per_s * (self.xy[0] - state.x), gain_per_s * (self.xy[1] - state.y)
        norm = math.hypot(dx, dy)
        if norm > max_mps:
            dx, dy = dx * max_mps / norm, dy * max_mps / norm
        c, s = math.cos(state.yaw), math.sin(state.yaw)
        return c * dx + s * dy, -s * dx + c * dy
