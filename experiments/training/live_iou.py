"""How tightly an expert boxes the pad in frames rendered live, over many cities.

    python -m experiments.live_iou --expert far --weights PATH [--heights 80,110] [--cities 60] [--out FILE]

The protocol of tests/test_weights_live.py at scale, for choosing between
weights files: in each city (scene seeds from ``--first-seed`` on, validation
split by default) the camera is level over the pad at each height, once
straight above it and once a random few metres off, in clear weather; the
top-confidence box is compared with the true pad box. Reported per height:
mean IoU, the share of frames at IoU >= 0.7 and >= 0.8, frames with no box,
and the predicted / true box size ratio (geometric mean of the sides).
"""
from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np
from tqdm import tqdm

from common.argtypes import floats, non_negative, positive_int
from experiments.training.make_dataset import split_range
from world.camera import Weather, pad_box

log = logging.getLogger("live_iou")

PAD_XY = (-80.0, 75.0)  # pad centre, m (the tests' and the paper's)


def top_box(det, renderer, pose, cam, seed: int):
    """The expert's top-confidence box ``[u, v, w, h, conf]`` on the clear frame seen
    from ``pose`` (None: no box), and the true pad box (None: the pad is out of view)."""
    truth = pad_box(renderer.scene.pad, pose, cam)
    boxes = det.detect(renderer.render(pose, Weather(), np.random.default_rng(seed)))
    return (boxes[int(np.argmax(boxes[:, 4]))] if len(boxes) else None), truth


def measure(expert: str, weights: Path, heights: list[float], seeds: range, offset_m: float, threads: int = 1) -> dict:
    """Per height: IoU statistics of the top box over ``seeds`` (two frames per city)."""
    from detector.expert import Expert  # torch is imported only here
    from experiments.training.coco import iou
    from world.camera import CameraModel, Renderer
    from world.scene import make_scene

    det, cam, rng = Expert(str(weights), input_size=None, threads=threads), CameraModel(), np.random.default_rng(0)
    ious = {h: [] for h in heights}
    ratios = {h: [] for h in heights}
    for seed in tqdm(seeds, desc=f"{expert} live frames", unit="city"):
        renderer = Renderer(make_scene(seed, PAD_XY), cam, noise_seed=seed)
        pad = renderer.scene.pad
        for h in heights:
            for dx, dy in ((0.0, 0.0), tuple(rng.uniform(-offset_m, offset_m, 2))):
                best, truth = top_box(det, renderer, (pad.x + dx, pad.y + dy, pad.z + h, 0.0, 0.0, 0.0), cam, seed)
                if truth is None:
                    continue  # pad out of view (a large offset from low down)
                if best is None:
                    ious[h].append(0.0)
                    continue
                ious[h].append(iou(best[:4], truth))
                ratios[h].append(float(np.sqrt(best[2] * best[3] / (truth[2] * truth[3]))))
    return {f"{h:g}": _summary(ious[h], ratios[h]) for h in heights}


def _summary(ious: list[float], ratios: list[float]) -> dict:
    v = np.asarray(ious)
    return {"frames": len(v), "mean_iou": float(v.mean()), "share_iou_0.7": float(np.mean(v >= 0.7)),
            "share_iou_0.8": float(np.mean(v >= 0.8)), "no_box": int(np.sum(v == 0.0)),
            "size_ratio": float(np.mean(ratios)) if ratios else float("nan")}


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m experiments.live_iou", description=__doc__.splitlines()[0])
    p.add_argument("--expert", required=True, choices=("far", "near"))
    p.add_argument("--weights", required=True, type=Path, help="the expert's weights file")
    p.add_argument("--heights", default=None,
                   help="camera heights above the pad, m, comma-separated (default: far 80,110; near 10,25)")
    p.add_argument("--cities", type=positive_int("--cities"), default=60, help="scene seeds, one city each")
    p.add_argument("--first-seed", type=int, default=None,
                   help="first scene seed (default: the validation split's, +2000); must be a validation seed")
    p.add_argument("--offset-m", type=non_negative("--offset-m"), default=4.0,
                   help="the second frame's camera offset, uniform in +-this per axis, m")
    p.add_argument("--threads", type=positive_int("--threads"), default=1, help="torch threads")
    p.add_argument("--out", type=Path, default=None, help="also write the numbers to this JSON file")
    a = p.parse_args(argv)
    lo, hi = split_range("val")
    a.first_seed = lo + 2000 if a.first_seed is None else a.first_seed
    if not (lo <= a.first_seed and a.first_seed + a.cities <= hi):
        p.error(f"--first-seed/--cities: seeds {a.first_seed}..{a.first_seed + a.cities - 1} are not all "
                f"validation seeds ({lo}..{hi - 1}); choosing weights on test or training cities would be unfair")
    if not a.weights.is_file():
        p.error(f"--weights: no such file {a.weights}")
    try:
        a.heights = floats(len(a.heights.split(",")), "--heights")(a.heights) if a.heights else \
            {"far": [80.0, 110.0], "near": [10.0, 25.0]}[a.expert]
    except argparse.ArgumentTypeError as e:
        p.error(str(e))
    if any(h <= 0 for h in a.heights):
        p.error("--heights: every height must be above the pad (> 0 m)")
    return a


def main(argv=None) -> dict:
    a = parse_args(argv)
    res = measure(a.expert, a.weights, a.heights, range(a.first_seed, a.first_seed + a.cities), a.offset_m, a.threads)
    for h, r in res.items():
        print(f"{a.expert} at {h} m: {r['frames']} frames, mean IoU {r['mean_iou']:.3f}, IoU >= 0.7 in "
              f"{r['share_iou_0.7']:.3f}, >= 0.8 in {r['share_iou_0.8']:.3f}, no box {r['no_box']}, "
              f"size ratio {r['size_ratio']:.3f}")
    if a.out:
        a.out.write_text(json.dumps({"expert": a.expert, "weights": str(a.weights), "first_seed": a.first_seed,
                                     "cities": a.cities, "heights": res}, indent=1) + "\n")
    return res


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    main()
