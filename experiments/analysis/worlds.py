"""The benchmark's worlds in one figure: every weather preset and every scene variation, as the camera sees them.

    python -m experiments.worlds --out docs/results/benchmark/worlds.png [--scene-seed 3] [--height-m 45]

Each panel is a frame rendered straight over the pad (the twin pad's from 100 m,
where both pads are in view), with the sensor noise of its preset.
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from common.argtypes import number
from experiments.training.make_dataset import TRIAL_SEEDS_END
from world.camera import WEATHER_PRESETS, CameraModel, Renderer
from world.scene import HELD_OUT_STYLES, SceneConfig, make_scene

log = logging.getLogger("worlds")

PAD_XY = (-80.0, 75.0)  # the trials' pad, m
TWIN_HEIGHT_M = 100.0  # the twin pad's panel: high enough for both pads, m
VARIATIONS = {"twin pad (100 m)": SceneConfig(twin_pad=True), "occlusion 25 %": SceneConfig(occlusion=0.25),
              **{f"style {s}": SceneConfig(pad_style=s) for s in HELD_OUT_STYLES}}


def panels(scene_seed: int, height_m: float) -> list[tuple[str, np.ndarray]]:
    """(title, RGB frame) of every weather preset (plain city) and every variation (clear weather)."""
    cam = CameraModel()
    out = []
    plain = Renderer(make_scene(scene_seed, PAD_XY), cam, noise_seed=scene_seed)
    pad = plain.scene.pad
    for name, weather in WEATHER_PRESETS.items():
        pose = (pad.x, pad.y, pad.z + height_m, 0.0, 0.0, 0.0)
        out.append((name, plain.render(pose, weather, np.random.default_rng(scene_seed))))
    for name, cfg in VARIATIONS.items():
        r = Renderer(make_scene(scene_seed, PAD_XY, cfg), cam, noise_seed=scene_seed)
        h = TWIN_HEIGHT_M if cfg.twin_pad else height_m
        pose = (r.scene.pad.x, r.scene.pad.y, r.scene.pad.z + h, 0.0, 0.0, 0.0)
        out.append((name, r.render(pose, WEATHER_PRESETS["clear"], np.random.default_rng(scene_seed))))
    return out


def figure(items: list[tuple[str, np.ndarray]], path: Path, cols: int = 4) -> None:
    rows = -(-len(items) // cols)
    fig = Figure(figsize=(2.6 * cols, 2.75 * rows))
    FigureCanvasAgg(fig)
    for i, (title, img) in enumerate(items):
        ax = fig.add_subplot(rows, cols, i + 1)
        ax.imshow(img)
        ax.set_title(title, fontsize=9)
        ax.axis("off")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m experiments.worlds", description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("docs/results/benchmark/worlds.png"), help="PNG file")
    p.add_argument("--scene-seed", type=number("--scene-seed", int, 0, TRIAL_SEEDS_END - 1), default=3,
                   help="city seed (a trial city: 0..9999)")
    p.add_argument("--height-m", type=number("--height-m", float, 5.0, 200.0), default=45.0,
                   help="camera height over the pad's roof, m")
    return p.parse_args(argv)


def main(a: argparse.Namespace) -> None:
    figure(panels(a.scene_seed, a.height_m), a.out)
    log.info("wrote %s", a.out)


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    main(parse_args())
