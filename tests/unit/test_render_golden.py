"""The renderer's pixels do not move: golden frames (issue 14 §4: a faster renderer, the same pixels).

Twelve frames over three cities, every weather preset, from 120 m down to
0.6 m above a roof (where polygons cross the near plane and are clipped),
tilted and level, are hashed (sha256 of the RGB bytes) and compared with
``golden_frames.json``, written by the renderer as it was before it was made
faster (the frames themselves are not stored: a failure names the case and
its new hash). Each case renders with a random stream of its own, so the
cases do not depend on their order.

    python -m tests.unit.test_render_golden --write   # only for a deliberate change of the picture
"""
from __future__ import annotations

import hashlib
import json
import sys
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest

from world.camera import WEATHER_PRESETS, CameraModel, Renderer
from world.scene import make_scene

GOLDEN = Path(__file__).with_name("golden_frames.json")
# (name, scene seed, offset from the pad (dx, dy, height above the pad), roll, pitch, yaw (rad), weather)
CASES = [
    ("high_clear", 0, (12.0, -8.0, 120.0), 0.0, 0.0, 0.3, "clear"),
    ("high_tilted_haze", 0, (-20.0, 15.0, 90.0), 0.05, -0.04, 1.1, "haze"),
    ("mid_dusk_shadows", 3, (6.0, 4.0, 45.0), -0.03, 0.02, 2.0, "dusk"),
    ("mid_noise_blur", 3, (-3.0, 9.0, 30.0), 0.0, 0.05, -0.7, "noise"),
    ("low_night_lights", 11, (1.0, -1.5, 12.0), 0.02, 0.0, 0.4, "night"),
    ("low_rain", 11, (-2.0, 0.5, 8.0), 0.0, -0.03, 2.9, "rain"),
    ("low_glare", 0, (0.5, 0.8, 6.0), 0.04, 0.04, -1.8, "glare"),
    ("touchdown_clear", 0, (0.2, -0.3, 0.6), 0.0, 0.0, 0.0, "clear"),
    ("touchdown_tilted", 3, (-0.4, 0.2, 1.0), 0.08, -0.06, 1.3, "clear"),
    ("beside_building", 3, (25.0, -30.0, 4.0), 0.3, 0.25, 0.9, "dusk"),
    ("far_off_pad", 11, (-60.0, 45.0, 70.0), -0.06, 0.05, -2.4, "glare"),
    ("horizon_tilt", 0, (10.0, 10.0, 20.0), 0.6, 0.4, 0.0, "clear"),
]


@lru_cache(maxsize=None)
def _renderer(seed: int) -> Renderer:
    return Renderer(make_scene(seed), CameraModel())


def frame(case) -> np.ndarray:
    name, seed, (dx, dy, h), roll, pitch, yaw, weather = case
    r = _renderer(seed)
    pad = r.scene.pad
    pose = (pad.x + dx, pad.y + dy, pad.z + h, roll, pitch, yaw)
    return r.render(pose, WEATHER_PRESETS[weather], np.random.default_rng(sum(map(ord, name))))


def digest(img: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(img).tobytes()).hexdigest()


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_the_frame_is_the_golden_one(case):
    golden = json.loads(GOLDEN.read_text())
    img = frame(case)
    assert img.shape == (448, 448, 3) and img.dtype == np.uint8
    assert digest(img) == golden[case[0]], f"{case[0]}: the rendered frame changed (new sha256 {digest(img)})"


def random_poses(pad, n: int, seed: int) -> np.ndarray:
    """``n`` poses within 80 m of ``pad``, 0.3-130 m above it, tilted up to 0.7 rad, any heading."""
    rng = np.random.default_rng(seed)
    return np.stack([pad.x + rng.uniform(-80, 80, n), pad.y + rng.uniform(-80, 80, n), pad.z + rng.uniform(0.3, 130, n),
                     rng.uniform(-0.7, 0.7, n), rng.uniform(-0.7, 0.7, n), rng.uniform(-np.pi, np.pi, n)], 1)


@pytest.mark.parametrize("seed", [3, 17])
def test_leaving_out_the_polygons_that_miss_the_image_changes_no_pixel(seed, monkeypatch):
    """The renderer skips polygons whose vertices all lie outside the image (after it has cut its
    fill runs); drawing them as well must give the same bytes, from any pose."""
    r = Renderer(make_scene(seed), CameraModel())
    poses = random_poses(r.scene.pad, 40, seed)
    skipped = [r.render(p, WEATHER_PRESETS["dusk"], np.random.default_rng(i)) for i, p in enumerate(poses)]
    monkeypatch.setattr(Renderer, "_on_image", lambda self, hi, lo: np.ones(len(hi), bool))
    for i, p in enumerate(poses):
        drawn = r.render(p, WEATHER_PRESETS["dusk"], np.random.default_rng(i))
        same = np.array_equal(skipped[i], drawn)
        assert same, f"pose {np.round(p, 2).tolist()}: {np.count_nonzero(skipped[i] != drawn)} values differ"


def test_every_case_has_a_golden_frame():
    assert sorted(json.loads(GOLDEN.read_text())) == sorted(c[0] for c in CASES)


if __name__ == "__main__" and sys.argv[1:] == ["--write"]:
    GOLDEN.write_text(json.dumps({c[0]: digest(frame(c)) for c in CASES}, indent=1) + "\n")
    print(f"wrote {GOLDEN}")
