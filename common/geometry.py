"""Small pure geometry shared by the services (no service imports another).

Angles in rad unless a name says otherwise.
"""
from __future__ import annotations

import math

import numpy as np

# The camera looks straight down, fixed to the body: camera x = -body y (image right = vehicle right),
# camera y = -body x (image down = vehicle backward), camera z = -body z (the optical axis points down).
R_CAM_BODY = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def tilt_rad(roll_rad: float, pitch_rad: float) -> float:
    """Tilt, rad: the angle between the body z axis and the vertical, in 0..pi.

    ``roll_rad`` and ``pitch_rad`` are ZYX Euler angles in rad (yaw does not
    tilt the body): cos(tilt) = cos(roll) cos(pitch). The product is clipped
    to [-1, 1] against rounding; a NaN angle gives a NaN tilt.
    """
    c = math.cos(roll_rad) * math.cos(pitch_rad)
    return math.acos(-1.0 if c < -1.0 else 1.0 if c > 1.0 else c)


def rotation_world_body(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Body -> world rotation of the ZYX Euler angles (rad; pitch nose-up positive)."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, -sp], [0, 1, 0], [sp, 0, cp]])  # Ry(-pitch): nose-up positive
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return rz @ ry @ rx


def world_to_camera(points: np.ndarray, pose) -> np.ndarray:
    """(N,3) world points -> (N,3) camera coordinates for pose (x,y,z,roll,pitch,yaw), m and rad."""
    x, y, z, roll, pitch, yaw = pose
    r_cw = R_CAM_BODY @ rotation_world_body(roll, pitch, yaw).T
    return (points - np.array([x, y, z])) @ r_cw.T


def pixel_of(point, pose, fx: float, fy: float, cx: float, cy: float) -> tuple[float, float, float] | None:
    """Where a world point (x, y, z, m) appears in the pinhole image of ``pose``: (u, v, depth m), or None
    behind the camera."""
    pc = world_to_camera(np.asarray([point], dtype=float), pose)[0]
    if pc[2] <= 1e-3:
        return None
    return float(fx * pc[0] / pc[2] + cx), float(fy * pc[1] / pc[2] + cy), float(pc[2])


def ground_point(u: float, v: float, pose, fx: float, fy: float, cx: float, cy: float,
                 depth_m: float) -> tuple[float, float] | None:
    """Where the ray through pixel (u, v) of the camera at ``pose`` meets the horizontal plane ``depth_m`` (m)
    below the camera: world (x, y), m; None if that ray does not point down. The inverse of :func:`pixel_of`
    for a point on that plane: the attitude is taken out, so a tilted camera gives the same point."""
    x, y, _, roll, pitch, yaw = pose
    r_wc = rotation_world_body(roll, pitch, yaw) @ R_CAM_BODY.T  # camera -> world
    ray = r_wc @ np.array([(u - cx) / fx, (v - cy) / fy, 1.0])
    if not ray[2] < -1e-6:  # level or upward (or NaN): it never meets the plane below
        return None
    s = depth_m / -ray[2]
    return float(x + s * ray[0]), float(y + s * ray[1])
