"""The downward camera, measured from rendered pixels against the pinhole model.

The pad is found in a picture by rendering the scene twice with noise off:
as it is, and with the pad's marking polygons recoloured to the roof under
them. Pixels that change by more than half the ring-to-roof contrast are the
pad (an anti-aliased edge pixel counts when at least half covered), so the
measured extent is good to about a pixel and comes from the picture alone.
"""
from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
import pytest

from world.camera import (WEATHER_PRESETS, CameraModel, Renderer, Weather, pad_box, project,
                                 world_to_camera)
from world.scene import Pad, Scene, make_scene

CIRCLE_SEED = 3  # circle_h pad, 10.9 m: its extent does not depend on its rotation
SQUARE_SEED = 0  # square_h pad, rotated 77 deg
H_ONLY_SEED = 1  # h_only pad
NO_NOISE = Weather(noise=0.0)
CAM = CameraModel()


def marking_indices(scene: Scene, pad: Pad) -> list[int]:
    """Indices in ``scene.polys`` of the pad's marking: flat polygons just above its roof."""
    out = []
    for i, (verts, _rgb, _layer) in enumerate(scene.polys):
        z = verts[:, 2]
        centre = verts[:, :2].mean(0)
        if pad.z + 0.015 <= z.min() and z.max() <= pad.z + 0.06 and \
                math.hypot(centre[0] - pad.x, centre[1] - pad.y) < pad.size:
            out.append(i)
    return out


def roof_rgb(scene: Scene, pad: Pad) -> tuple[int, int, int]:
    """Colour of the roof the pad is painted on."""
    for verts, rgb, _ in scene.polys:
        if np.allclose(verts[:, 2], pad.z + 0.01) and verts[:, 0].min() < pad.x < verts[:, 0].max() \
                and verts[:, 1].min() < pad.y < verts[:, 1].max():
            return rgb
    raise AssertionError("no roof under the pad")


def recoloured(scene: Scene, indices: list[int], rgb) -> Scene:
    polys = list(scene.polys)
    for i in indices:
        polys[i] = (polys[i][0], rgb, polys[i][2])
    return dataclasses.replace(scene, polys=polys)


@dataclasses.dataclass
class PadView:
    """A scene plus what is needed to find its pad (or a part of it) in a picture."""

    scene: Scene
    with_pad: Renderer
    without: Renderer
    contrast: int  # summed |RGB| difference of a fully covered edge pixel

    @classmethod
    def of(cls, seed: int, part: str = "marking") -> "PadView":
        scene = make_scene(seed)
        pad = scene.pad
        idx = marking_indices(scene, pad)
        assert len(idx) >= 2, f"seed {seed}: pad marking not found"
        # The outermost polygon drawn last at the rim: the ring (circle/square) or the deck square.
        edge_rgb = scene.polys[idx[1] if pad.style != "h_only" else idx[0]][1]
        background = roof_rgb(scene, pad)
        if part == "letter":  # the H alone, against the deck under it
            idx, background = idx[-1:], scene.polys[idx[0]][1]
            edge_rgb = scene.polys[idx[0]][1]
        without = recoloured(scene, idx, background)
        contrast = int(np.abs(np.subtract(edge_rgb, background)).sum())
        assert contrast > 60, "pad and roof colours too close to segment"
        return cls(scene, Renderer(scene, CAM), Renderer(without, CAM), contrast)

    def mask(self, pose) -> np.ndarray:
        a = self.with_pad.render(pose, NO_NOISE).astype(int)
        b = self.without.render(pose, NO_NOISE).astype(int)
        return np.abs(a - b).sum(-1) > 0.5 * self.contrast

    def extent(self, pose) -> tuple[float, float, float, float]:
        """Measured (u0, u1, v0, v1) edges of the pad in pixels (pixel i spans i..i+1)."""
        v, u = np.nonzero(self.mask(pose))
        assert len(u), f"pad not visible from {pose}"
        # Pixel i covers [i, i+1): the pinhole model's and the labels' convention.
        return u.min(), u.max() + 1.0, v.min(), v.max() + 1.0


@functools.lru_cache(maxsize=None)
def pad_view(seed: int, part: str = "marking") -> PadView:
    return PadView.of(seed, part)


@pytest.fixture(scope="module")
def circle() -> PadView:
    view = pad_view(CIRCLE_SEED)
    assert view.scene.pad.style == "circle_h"
    return view


def above(pad: Pad, h: float, roll=0.0, pitch=0.0, yaw=0.0, dx=0.0, dy=0.0):
    return (pad.x + dx, pad.y + dy, pad.z + h, roll, pitch, yaw)


def centre(ext) -> tuple[float, float]:
    u0, u1, v0, v1 = ext
    return (u0 + u1) / 2, (v0 + v1) / 2


# ----------------------------------------------------------------- geometry


def test_intrinsics_follow_the_field_of_view():
    assert CAM.fx == pytest.approx(224.0) and CAM.fy == CAM.fx and (CAM.cx, CAM.cy) == (224.0, 224.0)
    assert CameraModel(448, 448, 60.0).fx == pytest.approx(224.0 / math.tan(math.radians(30.0)))


@pytest.mark.parametrize("h", [20.0, 60.0, 110.0])
def test_pad_size_in_pixels_matches_the_pinhole_model(circle, h):
    pad = circle.scene.pad
    u0, u1, v0, v1 = circle.extent(above(pad, h))
    expected = CAM.fx * pad.size / h
    assert abs((u1 - u0) - expected) <= 2.0, f"width {u1 - u0} px, model {expected:.2f} px at {h} m"
    assert abs((v1 - v0) - expected) <= 2.0, f"height {v1 - v0} px, model {expected:.2f} px at {h} m"
    assert abs(centre((u0, u1, v0, v1))[0] - CAM.cx) <= 1.0 and abs(centre((u0, u1, v0, v1))[1] - CAM.cy) <= 1.0


@pytest.mark.parametrize("axis,sign", [("roll", +1), ("roll", -1), ("pitch", +1), ("pitch", -1)])
def test_a_ten_degree_tilt_moves_the_pad_where_the_model_says(circle, axis, sign):
    """Roll (right wing down +) swings the optical axis to the left, so the pad
    under the vehicle moves right (+u); pitch (nose up +) swings it forward,
    so the pad moves towards the image bottom (+v, image up being forward):
    fx tan(10 deg) = 39.5 px either way."""
    pad = circle.scene.pad
    h, tilt = 60.0, sign * math.radians(10.0)
    level = centre(circle.extent(above(pad, h)))
    tilted_pose = above(pad, h, **{axis: tilt})
    tilted = centre(circle.extent(tilted_pose))
    shift = CAM.fx * math.tan(abs(tilt))
    du, dv = tilted[0] - level[0], tilted[1] - level[1]
    if axis == "roll":
        assert du == pytest.approx(sign * shift, abs=1.0) and abs(dv) <= 1.0, (du, dv)
    else:
        assert dv == pytest.approx(sign * shift, abs=1.0) and abs(du) <= 1.0, (du, dv)
    # The model's own projection of the pad centre says the same.
    model = project(np.array([[pad.x, pad.y, pad.z]]), tilted_pose, CAM)[0]
    assert model == pytest.approx(np.array(tilted), abs=1.0)


@pytest.mark.parametrize("yaw,offset,expect", [
    (0.0, (0.0, 6.0), (-1, 0)),  # facing east, pad to the north = to the left: -u
    (0.0, (6.0, 0.0), (0, -1)),  # pad ahead: image top, -v
    (math.pi / 2, (0.0, 6.0), (0, -1)),  # facing north, pad ahead
    (math.pi / 2, (6.0, 0.0), (1, 0)),  # facing north, pad to the east = to the right: +u
])
def test_image_axes_follow_the_vehicle_axes(circle, yaw, offset, expect):
    """Image up = vehicle forward, image right = vehicle right, at fx d / h px."""
    pad = circle.scene.pad
    h = 40.0
    u, v = centre(circle.extent(above(pad, h, yaw=yaw, dx=-offset[0], dy=-offset[1])))
    d = CAM.fx * 6.0 / h
    assert u - CAM.cx == pytest.approx(expect[0] * d, abs=1.0)
    assert v - CAM.cy == pytest.approx(expect[1] * d, abs=1.0)


def test_world_to_camera_puts_the_ground_in_front_of_a_level_camera():
    pc = world_to_camera(np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]), (0, 0, 10.0, 0, 0, 0))
    assert pc[0] == pytest.approx([0, 0, 10.0])  # straight down the optical axis
    assert pc[1] == pytest.approx([0, -1.0, 10.0])  # east = forward = up in the image (-Y)
    assert pc[2] == pytest.approx([-1.0, 0, 10.0])  # north = left (-X)


POSES = [dict(h=20.0), dict(h=45.0, dx=3.0, dy=-2.0, roll=0.1, pitch=-0.05, yaw=0.7),
         dict(h=60.0, roll=math.radians(10.0)), dict(h=90.0, dx=-20.0, dy=15.0, yaw=-2.0),
         dict(h=8.0, dx=1.0, yaw=2.5, pitch=0.08)]


@pytest.mark.parametrize("seed", [CIRCLE_SEED, SQUARE_SEED])
@pytest.mark.parametrize("pose", POSES, ids=lambda p: f"h{p['h']:.0f}")
def test_pad_box_agrees_with_the_rendered_marking(seed, pose):
    """Each edge of the label box lies within 1.5 px of the rendered pad's edge,
    so the box drawn from the label covers the pad as it appears."""
    view = pad_view(seed)
    p = above(view.scene.pad, **pose)
    u, v, w, h = pad_box(view.scene.pad, p, CAM)
    box = (u - w / 2, u + w / 2, v - h / 2, v + h / 2)
    measured = view.extent(p)
    assert np.abs(np.subtract(box, measured)).max() <= 1.5, f"box {np.round(box, 2)} vs pixels {measured}"


def test_h_only_label_box_covers_the_letter():
    """For the bare-H style the label is the H's extent with a margin."""
    view = pad_view(H_ONLY_SEED, "letter")
    pad = view.scene.pad
    assert pad.style == "h_only"
    for pose in POSES[:3]:
        p = above(pad, **pose)
        u, v, w, h = pad_box(pad, p, CAM)
        u0, u1, v0, v1 = view.extent(p)
        assert u - w / 2 - 1.0 <= u0 and u1 <= u + w / 2 + 1.0 and v - h / 2 - 1.0 <= v0 and v1 <= v + h / 2 + 1.0


def test_pad_box_is_none_when_the_pad_is_out_of_view(circle):
    pad = circle.scene.pad
    assert pad_box(pad, above(pad, 20.0, dx=200.0), CAM) is None
    assert pad_box(pad, (pad.x, pad.y, pad.z - 5.0, 0, 0, 0), CAM) is None  # below the roof: behind
    # 18 m behind the pad: it sits across the top edge of the frame, and the box is clipped there.
    u, v, w, h = pad_box(pad, above(pad, 20.0, dx=-18.0), CAM)
    size = CAM.fx * pad.size / 20.0
    assert v - h / 2 == pytest.approx(0.0) and h < size - 20 and w == pytest.approx(size, abs=0.5)
    assert pad_box(pad, above(pad, 20.0, dx=-18.0), CAM, min_visible=0.9) is None


# ----------------------------------------------------------------- picture quality


def test_renders_are_deterministic_for_one_rng_seed(circle):
    pose = above(circle.scene.pad, 35.0, roll=0.03, yaw=1.0)
    w = WEATHER_PRESETS["noise"]
    other = Renderer(make_scene(CIRCLE_SEED), CAM)
    a = circle.with_pad.render(pose, w, np.random.default_rng(11))
    b = circle.with_pad.render(pose, w, np.random.default_rng(11))
    c = other.render(pose, w, np.random.default_rng(11))
    d = circle.with_pad.render(pose, w, np.random.default_rng(12))
    assert a.shape == (448, 448, 3) and a.dtype == np.uint8
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a, c)  # a second renderer of the same scene seed
    assert (a != d).any()  # the rng is what changes the noise


@pytest.mark.parametrize("h", [1.0, 1.5, 2.0])
def test_edges_stay_sharp_a_metre_above_the_pad(circle, h):
    """Facing along the pad's axis, the H's crossbar is a vertical strip whose
    edges sit at cx +- fx (0.05 size) / range. Each edge must go from deck to
    marking within 2 px (10-90 %), as a filled polygon does; a magnified
    texture would smear it over tens of pixels."""
    pad = circle.scene.pad
    img = circle.with_pad.render(above(pad, h, yaw=pad.yaw), NO_NOISE)
    row = img[int(CAM.cy)].astype(float).mean(-1)
    half = CAM.fx * 0.05 * pad.size / (h - 0.05)  # the letter is painted 5 cm above the roof
    for edge in (CAM.cx - half, CAM.cx + half):
        e = int(round(edge))
        inside = np.median(row[e - 15:e - 5] if edge > CAM.cx else row[e + 5:e + 15])
        outside = np.median(row[e + 5:e + 15] if edge > CAM.cx else row[e - 15:e - 5])
        step = inside - outside
        assert abs(step) > 100, "crossbar not found where the model puts it"
        window = row[e - 8:e + 9]
        transition = ((window - outside) / step > 0.1) & ((window - outside) / step < 0.9)
        assert transition.sum() <= 2, f"edge over {transition.sum()} px: {np.round(window)}"
        assert np.abs(np.diff(window)).max() >= 0.5 * abs(step)
        # The 50 % crossing is where the model says.
        frac = (window - outside) / step
        # between the centres (i + 0.5 and i + 1.5) of the two pixels it falls between
        crossing = e - 8 + np.flatnonzero(np.diff(np.sign(frac - 0.5)))[0] + 1.0
        assert crossing == pytest.approx(edge, abs=1.0)


def test_weather_presets_change_the_picture(circle):
    pose = above(circle.scene.pad, 80.0)
    grey = {name: circle.with_pad.render(pose, w, np.random.default_rng(1)).astype(float).mean(-1)
            for name, w in WEATHER_PRESETS.items()}
    clear = grey["clear"]
    assert grey["dusk"].mean() < 0.75 * clear.mean()  # darker
    assert grey["haze"].std() < 0.6 * clear.std()  # lower contrast...
    assert grey["haze"].mean() > clear.mean()  # ...washed towards the bright haze colour
    hf = {n: np.abs(np.diff(g, axis=1)).mean() for n, g in grey.items()}
    assert hf["noise"] > 1.5 * hf["clear"]  # grainier
    thick = circle.with_pad.render(pose, dataclasses.replace(WEATHER_PRESETS["haze"], haze=20.0),
                                   np.random.default_rng(1)).astype(float).mean(-1)
    assert thick.std() < grey["haze"].std()  # denser haze, less contrast
