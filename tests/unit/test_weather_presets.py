"""The benchmark's weather presets (night, rain, glare): each does what it says, and only that."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from common.messages import WEATHERS, ResetRequest
from world.camera import WEATHER_PRESETS, CameraModel, Renderer, project
from world.scene import make_scene

CAM = CameraModel()


@pytest.fixture(scope="module")
def view():
    scene = make_scene(7, (-80.0, 75.0))
    pad = scene.pad
    return Renderer(scene, CAM, noise_seed=1), (pad.x + 3.0, pad.y - 2.0, pad.z + 20.0, 0.0, 0.0, 0.3)


def render(view, name, seed=0, **change):
    r, pose = view
    return r.render(pose, dataclasses.replace(WEATHER_PRESETS[name], **change), np.random.default_rng(seed))


def test_every_preset_is_a_weather_a_trial_may_ask_for():
    assert set(WEATHER_PRESETS) == set(WEATHERS)
    for w in WEATHERS:
        ResetRequest(trial="t", weather=w).validate("k")


@pytest.mark.parametrize("name", ["night", "rain", "glare"])
def test_a_preset_is_a_function_of_the_frame_seed(view, name):
    assert np.array_equal(render(view, name, 3), render(view, name, 3))
    assert not np.array_equal(render(view, name, 3), render(view, name, 4))


def test_night_is_dark_and_noisy_with_the_pads_perimeter_lit_green(view):
    clear, night = render(view, "clear").astype(float), render(view, "night").astype(float)
    assert night.mean() < 0.35 * clear.mean()
    r, pose = view
    ring = r._pad_world_ring(16, 1.08)
    lit = 0
    for u, v in project(ring, pose, CAM):
        u, v = int(u), int(v)
        if 2 <= u < CAM.width - 2 and 2 <= v < CAM.height - 2:
            px = night[v - 1:v + 2, u - 1:u + 2]
            lit += bool((px[..., 1] > px[..., 0] + 60).any())
    assert lit >= 12, f"only {lit} of 16 perimeter lights lit"
    dark = render(view, "night", pad_lights=0).astype(float)
    green = (night[..., 1] - night[..., 0] > 60).sum()
    assert green > 10 * max(1, (dark[..., 1] - dark[..., 0] > 60).sum())


def test_rain_lowers_contrast_and_draws_streaks(view):
    clear, rain = render(view, "clear").astype(float), render(view, "rain").astype(float)
    assert rain.std() < 0.8 * clear.std()
    dry = render(view, "rain", rain=0).astype(float)
    assert np.abs(rain - dry).max() > 30 and (np.abs(rain - dry).sum(-1) > 20).mean() > 0.01


def test_glare_overexposes_patches_and_lays_a_shadow_across_the_pad(view):
    clear, glare = render(view, "clear"), render(view, "glare")
    assert (glare.min(-1) >= 250).mean() > 3 * max((clear.min(-1) >= 250).mean(), 0.001)
    no_band = render(view, "glare", pad_shadow=0.0).astype(float)
    darker = (no_band - glare.astype(float)).sum(-1) > 60
    assert darker.sum() > 200, "no shadow band"
    r, pose = view
    u, v = project(np.array([[r.scene.pad.x, r.scene.pad.y, r.scene.pad.z]]), pose, CAM)[0]
    ys, xs = np.nonzero(darker)
    assert np.hypot(xs - u, ys - v).min() < 0.2 * CAM.width, "the band does not cross the pad"
