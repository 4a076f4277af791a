"""Render a straight descent over the pad as a video file, with the pad's true boxes.

    python -m experiments.render_descent --out descent.avi [--scene-seed S] [--from-m 60] [--to-m 6] [--frames 40]

The camera starts ``--from-m`` above the pad, ``--offset-m`` beside it, and
descends in equal steps to ``--to-m`` while drifting over the pad centre (level
attitude, clear weather). Frames are written with the project's renderer
as Motion-JPEG (``.avi``; ``--quality``) at ``--fps``; ``<out>.truth.json``
holds, per frame, the pose (x, y, z m; roll, pitch, yaw rad) and the pad's
true box ``[u, v, w, h]`` px (null when out of view) and the camera's
intrinsics. Played through ``services.camera`` it is a flight video whose
answer is known: tests/test_camera_service.py checks the fused boxes with it.
"""
from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from common.argtypes import finite, non_negative, positive_float, positive_int
from world.camera import CameraModel, Renderer, Weather, pad_box
from world.scene import make_scene

log = logging.getLogger("render_descent")

PAD_XY = (-80.0, 75.0)  # pad centre, m (the paper's)


def descent_poses(pad, from_m: float, to_m: float, frames: int, offset_m: float) -> list[tuple]:
    """Level poses from ``from_m`` to ``to_m`` above the pad deck, drifting from ``offset_m`` east to over it."""
    s = np.linspace(0.0, 1.0, frames)
    return [(pad.x + offset_m * (1 - k), pad.y - 0.5 * offset_m * (1 - k), pad.z + from_m + (to_m - from_m) * k,
             0.0, 0.0, 0.0) for k in s]


def render(out: Path, scene_seed: int, from_m: float, to_m: float, frames: int, offset_m: float, fps: float,
           quality: int = 95) -> dict:
    """Write the video and its truth file; return the truth."""
    cam = CameraModel()
    renderer = Renderer(make_scene(scene_seed, PAD_XY), cam, noise_seed=scene_seed)
    writer = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*"MJPG"), fps, (cam.width, cam.height))
    if not writer.isOpened():
        raise SystemExit(f"render_descent: OpenCV cannot write Motion-JPEG video to {out}")
    writer.set(cv2.VIDEOWRITER_PROP_QUALITY, quality)
    rng = np.random.default_rng(scene_seed)
    rows = []
    for pose in tqdm(descent_poses(renderer.scene.pad, from_m, to_m, frames, offset_m), desc="frames", unit="frame"):
        writer.write(np.ascontiguousarray(renderer.render(pose, Weather(), rng)[..., ::-1]))
        box = pad_box(renderer.scene.pad, pose, cam)
        rows.append({"pose": [round(float(v), 4) for v in pose], "box": None if box is None else [float(v) for v in box]})
    writer.release()
    truth = {"scene_seed": scene_seed, "fps": fps, "width": cam.width, "height": cam.height,
             "fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy, "frames": rows}
    Path(f"{out}.truth.json").write_text(json.dumps(truth, indent=1))
    return truth


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m experiments.render_descent", description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True, help="video file to write (.avi, Motion-JPEG)")
    p.add_argument("--scene-seed", type=int, default=0, help="city seed (default 0; 0..9999 are never used for training)")
    p.add_argument("--from-m", type=positive_float("--from-m"), default=60.0, help="start height above the pad deck, m")
    p.add_argument("--to-m", type=positive_float("--to-m"), default=6.0, help="end height above the pad deck, m")
    p.add_argument("--frames", type=positive_int("--frames"), default=40, help="frames in the video")
    p.add_argument("--offset-m", type=non_negative("--offset-m"), default=4.0,
                   help="horizontal offset from the pad at the start, m (none at the end)")
    p.add_argument("--fps", type=positive_float("--fps"), default=5.0, help="the video's frame rate, Hz")
    p.add_argument("--quality", type=finite("--quality"), default=95.0, help="Motion-JPEG quality 1..100")
    a = p.parse_args(argv)
    if not 1 <= a.quality <= 100:
        p.error(f"--quality: {a.quality:g} outside 1..100")
    return a


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    a = parse_args()
    t = render(a.out, a.scene_seed, a.from_m, a.to_m, a.frames, a.offset_m, a.fps, int(a.quality))
    log.info("wrote %s: %d frames, pad in view in %d", a.out, len(t["frames"]), sum(r["box"] is not None for r in t["frames"]))
