"""Render a scale-specialised YOLO dataset from the project's own city scene.

    python -m experiments.make_dataset --regime far|near --n N --out DIR [--split train|val|test]

Writes ``DIR/images/*.png`` (448x448 frames from the sim's own camera),
``DIR/labels/*.txt`` (YOLO: ``0 cx cy w h`` normalised to the frame; empty
for pad-free images), ``DIR/data.yaml`` and ``DIR/manifest.jsonl`` (per
image: altitude above the pad, scene seed, weather, pose, box in pixels,
and the boxes of decoy roofs in view, which the trainer uses to aim crops).
A hard-negative set (pad-free frames looking at decoys) for fine-tuning:

    python -m experiments.make_dataset --regime near --n 1500 --out data/near_hard \
        --negative-fraction 1 --decoy-share 0.9 --first-scene-seed 170000

Regimes (height of the camera above the pad's roof, m):
far 40-130 (small pads), near 3-50 (large pads). Frames are stored at the
camera's 448x448; each expert resizes them to its own input (832 or 512)
exactly as it resizes live frames (``detector.expert.preprocess``).

Scene seeds are split so that nothing seen in training is ever tested on:
train, validation and test draw from disjoint ranges, and the closed-loop
landing trials use seeds below :data:`TRIAL_SEEDS_END`, which no split uses.
"""
from __future__ import annotations

import argparse
import json
import logging
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from common.argtypes import interval, non_negative_int, positive_int, unit_interval
from world.camera import CameraModel, Renderer, Weather, pad_box
from world.scene import SceneConfig, make_scene

log = logging.getLogger("make_dataset")

REGIMES = {"far": (40.0, 130.0), "near": (3.0, 50.0)}  # height above the pad, m
TRIAL_SEEDS_END = 10_000  # landing trials use scene seeds 0..9999
SPLIT_SEEDS = {"train": 100_000, "val": 200_000, "test": 300_000}  # first scene seed of each split
NEGATIVE_FRACTION = 0.25  # share of pad-free frames (decoys and clutter only)
DECOY_SHARE = 0.6  # share of pad-free frames aimed at a decoy roof (the rest: clutter away from the pad)
IMAGES_PER_SCENE = 12
MAX_OCCLUSION = 0.5  # the scene's bound on the covered share of the pad (world.scene.SceneConfig.occlusion)
MIN_VISIBLE = 0.3  # a pad cut by the frame edge is labelled if this much of its box is inside


@dataclass
class Sample:
    image: np.ndarray  # (448, 448, 3) uint8 RGB
    box: tuple | None  # (u, v, w, h) px or None when the pad is not in view
    meta: dict


WEATHER_KINDS = ("clear", "haze", "dusk", "noise", "night", "rain", "glare")  # what a frame may be drawn as
DEFAULT_WEATHERS = ("clear", "haze", "dusk", "noise")  # the shipped sets' mix, drawn 0.4 / 0.2 / 0.2 / 0.2
DEFAULT_P = (0.4, 0.2, 0.2, 0.2)
NIGHT_LIGHTS = (0, 8, 12, 16, 20, 24)  # lit perimeter lights a night frame's pad has (0: unlit), drawn uniformly


def random_weather(rng: np.random.Generator, kinds: tuple[str, ...] = DEFAULT_WEATHERS) -> tuple[str, Weather]:
    """Lighting, haze, noise, blur and exposure drawn for one frame, its kind from ``kinds`` (the default
    mix at its own odds, any other list uniformly). Night, rain and glare are drawn around, not at, the
    benchmark's presets (world.camera.WEATHER_PRESETS): darker and brighter nights, lit and unlit pads, light
    and heavy rain, weaker and stronger flare, shadow bands across the pad or none."""
    p = DEFAULT_P if tuple(kinds) == DEFAULT_WEATHERS else None
    kind = rng.choice(list(kinds), p=p)
    w = Weather(light=rng.uniform(0.8, 1.15), noise=rng.uniform(0.5, 4), exposure=rng.uniform(0.85, 1.2),
                blur_px=rng.choice([0.0, rng.uniform(1.5, 4.0)], p=[0.7, 0.3]), shadow=rng.uniform(0.25, 0.55))
    if kind == "haze":
        w = replace(w, haze=rng.uniform(4, 14))
    elif kind == "dusk":
        w = replace(w, light=rng.uniform(0.45, 0.7), tint=(1.08, 0.86, 0.7))
    elif kind == "noise":
        w = replace(w, noise=rng.uniform(6, 12))
    elif kind == "night":
        w = replace(w, light=rng.uniform(0.08, 0.3),
                    tint=(rng.uniform(0.7, 0.95), rng.uniform(0.82, 0.98), rng.uniform(1.0, 1.25)),
                    noise=rng.uniform(6, 14), exposure=rng.uniform(1.1, 1.8), shadow=rng.uniform(0.05, 0.2),
                    pad_lights=int(rng.choice(NIGHT_LIGHTS)))
    elif kind == "rain":
        w = replace(w, light=rng.uniform(0.65, 0.95), haze=rng.uniform(2, 9), haze_rgb=(150, 155, 160),
                    noise=rng.uniform(2, 6), contrast=rng.uniform(0.5, 0.85), rain=int(rng.integers(40, 261)),
                    droplets=int(rng.integers(0, 9)))
    elif kind == "glare":
        w = replace(w, light=rng.uniform(0.95, 1.2), exposure=rng.uniform(1.0, 1.4), shadow=rng.uniform(0.45, 0.7),
                    flare=rng.uniform(0.3, 1.0),
                    pad_shadow=float(rng.choice([0.0, rng.uniform(0.3, 0.75)], p=[0.25, 0.75])))
    return str(kind), w


def weather_kinds(text: str) -> tuple[str, ...]:
    """``--weathers`` as a tuple of kinds; ValueError naming a kind that is not one."""
    kinds = tuple(k.strip() for k in text.split(","))
    bad = [k for k in kinds if k not in WEATHER_KINDS]
    if bad or not kinds:
        raise ValueError(f"{text!r}: expected a comma-separated list of {', '.join(WEATHER_KINDS)}")
    return kinds


def occlusion_range(name: str):
    """A parser of ``LO,HI``: the range of the pad's covered share, within 0..MAX_OCCLUSION."""
    pair = interval(name)

    def parse(text: str) -> list[float]:
        lo, hi = pair(text)
        if lo < 0 or hi > MAX_OCCLUSION:
            raise argparse.ArgumentTypeError(f"{name}: {text!r} is outside 0..{MAX_OCCLUSION}")
        return [lo, hi]
    return parse


class SampleSource:
    """Draws frames of one regime from a stream of scene seeds."""

    def __init__(self, regime: str, first_seed: int, rng: np.random.Generator, cam: CameraModel = CameraModel(),
                 altitude_m: tuple[float, float] | None = None, negative_fraction: float = NEGATIVE_FRACTION,
                 decoy_share: float = DECOY_SHARE, weathers: tuple[str, ...] = DEFAULT_WEATHERS,
                 occlusion: tuple[float, float] | None = None):
        if regime not in REGIMES and altitude_m is None:
            raise ValueError(f"unknown regime {regime!r}; expected one of {tuple(REGIMES)}")
        self.regime, self.rng, self.cam = regime, rng, cam
        self.altitude_m = altitude_m or REGIMES[regime]
        self.negative_fraction, self.decoy_share, self.weathers = negative_fraction, decoy_share, tuple(weathers)
        self.occlusion = occlusion  # share of the pad covered, drawn per city from this range (None: uncovered)
        self.seed, self.used = first_seed - 1, IMAGES_PER_SCENE
        self.share: float | None = None  # this city's covered share (None: uncovered)
        self.renderer = None

    def _scene(self):
        if self.used >= IMAGES_PER_SCENE:
            self.seed += 1
            pad_xy = tuple(self.rng.uniform(-150, 150, 2))
            # drawn only when asked: without it every other set's frames stay what they were, bit for bit
            if self.occlusion:
                self.share = float(self.rng.uniform(*self.occlusion))
            cfg = None if self.share is None else SceneConfig(occlusion=self.share)
            self.renderer = Renderer(make_scene(self.seed, pad_xy, cfg), self.cam, noise_seed=self.seed)
            self.used = 0
        self.used += 1
        return self.renderer

    def draw(self, negative: bool | None = None) -> Sample:
        r = self._scene()
        rng = self.rng
        negative = rng.random() < self.negative_fraction if negative is None else negative
        lo, hi = self.altitude_m
        for _ in range(50):
            pose, h = self._pose(r.scene, lo, hi, negative)
            box = pad_box(r.scene.pad, pose, self.cam, MIN_VISIBLE)
            partial = box is None and pad_box(r.scene.pad, pose, self.cam, 0.0) is not None
            partial |= box is not None and pad_hidden(r.scene, pose[:3])
            if (box is None) == negative and not partial:
                break
        kind, weather = random_weather(rng, self.weathers)
        img = r.render(pose, weather, rng)
        meta = {"regime": self.regime, "scene_seed": self.seed, "altitude_m": round(h, 3), "weather": kind,
                "pose": [round(float(p), 4) for p in pose], "pad_style": r.scene.pad.style,
                "box_px": None if box is None else [round(float(b), 2) for b in box],
                "decoy_boxes_px": [[round(float(b), 2) for b in d] for d in decoy_boxes(r.scene, pose, self.cam)]}
        if self.share is not None:
            meta["occlusion"] = round(self.share, 4)
        return Sample(img, box, meta)

    def _pose(self, scene, lo, hi, negative):
        """A camera pose at height ``lo..hi`` above the pad roof (log-uniform)."""
        rng, pad = self.rng, scene.pad
        h = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
        reach = h * np.tan(np.radians(self.cam.fov_deg) / 2)  # half-width of the view at the pad, m
        if negative and scene.decoys and rng.random() < self.decoy_share:
            d = scene.decoys[int(rng.integers(len(scene.decoys)))]
            cx, cy = d.x + rng.uniform(-0.5, 0.5) * reach, d.y + rng.uniform(-0.5, 0.5) * reach
        elif negative:
            ang = rng.uniform(0, 2 * np.pi)
            dist = rng.uniform(1.6, 2.5) * reach + pad.size
            cx, cy = pad.x + dist * np.cos(ang), pad.y + dist * np.sin(ang)
        else:
            cx, cy = pad.x + rng.uniform(-0.85, 0.85) * reach, pad.y + rng.uniform(-0.85, 0.85) * reach
        # Height is above whatever lies below (the pad roof for positives), so
        # a low pad-free view never puts the camera inside a building.
        ground = pad.z if not negative else max(scene.surface_height(cx, cy), pad.z)
        tilt = np.clip(rng.normal(0, np.radians(5), 2), -np.radians(15), np.radians(15))
        return (cx, cy, ground + h, tilt[0], tilt[1], rng.uniform(-np.pi, np.pi)), h


def decoy_boxes(scene, pose, cam: CameraModel) -> list[tuple]:
    """Boxes (u, v, w, h) px of the decoy markings in view (at least half inside the frame).

    Not labels (a decoy is not a helipad): the trainer centres some crops of
    pad-free frames on them, so the hard negatives are not cropped away.
    """
    boxes = (pad_box(d, pose, cam, 0.5) for d in scene.decoys)
    return [b for b in boxes if b is not None]


def pad_hidden(scene, cam_xyz, samples: int = 9) -> bool:
    """True when a taller building stands between the camera and part of the pad
    (the centre or any of a few outline points): such a frame is neither a
    clean positive nor a negative, so it is drawn again."""
    pad = scene.pad
    pts = np.vstack([[pad.x, pad.y, pad.z], pad.outline[:: max(1, len(pad.outline) // (samples - 1))]])
    b = scene.buildings[scene.buildings[:, 4] > pad.z + 0.05]
    if not len(b):
        return False
    c = np.asarray(cam_xyz, float)
    for p in pts:
        d = p - c
        # Slab test of the segment c + s d (0 < s < 1) against every box [x0,x1]x[y0,y1]x[0,h].
        with np.errstate(divide="ignore", invalid="ignore"):
            lo = np.stack([(b[:, 0] - c[0]) / d[0], (b[:, 1] - c[1]) / d[1], np.full(len(b), -c[2] / d[2])], 1)
            hi = np.stack([(b[:, 2] - c[0]) / d[0], (b[:, 3] - c[1]) / d[1], (b[:, 4] - c[2]) / d[2]], 1)
        t0 = np.nanmax(np.minimum(lo, hi), axis=1)
        t1 = np.nanmin(np.maximum(lo, hi), axis=1)
        if ((t0 < t1) & (t1 > 0) & (t0 < 0.999)).any():
            return True
    return False


def label_line(box, cam: CameraModel) -> str:
    u, v, w, h = box
    return f"0 {u / cam.width:.6f} {v / cam.height:.6f} {w / cam.width:.6f} {h / cam.height:.6f}\n"


def split_range(split: str) -> tuple[int, int]:
    """Scene seeds ``[lo, hi)`` that belong to ``split`` (up to the next split's first seed)."""
    lo = SPLIT_SEEDS[split]
    return lo, min([v for v in SPLIT_SEEDS.values() if v > lo], default=lo + 100_000)


def write_dataset(regime: str, n: int, out: Path, split: str = "train", seed: int = 0, first_scene_seed: int | None = None,
                  altitude_m: tuple[float, float] | None = None, negative_fraction: float = NEGATIVE_FRACTION,
                  decoy_share: float = DECOY_SHARE, weathers: tuple[str, ...] = DEFAULT_WEATHERS,
                  occlusion: tuple[float, float] | None = None) -> Path:
    """Render ``n`` frames of ``regime`` into ``out`` (YOLO layout); returns ``out``.

    ``altitude_m`` overrides the regime's height range (m above the pad);
    ``negative_fraction`` and ``decoy_share`` set how many frames are
    pad-free and how many of those look at a decoy (1 and 1: a hard-negative set);
    ``weathers`` the kinds of conditions drawn (:func:`random_weather`);
    ``occlusion`` (lo, hi): the share of each city's pad covered by parked vehicles or equipment.
    """
    cam = CameraModel()
    first = SPLIT_SEEDS[split] + (0 if regime == "far" else 50_000) if first_scene_seed is None else first_scene_seed
    src = SampleSource(regime, first, np.random.default_rng([seed, first]), cam, altitude_m, negative_fraction,
                       decoy_share, weathers, occlusion)
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "labels").mkdir(parents=True, exist_ok=True)
    with open(out / "manifest.jsonl", "w") as manifest:
        for i in tqdm(range(n), desc=f"{regime}/{split}", unit="img"):
            s = src.draw()
            name = f"{regime}_{split}_{i:06d}"
            cv2.imwrite(str(out / "images" / f"{name}.png"), s.image[..., ::-1])
            (out / "labels" / f"{name}.txt").write_text("" if s.box is None else label_line(s.box, cam))
            manifest.write(json.dumps({"image": f"images/{name}.png", **s.meta}) + "\n")
    (out / "data.yaml").write_text(
        f"# {regime} regime, {split} split, scene seeds {first}..{src.seed}\n"
        f"path: {out.resolve()}\n{split}: images\nnames:\n  0: helipad\nnc: 1\n"
        f"frame_size: [{cam.width}, {cam.height}]\nregime: {regime}\naltitude_m: {list(src.altitude_m)}\n"
        f"negative_fraction: {negative_fraction}\ndecoy_share: {decoy_share}\n"
        + ("" if tuple(weathers) == DEFAULT_WEATHERS else f"weathers: [{', '.join(weathers)}]\n")
        + ("" if not occlusion else f"occlusion: [{occlusion[0]}, {occlusion[1]}]\n"))
    log.info("wrote %d images to %s (scene seeds %d..%d)", n, out, first, src.seed)
    return out


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m experiments.make_dataset", description=__doc__.splitlines()[0])
    p.add_argument("--regime", required=True, choices=tuple(REGIMES), help="far (40-130 m) or near (3-50 m)")
    p.add_argument("--n", required=True, type=positive_int("--n"), help="number of images")
    p.add_argument("--out", required=True, type=Path, help="output directory")
    p.add_argument("--split", default="train", choices=tuple(SPLIT_SEEDS), help="which disjoint scene-seed range")
    p.add_argument("--seed", type=non_negative_int("--seed"), default=0, help="random seed of poses and weather")
    p.add_argument("--first-scene-seed", type=non_negative_int("--first-scene-seed"), default=None,
                   help="first scene seed (default: the split's own range); must not overlap another split's scenes")
    p.add_argument("--altitude-m", type=interval("--altitude-m"), default=None, metavar="LO,HI",
                   help="height range above the pad, m (default: the regime's)")
    p.add_argument("--negative-fraction", type=unit_interval("--negative-fraction"), default=NEGATIVE_FRACTION,
                   help="share of pad-free frames, 0..1")
    p.add_argument("--decoy-share", type=unit_interval("--decoy-share"), default=DECOY_SHARE,
                   help="share of the pad-free frames aimed at a decoy roof, 0..1")
    p.add_argument("--weathers", default=",".join(DEFAULT_WEATHERS), metavar="LIST",
                   help=f"kinds of conditions drawn per frame, comma-separated, of {', '.join(WEATHER_KINDS)} "
                        "(default clear,haze,dusk,noise at 0.4/0.2/0.2/0.2; any other list uniformly)")
    p.add_argument("--occlusion", type=occlusion_range("--occlusion"), default=None, metavar="LO,HI",
                   help=f"share of the pad covered by parked vehicles or equipment, drawn per city, 0..{MAX_OCCLUSION} "
                        "(default: none)")
    a = p.parse_args(argv)
    try:
        a.weathers = weather_kinds(a.weathers)
    except ValueError as e:
        p.error(f"--weathers: {e}")
    lo, hi = split_range(a.split)
    if a.first_scene_seed is not None and not lo <= a.first_scene_seed < hi:
        p.error(f"--first-scene-seed {a.first_scene_seed} is outside the {a.split} split's scene seeds {lo}..{hi - 1}")
    if a.altitude_m and a.altitude_m[0] <= 0:
        p.error(f"--altitude-m must be above 0 m, got {a.altitude_m[0]}")
    return a


def main(argv=None) -> None:
    a = parse_args(argv)
    write_dataset(a.regime, a.n, a.out, a.split, a.seed, a.first_scene_seed, a.altitude_m, a.negative_fraction,
                  a.decoy_share, a.weathers, a.occlusion)


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    main()
