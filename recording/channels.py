"""Which message type each key carries, and the helipad a recording draws: what the recorder,
the viewer and the MCAP replay share.
"""
from __future__ import annotations

import argparse
import os
from dataclasses import dataclass

from common.argtypes import floats, number
from common.keys import EXPERTS, Keys
from common.messages import (Detections, Event, Frame, Message, PadPrior, Schedule, Target, Truth, VehicleState,
                             VelocityCommand)


def message_types(keys: Keys) -> dict[str, type[Message]]:
    """The message type of every key of the namespace that carries one."""
    types: dict[str, type[Message]] = {keys.frame: Frame, keys.state: VehicleState, keys.event: Event, keys.truth: Truth,
                                       keys.pad_prior: PadPrior, keys.schedule: Schedule,
                                       keys.target: Target, keys.cmd: VelocityCommand, keys.controller_event: Event,
                                       # the vehicle's own services: a real camera, the autopilot's link
                                       keys.camera_frame: Frame, keys.camera_event: Event,
                                       keys.mavlink_state: VehicleState, keys.mavlink_event: Event}
    types.update({keys.detections(e): Detections for e in EXPERTS})
    return types


@dataclass(frozen=True)
class Pad:
    """The helipad in the world frame: centre x, y and roof height z, m; diameter, m."""

    x: float
    y: float
    z: float
    size: float


def pad_of(args: argparse.Namespace) -> Pad | None:
    """The helipad of the sim's scene ``--scene-seed`` around ``--helipad`` (None without a seed)."""
    if args.scene_seed is None:
        return None
    from world.scene import make_scene  # the city: imported only when a pad is asked for

    p = make_scene(args.scene_seed, tuple(args.helipad)).pad
    return Pad(p.x, p.y, p.z, p.size)


def add_pad_args(group, env_prefix: str, use: str) -> None:
    """``--scene-seed`` and ``--helipad``, the city whose pad :func:`pad_of` finds (env ``<PREFIX>_...``)."""
    env = os.environ.get
    group.add_argument("--scene-seed", type=number(f"--scene-seed (or env {env_prefix}_SCENE_SEED)", int, 0),
                       default=env(f"{env_prefix}_SCENE_SEED") or None,
                       help=f"the sim's city seed: {use} (env {env_prefix}_SCENE_SEED; default none: no pad)")
    group.add_argument("--helipad", type=floats(2, f"--helipad (or env {env_prefix}_HELIPAD)"),
                       default=env(f"{env_prefix}_HELIPAD", "-80,75"),
                       help=f"pad centre X,Y of that city, m (env {env_prefix}_HELIPAD; default %(default)s)")
