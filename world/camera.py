"""The downward camera: a body-fixed pinhole that draws a :class:`Scene`.

Frames and conventions
----------------------
* World: x east, y north, z up (m). Vehicle pose: position and roll, pitch,
  yaw (rad; yaw 0 faces east, CCW; roll right-wing-down +; pitch nose-up +).
* Body: FLU (forward, left, up); ``R_world_body = Rz(yaw) Ry(-pitch) Rx(roll)``.
* Camera (OpenCV): X right, Y down, Z along the optical axis. It looks
  straight down the body's -up axis with image UP = vehicle FORWARD and image
  RIGHT = vehicle RIGHT, so ``X_c = -left, Y_c = -forward, Z_c = -up``.
* Pixels: ``u = fx X/Z + cx``, ``v = fy Y/Z + cy`` with
  ``fx = fy = (W/2) / tan(fov/2)``.

Every polygon is projected and filled at the frame's resolution (sub-pixel,
anti-aliased markings), so the picture is as sharp at 1 m as at 120 m.
Weather (light, haze, noise, blur, exposure) is applied after drawing.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from common.geometry import R_CAM_BODY, rotation_world_body, world_to_camera  # noqa: F401 (re-exported)
from world.scene import Scene

SHIFT = 4  # fractional bits of the fixed-point vertices handed to OpenCV
_ONE = 1 << SHIFT
_NEAR = 0.02  # near clipping plane, m
# A polygon whose vertices all lie this far outside the image leaves no pixel (anti-aliased edges
# reach one pixel beyond a vertex; the other pixel covers rounding), px.
_OFF_IMAGE_PX = 2.0


@dataclass(frozen=True)
class CameraModel:
    """Pinhole intrinsics. ``fov_deg`` is the horizontal field of view."""

    width: int = 448
    height: int = 448
    fov_deg: float = 90.0

    @property
    def fx(self) -> float:
        return (self.width / 2) / np.tan(np.radians(self.fov_deg) / 2)

    @property
    def fy(self) -> float:
        return self.fx

    @property
    def cx(self) -> float:
        return self.width / 2

    @property
    def cy(self) -> float:
        return self.height / 2


@dataclass(frozen=True)
class Weather:
    """Image conditions of a scenario (all unitless factors unless stated)."""

    light: float = 1.0  # overall brightness of the scene
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)  # per-channel colour of the light
    haze: float = 0.0  # haze density, 1/km: fraction of haze colour = 1 - exp(-haze * range_km)
    haze_rgb: tuple[int, int, int] = (200, 205, 212)
    noise: float = 2.0  # sensor noise standard deviation, grey levels
    exposure: float = 1.0  # camera gain
    blur_px_per_mps: float = 0.0  # motion blur length per m/s of image-plane motion at 1 m range... see blur_px
    blur_px: float = 0.0  # motion-blur streak length, px (set per frame by the sim from the motion)
    shadow: float = 0.45  # how much light a shadow takes away, 0..1
    # The robustness benchmark's conditions (all off by default: the frames above stay bit for bit).
    pad_lights: int = 0  # lit perimeter lights around the pad (rooftop TLOF lights, green), count; 0 = off
    contrast: float = 1.0  # < 1 pulls every pixel towards the frame's mean (rain, fog on the lens)
    rain: int = 0  # rain streaks per frame, count
    droplets: int = 0  # water drops on the lens: blurred discs, count per frame
    flare: float = 0.0  # over-exposed patches of a low sun, 0..1 (their strength)
    pad_shadow: float = 0.0  # a long shadow band across the pad (low sun behind a mast), light taken, 0..1


WEATHER_PRESETS = {
    "clear": Weather(),
    "haze": Weather(light=0.95, haze=9.0, noise=3.0),
    "dusk": Weather(light=0.55, tint=(1.08, 0.86, 0.7), noise=4.0, exposure=1.15, shadow=0.3),
    "noise": Weather(noise=9.0, blur_px=2.0),
    # Night: a dark, blue-tinted scene at high gain (strong sensor noise) with the pad's perimeter lit.
    "night": Weather(light=0.16, tint=(0.8, 0.9, 1.15), noise=11.0, exposure=1.4, shadow=0.1, pad_lights=16),
    # Rain: streaks, lower contrast, a wet haze and drops on the lens.
    "rain": Weather(light=0.8, haze=5.0, haze_rgb=(150, 155, 160), noise=4.0, contrast=0.65, rain=140, droplets=5),
    # Glare: a low sun; long shadows (one across the pad) and over-exposed patches.
    "glare": Weather(light=1.1, exposure=1.2, shadow=0.6, flare=0.9, pad_shadow=0.6),
}
LIGHT_RGB = (90, 255, 110)  # TLOF perimeter lights are green (ICAO Annex 14 vol. II)
LIGHT_RADIUS_M = 0.12  # a light's glowing disc, m


def solid(size: tuple[int, int], rgb) -> np.ndarray:
    """A (H, W, 3) uint8 frame of one colour. Filled row-wise: numpy broadcasts an RGB triple over a
    whole frame with an inner loop of three (~1.5 ms at 448x448), a whole row at a time in ~20 us."""
    h, w = size
    row = np.empty((w, 3), np.uint8)
    row[:] = rgb
    img = np.empty((h, w, 3), np.uint8)
    img.reshape(h, w * 3)[:] = row.reshape(w * 3)
    return img


def _corner_rows(starts: np.ndarray, counts: np.ndarray) -> list:
    """Polygons grouped by vertex count ``c``: (their indices, their vertex rows vertex-major: every
    polygon's first vertex, then every polygon's second, and so on, ``c``)."""
    out = []
    for c in np.unique(counts):
        polys = np.flatnonzero(counts == c)
        out.append((polys, (starts[polys][None, :] + np.arange(c)[:, None]).ravel(), int(c)))
    return out


def project(points: np.ndarray, pose, cam: CameraModel) -> np.ndarray:
    """(N,3) world points -> (N,2) pixel coordinates (points must be in front)."""
    pc = world_to_camera(points, pose)
    return np.stack([cam.fx * pc[:, 0] / pc[:, 2] + cam.cx, cam.fy * pc[:, 1] / pc[:, 2] + cam.cy], 1)


def clip_near(pc: np.ndarray, near: float = _NEAR) -> np.ndarray:
    """Sutherland-Hodgman clip of a camera-space polygon against Z >= near."""
    out = []
    n = len(pc)
    for i in range(n):
        a, b = pc[i], pc[(i + 1) % n]
        ina, inb = a[2] >= near, b[2] >= near
        if ina:
            out.append(a)
        if ina != inb:
            t = (near - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out) if out else np.zeros((0, 3))


class Renderer:
    """Draws one scene through one camera. Geometry is flattened once, so a
    frame costs one matrix product plus one fill per visible polygon."""

    def __init__(self, scene: Scene, cam: CameraModel = CameraModel(), noise_seed: int = 0):
        self.scene, self.cam = scene, cam
        polys = scene.polys
        self.counts = np.array([len(p[0]) for p in polys])
        self.starts = np.concatenate([[0], np.cumsum(self.counts)[:-1]])
        self.verts = np.concatenate([p[0] for p in polys])
        self.colors = [tuple(int(c) for c in p[1]) for p in polys]
        self.layers = np.array([p[2] for p in polys])
        n = len(polys)
        # Back-face culling needs the walls alone: their indices, outward normals and a point on each.
        walls = sorted(scene.wall_normals)
        self._walls = np.array(walls, np.int64)
        self._wall_normal = np.array([scene.wall_normals[k] for k in walls], float).reshape(-1, 3)
        self._wall_point = np.array([polys[k][0][0] for k in walls], float).reshape(-1, 3)
        self.fine = self.counts >= 12  # curved pad markings and letters: anti-alias them
        # Plain lists: indexing numpy arrays per polygon costs more than the fill.
        self._layer_list = self.layers.tolist()
        self._line_list = [cv2.LINE_AA if f else cv2.LINE_8 for f in self.fine]
        # Radius of each polygon (m), for level of detail.
        # Half the middle extent: a thin road dash or a low wall counts as small.
        self.radius = np.array([np.sort(np.ptp(p[0], axis=0))[1] / 2 for p in polys])
        # Consecutive polygons of one colour, layer and line type form a run: one fill call.
        keys = {}
        self.style_id = np.array([keys.setdefault((self.colors[k], self.layers[k], self.fine[k]), len(keys))
                                  for k in range(n)])
        self.flat_idx = np.arange(scene.n_flat)
        self._uv = np.zeros((len(self.verts), 2), np.int32)
        nv = len(self.verts)
        self._buf = {"d": np.empty((nv, 3)), "pc": np.empty((nv, 3)), "xyz": np.empty((3, nv)),
                     "zs": np.empty(nv), "t": np.empty(nv), "hi": np.empty((3, n)), "lo": np.empty((3, n))}
        self._corners = _corner_rows(self.starts, self.counts)
        self._views = [self._uv[a:a + c] for a, c in zip(self.starts, self.counts)]
        spans = np.asarray(scene.spans, np.int64).reshape(-1, 2)
        self._span_start, self._span_len = spans[:, 0], spans[:, 1] - spans[:, 0]
        rng = np.random.default_rng(noise_seed)
        # A bank of noise images, picked at random offsets: fresh-looking noise
        # per frame without drawing 600k normals per frame.
        self.noise_bank = rng.standard_normal((cam.height * 2, cam.width * 2, 3)).astype(np.float32)
        self._noise_cache: dict = {}

    def render(self, pose, weather: Weather = Weather(), rng: np.random.Generator | None = None) -> np.ndarray:
        """Draw the view from ``pose`` (x, y, z, roll, pitch, yaw) as (H, W, 3) uint8 RGB."""
        cam = self.cam
        img = solid((cam.height, cam.width), self.scene.ground_rgb)
        pc, hi, lo = self._project(pose)
        needs_clip = lo[:, 2] < _NEAR
        shadow_mask = None
        layers, colors, lines = self._layer_list, self.colors, self._line_list
        for k, pts in self._visible_runs(pc, needs_clip, np.asarray(pose[:3], float), hi, lo):
            layer = layers[k]
            if layer == 1:
                shadow_mask = np.zeros(img.shape[:2], np.uint8)
                cv2.fillPoly(shadow_mask, pts, 255, cv2.LINE_8, SHIFT)
                continue
            if shadow_mask is not None and layer == 2:
                self._apply_shadows(img, shadow_mask, weather.shadow)  # before anything raised
                shadow_mask = None
            cv2.fillPoly(img, pts, colors[k], lines[k], SHIFT)
        if shadow_mask is not None:
            self._apply_shadows(img, shadow_mask, weather.shadow)
        if weather.pad_shadow > 0:
            self._pad_shadow(img, pose, weather.pad_shadow)
        img = self._weather(img, weather, float(pose[2]), rng)
        if weather.pad_lights > 0:
            self._pad_lights(img, pose, weather.pad_lights)  # emitters: after the darkening and the noise
        return img

    def _project(self, pose) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every vertex in camera coordinates (``pc``), its pixel in ``self._uv`` (fixed point; the
        per-polygon views follow it), and per polygon the max and min of x/z, y/z (z clamped to the
        near plane) and z. Written into buffers kept between frames: allocating them anew each frame
        costs page faults, and the arithmetic is the same (the golden frames hold it bit for bit)."""
        cam, b = self.cam, self._buf
        x, y, z, roll, pitch, yaw = pose
        r_cw = R_CAM_BODY @ rotation_world_body(roll, pitch, yaw).T  # as common.geometry.world_to_camera
        d = b["d"]
        for col, v in enumerate((x, y, z)):  # per column: numpy broadcasts (N, 3) - (3,) three at a time
            np.subtract(self.verts[:, col], v, out=d[:, col])
        pc = np.matmul(d, r_cw.T, out=b["pc"])
        zs = np.maximum(pc[:, 2], _NEAR, out=b["zs"])
        xyz = b["xyz"]  # (3, N): x/z, y/z, z
        np.divide(pc[:, 0], zs, out=xyz[0])
        np.divide(pc[:, 1], zs, out=xyz[1])
        xyz[2] = pc[:, 2]
        g = 8.0 * max(cam.width, cam.height)  # guard band: fixed point must not overflow
        t = b["t"]
        # OpenCV puts pixel centres on integers; the pinhole model (and the labels) put them at +0.5.
        for col, (f, c) in enumerate(((cam.fx, cam.cx), (cam.fy, cam.cy))):
            np.multiply(pc[:, col], f, out=t)
            np.divide(t, zs, out=t)
            np.add(t, c - 0.5, out=t)
            np.minimum(np.maximum(t, -g, out=t), g, out=t)  # np.clip's values, at half its cost
            np.multiply(t, _ONE, out=t)
            self._uv[:, col] = t
        hi, lo = self._bounds(xyz)
        return pc, hi.T, lo.T

    def _bounds(self, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per polygon, the max and min ``(3, P)`` of its vertices' rows of ``xyz`` ``(3, N)``: for all
        polygons of one size at once, one gather and two reductions (a reduceat over thousands of
        four-vertex segments costs a call per segment)."""
        hi, lo = self._buf["hi"], self._buf["lo"]
        for polys, rows, c in self._corners:
            v = np.take(xyz, rows, axis=1).reshape(3, c, len(polys))
            hi[:, polys], lo[:, polys] = v.max(axis=1), v.min(axis=1)
        return hi, lo

    def _pad_world_ring(self, n: int, scale: float) -> np.ndarray:
        """``n`` points on a circle of ``scale`` x the pad's radius around its centre, on its roof."""
        pad = self.scene.pad
        a = np.arange(n) * (2 * np.pi / n) + pad.yaw
        r = 0.5 * pad.size * scale
        return np.stack([pad.x + r * np.cos(a), pad.y + r * np.sin(a), np.full(n, pad.z + 0.05)], 1)

    def _pad_lights(self, img: np.ndarray, pose, n: int) -> None:
        """The pad's perimeter lights: green discs with a soft glow, where they are in front of the camera."""
        if self.scene.pad is None:
            return
        pts = self._pad_world_ring(n, 1.08)
        pc = world_to_camera(pts, pose)
        front = pc[:, 2] > _NEAR
        if not front.any():
            return
        uv = project(pts[front], pose, self.cam)
        radius = np.maximum(1.0, self.cam.fx * LIGHT_RADIUS_M / pc[front, 2])
        glow = np.zeros_like(img)
        for (u, v), r in zip(uv, radius):
            if -8 * r <= u <= self.cam.width + 8 * r and -8 * r <= v <= self.cam.height + 8 * r:
                cv2.circle(glow, (int(round(u * 16)), int(round(v * 16))), int(round(r * 16)), LIGHT_RGB, -1,
                           cv2.LINE_AA, 4)
        halo = cv2.GaussianBlur(glow, (0, 0), 2.0 + float(np.median(radius)))
        cv2.add(img, glow, dst=img)
        cv2.add(img, halo, dst=img)

    def _pad_shadow(self, img: np.ndarray, pose, strength: float) -> None:
        """A band of shadow across the pad (a mast's shadow under a low sun): a strip 15 % of the pad
        wide and two pads long through its centre, along the sun's azimuth, on the roof's plane."""
        pad, sun = self.scene.pad, self.scene.sun_dir
        if pad is None or sun is None:
            return
        along = np.array([-sun[0], -sun[1]]) / max(float(np.hypot(sun[0], sun[1])), 1e-6)
        across = np.array([-along[1], along[0]])
        half_w, half_l = 0.075 * pad.size, 1.0 * pad.size
        c = np.array([pad.x, pad.y]) + across * 0.1 * pad.size  # a little off the centre, as a real mast would be
        corners = [c + sa * half_l * along + sb * half_w * across for sa, sb in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
        poly = np.array([[x, y, pad.z + 0.02] for x, y in corners])
        pc = clip_near(world_to_camera(poly, pose))
        if len(pc) < 3:
            return
        uv = np.stack([self.cam.fx * pc[:, 0] / pc[:, 2] + (self.cam.cx - 0.5),
                       self.cam.fy * pc[:, 1] / pc[:, 2] + (self.cam.cy - 0.5)], 1)
        g = 8.0 * max(self.cam.width, self.cam.height)
        mask = np.zeros(img.shape[:2], np.uint8)
        cv2.fillPoly(mask, [(np.clip(uv, -g, g) * _ONE).astype(np.int32)], 255, cv2.LINE_8, SHIFT)
        self._apply_shadows(img, mask, strength)

    def _visible_runs(self, pc, needs_clip, cam_pos, hi, lo):
        """(first polygon index, [pixel polygons]) for each run of visible
        polygons that share colour and layer: one fill call per run."""
        vis = self._visible(cam_pos, hi, lo)
        idx = self._draw_order(cam_pos)
        idx = idx[vis[idx]]
        if len(idx) == 0:
            return []
        # Runs are cut in the order above; only then are the polygons that miss the image left out, so
        # that no two polygons come together in one fill that did not before (one fill call is even-odd:
        # two overlapping polygons in it leave a hole), and the pixels stay exactly the same.
        run = np.cumsum(np.concatenate([[0], np.diff(self.style_id[idx]) != 0]))
        seen = needs_clip[idx] | self._on_image(hi[idx], lo[idx])
        idx, run = idx[seen], run[seen]
        if len(idx) == 0:
            return []
        firsts = np.concatenate([[0], np.flatnonzero(np.diff(run)) + 1])
        bounds = [*firsts.tolist(), len(idx)]
        clip = needs_clip[idx]
        order, views = idx.tolist(), self._views
        if not clip.any():  # the usual frame: nothing crosses the near plane
            return [(order[a], [views[k] for k in order[a:b]]) for a, b in zip(bounds, bounds[1:])]
        run_clips = np.logical_or.reduceat(clip, firsts).tolist()
        return [run for a, b, c in zip(bounds, bounds[1:], run_clips)
                if (run := self._run(order[a:b], c, pc, needs_clip)) is not None]

    def _run(self, group: list[int], clipped: bool, pc, needs_clip):
        """One run's polygons in pixels, those crossing the near plane clipped; None if nothing is left."""
        views = self._views
        if not clipped:
            return group[0], [views[k] for k in group]
        starts, counts = self.starts, self.counts
        pts = [views[k] if not needs_clip[k] else self._clipped_pixels(pc[starts[k]:starts[k] + counts[k]])
               for k in group]
        pts = [p for p in pts if p is not None]
        return (group[0], pts) if pts else None

    def _draw_order(self, cam_pos: np.ndarray) -> np.ndarray:
        """Ground first, then buildings from the farthest footprint to the nearest."""
        b = self.scene.span_boxes
        dx = np.maximum(np.maximum(b[:, 0] - cam_pos[0], cam_pos[0] - b[:, 2]), 0)
        dy = np.maximum(np.maximum(b[:, 1] - cam_pos[1], cam_pos[1] - b[:, 3]), 0)
        far_first = np.argsort(-(dx * dx + dy * dy), kind="stable")
        # The buildings' polygon ranges in that order, as one gather (a concatenation of hundreds of
        # small ranges costs more): each range's start, shifted back by where it lands in the output.
        lengths = self._span_len[far_first]
        ends = np.cumsum(lengths)
        shift = np.repeat(self._span_start[far_first] - (ends - lengths), lengths)
        return np.concatenate([self.flat_idx, np.arange(len(shift)) + shift])

    def _visible(self, cam_pos: np.ndarray, hi: np.ndarray, lo: np.ndarray) -> np.ndarray:
        """Polygons in front of the camera, touching a widened frustum, and
        larger than a fraction of a pixel. ``hi``/``lo``: per polygon, the max and
        min of its vertices' x/z, y/z (z clamped to the near plane) and z."""
        hx = 1.6 * self.cam.width / (2 * self.cam.fx)  # half-width of the test window in X/Z
        hy = 1.6 * self.cam.height / (2 * self.cam.fy)
        # Bounding box of each polygon in normalised image coordinates must meet the window.
        meets = (hi[:, 0] >= -hx) & (lo[:, 0] <= hx) & (hi[:, 1] >= -hy) & (lo[:, 1] <= hy)
        vis = (hi[:, 2] > _NEAR) & meets  # some vertex in front
        # Level of detail: skip polygons smaller than ~0.6 px (road paint from high up).
        big = self.radius * self.cam.fx / np.maximum(hi[:, 2], _NEAR) > 0.3
        # Back-face culling of walls: draw only walls facing the camera.
        keep = vis & big
        keep[self._walls] &= np.einsum("ij,ij->i", self._wall_normal, cam_pos - self._wall_point) > 0
        return keep

    def _on_image(self, hi: np.ndarray, lo: np.ndarray) -> np.ndarray:
        """Polygons (wholly in front of the camera) whose vertices' bounding box meets the image.
        ``hi``/``lo`` as in :meth:`_visible`; a polygon that needs clipping is not judged here."""
        cam, m = self.cam, _OFF_IMAGE_PX
        u_hi, u_lo = hi[:, 0] * cam.fx + (cam.cx - 0.5), lo[:, 0] * cam.fx + (cam.cx - 0.5)
        v_hi, v_lo = hi[:, 1] * cam.fy + (cam.cy - 0.5), lo[:, 1] * cam.fy + (cam.cy - 0.5)
        return (u_hi >= -m) & (u_lo <= cam.width - 1 + m) & (v_hi >= -m) & (v_lo <= cam.height - 1 + m)

    def _clipped_pixels(self, pc: np.ndarray):
        pc = clip_near(pc)
        if len(pc) < 3:
            return None
        cam = self.cam
        g = 8.0 * max(cam.width, cam.height)
        u = cam.fx * pc[:, 0] / pc[:, 2] + (cam.cx - 0.5)
        v = cam.fy * pc[:, 1] / pc[:, 2] + (cam.cy - 0.5)
        return (np.clip(np.stack([u, v], 1), -g, g) * _ONE).astype(np.int32)

    @staticmethod
    def _apply_shadows(img, mask, strength):
        # A lookup table scales uint8 several times faster than a float multiply.
        lut = np.clip(np.arange(256) * (1.0 - strength), 0, 255).astype(np.uint8)
        cv2.copyTo(cv2.LUT(img, lut), mask, img)

    def _weather(self, img: np.ndarray, w: Weather, height_m: float, rng) -> np.ndarray:
        gain = w.light * w.exposure
        scale = [c * gain for c in w.tint]
        if any(abs(c - 1.0) > 1e-8 + 1e-5 for c in scale):  # np.allclose(scale, 1.0), without its cost
            img = cv2.multiply(img, (*scale, 0.0))
        if w.haze > 0:
            a = 1.0 - np.exp(-w.haze * max(height_m, 0.0) / 1000.0)
            img = cv2.addWeighted(img, 1.0 - a, solid(img.shape[:2], w.haze_rgb), a, 0.0)
        if w.blur_px >= 1.5:
            k = int(round(w.blur_px)) | 1
            kernel = np.zeros((k, k), np.float32)
            kernel[k // 2, :] = 1.0 / k
            img = cv2.filter2D(img, -1, kernel)
        if w.contrast != 1.0:
            mean = cv2.mean(img)[:3]
            img = cv2.addWeighted(img, w.contrast, solid(img.shape[:2], [int(m) for m in mean]), 1.0 - w.contrast, 0.0)
        rng = rng or np.random.default_rng()
        if w.rain > 0:
            img = self._rain(img, w.rain, rng)
        if w.droplets > 0:
            img = self._droplets(img, w.droplets, rng)
        if w.flare > 0:
            img = self._flare(img, w.flare, rng)
        if w.noise > 0:
            up, down = self._noise(w.noise)
            oy, ox = rng.integers(0, self.cam.height), rng.integers(0, self.cam.width)
            win = (slice(oy, oy + self.cam.height), slice(ox, ox + self.cam.width))
            img = cv2.subtract(cv2.add(img, up[win]), down[win])  # saturating uint8: no float round trip
        return img

    def _rain(self, img: np.ndarray, n: int, rng) -> np.ndarray:
        """``n`` thin bright streaks, all at one slant (wind), blended at a third of their brightness."""
        h, w = img.shape[:2]
        layer = np.zeros_like(img)
        slant = rng.uniform(-0.35, 0.35)
        x, y = rng.uniform(0, w, n), rng.uniform(0, h, n)
        length = rng.uniform(0.04, 0.12, n) * h
        for x0, y0, ln in zip(x, y, length):
            cv2.line(layer, (int(x0), int(y0)), (int(x0 + slant * ln), int(y0 + ln)), (200, 205, 215), 1, cv2.LINE_AA)
        return cv2.addWeighted(img, 1.0, cv2.blur(layer, (1, 3)), 0.35, 0.0)

    def _droplets(self, img: np.ndarray, n: int, rng) -> np.ndarray:
        """``n`` water drops on the lens: discs where the picture is strongly blurred."""
        h, w = img.shape[:2]
        blurred = cv2.GaussianBlur(img, (0, 0), 6.0)
        mask = np.zeros((h, w), np.uint8)
        for _ in range(n):
            r = int(rng.uniform(0.03, 0.08) * w)
            cv2.circle(mask, (int(rng.uniform(0, w)), int(rng.uniform(0, h))), r, 255, -1, cv2.LINE_AA)
        cv2.copyTo(blurred, mask, img)
        return img

    def _flare(self, img: np.ndarray, strength: float, rng) -> np.ndarray:
        """Over-exposed patches: two or three soft bright ellipses that saturate what they cover."""
        h, w = img.shape[:2]
        layer = np.zeros((h, w), np.float32)
        for _ in range(int(rng.integers(2, 4))):
            centre = (int(rng.uniform(0, w)), int(rng.uniform(0, h)))
            axes = (int(rng.uniform(0.08, 0.22) * w), int(rng.uniform(0.05, 0.15) * h))
            cv2.ellipse(layer, centre, axes, float(rng.uniform(0, 180)), 0, 360, 1.0, -1)
        layer = cv2.GaussianBlur(layer, (0, 0), 0.05 * w) * (255.0 * strength)
        return cv2.add(img, cv2.merge([layer, layer, layer]).astype(np.uint8))

    def _noise(self, std: float):
        """The noise bank at ``std`` grey levels, split in its positive and negative parts (uint8)."""
        key = round(float(std), 2)
        if key not in self._noise_cache:
            n = np.rint(self.noise_bank * key)
            self._noise_cache = {key: (np.clip(n, 0, 255).astype(np.uint8), np.clip(-n, 0, 255).astype(np.uint8))}
        return self._noise_cache[key]


def pad_box(scene_pad, pose, cam: CameraModel, min_visible: float = 0.0):
    """The pad's label box (u, v, w, h) px, clipped to the frame, or None.

    The box is the projected outline of the pad marking (circle, square or
    the H's extent), after near-plane clipping. ``min_visible`` is the least
    fraction of the unclipped box area that must lie inside the frame.
    """
    pc = world_to_camera(scene_pad.outline, pose)
    if (pc[:, 2] < _NEAR).all():
        return None
    if (pc[:, 2] < _NEAR).any():
        pc = clip_near(pc)
    u = cam.fx * pc[:, 0] / pc[:, 2] + cam.cx
    v = cam.fy * pc[:, 1] / pc[:, 2] + cam.cy
    x0, x1, y0, y1 = u.min(), u.max(), v.min(), v.max()
    cx0, cx1 = np.clip([x0, x1], 0, cam.width)
    cy0, cy1 = np.clip([y0, y1], 0, cam.height)
    if cx1 - cx0 < 1 or cy1 - cy0 < 1:
        return None
    full = max((x1 - x0) * (y1 - y0), 1e-9)
    if (cx1 - cx0) * (cy1 - cy0) / full < min_visible:
        return None
    return ((cx0 + cx1) / 2, (cy0 + cy1) / 2, cx1 - cx0, cy1 - cy0)
