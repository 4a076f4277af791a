"""The benchmark's scene variations: twin pad, occlusion, held-out pad styles (world.scene.SceneConfig)."""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from world.camera import WEATHER_PRESETS, CameraModel, Renderer, pad_box, project
from world.scene import HELD_OUT_STYLES, PAD_STYLES, SceneConfig, make_scene

CAM = CameraModel()
PAD_XY = (-80.0, 75.0)
NO_NOISE = dataclasses.replace(WEATHER_PRESETS["clear"], noise=0.0)


def frame(scene, pose):
    return Renderer(scene, CAM, noise_seed=1).render(pose, NO_NOISE, np.random.default_rng(0))


def test_without_variations_the_city_is_the_same_polygon_for_polygon():
    a, b = make_scene(21, PAD_XY), make_scene(21, PAD_XY, SceneConfig(twin_pad=False, occlusion=0.0, pad_style=""))
    assert len(a.polys) == len(b.polys) and all(np.array_equal(p[0], q[0]) and p[1:] == q[1:]
                                                for p, q in zip(a.polys, b.polys))


@pytest.mark.parametrize("seed", [3, 21, 404, 9001])
def test_the_twin_pad_is_a_genuine_pad_30_to_70_m_away_and_in_view_from_100_m(seed):
    plain, scene = make_scene(seed, PAD_XY), make_scene(seed, PAD_XY, SceneConfig(twin_pad=True))
    twin, pad = scene.twin, scene.pad
    assert twin is not None and twin.style == pad.style and twin.size == pad.size
    assert 30.0 <= np.hypot(twin.x - pad.x, twin.y - pad.y) <= 70.0
    assert twin.z == pytest.approx(scene.surface_height(twin.x, twin.y))
    pose = (pad.x, pad.y, pad.z + 100.0, 0.0, 0.0, 0.0)
    u, v = project(np.array([[twin.x, twin.y, twin.z]]), pose, CAM)[0]
    assert 0 <= u < CAM.width and 0 <= v < CAM.height, "the twin is out of view from 100 m"
    assert pad_box(twin, pose, CAM) is not None
    # the rest of the city: the pad and the decoys where they were
    assert (plain.pad.x, plain.pad.style, plain.pad.size) == (pad.x, pad.style, pad.size)
    assert [(d.x, d.y, d.style) for d in plain.decoys] == [(d.x, d.y, d.style) for d in scene.decoys]


@pytest.mark.parametrize("seed, share", [(5, 0.1), (21, 0.2), (404, 0.3), (7, 0.25)])
def test_occlusion_covers_the_asked_share_of_the_pads_pixels(seed, share):
    plain, scene = make_scene(seed, PAD_XY), make_scene(seed, PAD_XY, SceneConfig(occlusion=share))
    pad = plain.pad
    pose = (pad.x, pad.y, pad.z + 12.0, 0.0, 0.0, 0.0)  # straight down: pixels are proportional to area
    # the marking's footprint in the image, from its outline (circle or square)
    outline = project(pad.outline, pose, CAM)
    mask = np.zeros((CAM.height, CAM.width), np.uint8)
    cv2.fillPoly(mask, [np.round(outline).astype(np.int32)], 1)
    changed = (np.abs(frame(plain, pose).astype(int) - frame(scene, pose).astype(int)).sum(-1) > 0) & (mask > 0)
    got = changed.sum() / mask.sum()
    assert got == pytest.approx(share, abs=0.04), f"covered {got:.3f} of the pad, asked {share}"


@pytest.mark.parametrize("style", HELD_OUT_STYLES)
def test_held_out_styles_render_a_labelled_pad_and_no_training_set_draws_them(style):
    assert style not in PAD_STYLES
    scene = make_scene(33, PAD_XY, SceneConfig(pad_style=style))
    pad = scene.pad
    pose = (pad.x + 1.0, pad.y, pad.z + 15.0, 0.0, 0.0, 0.0)
    box = pad_box(pad, pose, CAM)
    img = frame(scene, pose)
    u, v, w, h = box
    inside = img[int(v - h / 4):int(v + h / 4), int(u - w / 4):int(u + w / 4)]
    assert inside.std() > 20, "no marking inside the pad's box"
    with pytest.raises(ValueError, match="pad style"):
        make_scene(33, PAD_XY, SceneConfig(pad_style="banana"))
