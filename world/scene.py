"""A procedural, seeded city block around a rooftop helipad.

The scene is pure geometry: flat 3-D polygons (ground patches, roads, cars,
tree crowns, rooftops, roof details, pad markings) and vertical building
walls, each with a colour, in the world frame (x east, y north, z up, m).
:mod:`world.camera` projects and fills them, so the picture stays
sharp at any range (no texture is ever magnified).

Everything is drawn from ``numpy.random.default_rng(seed)``: one seed, one
city. The helipad sits on the roof of a building centred on ``pad_xy``; at
least one *decoy* roof with a helipad-like marking (a circle with a cross,
a plus, a ring...) of similar size stands within high-altitude view.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

PAD_STYLES = ("circle_h", "square_h", "h_only")
# Styles no training set draws (the benchmark's --pad-style measures generalisation): a hospital pad (a red
# cross on white, a red H in a white disc at its centre) and a square TLOF with corner marks and a number (its mass limit, t).
HELD_OUT_STYLES = ("hospital", "tlof_number")
DECOY_STYLES = ("circle_x", "circle_plus", "ring", "square_x", "circle_t", "double_ring")

# Palettes (RGB). Real rooftop pads vary: dark decks, green, red, grey.
_DECKS = [(52, 56, 60), (40, 86, 52), (120, 40, 38), (88, 90, 92), (30, 60, 110)]
_MARKS = [(240, 240, 236), (236, 200, 40), (250, 250, 250), (230, 120, 30)]
_ROOFS = [(150, 150, 146), (120, 112, 104), (170, 160, 140), (96, 100, 108), (180, 90, 70),
          (110, 130, 120), (200, 196, 188), (70, 72, 78), (140, 120, 96), (160, 170, 180)]
_GROUND = [(96, 112, 78), (104, 108, 96), (88, 104, 70)]


@dataclass
class SceneConfig:
    """Parameters of the procedural city (metres unless stated)."""

    extent_m: float = 260.0  # half-size of the square city around the pad
    block_m: tuple[float, float] = (48.0, 72.0)  # block edge length range
    road_m: tuple[float, float] = (9.0, 14.0)  # road width range
    height_m: tuple[float, float] = (5.0, 38.0)  # building height range
    pad_m: tuple[float, float] = (8.0, 13.0)  # helipad outer size (diameter/side) range
    pad_height_m: tuple[float, float] = (8.0, 28.0)  # height of the pad's building
    n_decoys: tuple[int, int] = (1, 3)  # number of decoy rooftops (inclusive range)
    decoy_dist_m: tuple[float, float] = (28.0, 70.0)  # decoy distance from the pad
    trees_per_block: tuple[int, int] = (0, 8)
    cars_per_road_100m: float = 3.0
    # The robustness benchmark's variations, each drawn from a random stream of its own, so that without them
    # the city is the same bit for bit, and with one the rest of the city stays as it was where it can.
    pad_style: str = ""  # force the pad's style ("" = drawn from PAD_STYLES); HELD_OUT_STYLES are allowed
    twin_pad: bool = False  # a second genuine pad, same style and size, on a roof twin_dist_m from the pad
    twin_dist_m: tuple[float, float] = (30.0, 70.0)
    occlusion: float = 0.0  # share of the pad's area covered by a parked vehicle or equipment, 0..0.5


@dataclass
class Pad:
    """A marking on a roof: the helipad or a decoy."""

    x: float
    y: float
    z: float  # roof height, m
    size: float  # outer diameter / side, m
    style: str
    yaw: float  # rotation of the marking, rad
    outline: np.ndarray = field(repr=False, default=None)  # (n,3) outer boundary (the label box's extent)


@dataclass
class Scene:
    """Polygons in draw order plus what the sim and the dataset need to know.

    ``polys``: list of (vertices (n,3) float64, rgb tuple, layer) where layer is
    0 ground, 1 shadow, 2 raised (a building's walls, roof and roof details,
    contiguous per building: ``spans``). The renderer draws buildings far to
    near from the camera, so a low roof hides a taller neighbour's wall base.
    ``walls``: for every wall polygon index, its outward normal (for culling).
    """

    seed: int
    pad: Pad
    decoys: list[Pad]
    ground_rgb: tuple[int, int, int]
    polys: list = field(repr=False, default_factory=list)
    wall_normals: dict = field(repr=False, default_factory=dict)
    buildings: np.ndarray = field(repr=False, default=None)  # (B,5): x0,y0,x1,y1,height
    sun_dir: np.ndarray = field(repr=False, default=None)  # unit vector towards the sun
    n_flat: int = 0  # polys[:n_flat] lie on the ground (drawn first, in order)
    spans: np.ndarray = field(repr=False, default=None)  # (B,2) [start, end) of each building's polygons
    span_boxes: np.ndarray = field(repr=False, default=None)  # (B,4) footprint x0,y0,x1,y1 of each span
    twin: Pad | None = None  # the second genuine pad (SceneConfig.twin_pad), else None
    occluders: list = field(repr=False, default_factory=list)  # (n,3) outlines on the pad (SceneConfig.occlusion)

    def surface_height(self, x: float, y: float) -> float:
        """Height (m) of whatever is under (x, y): a roof, or 0 for the ground."""
        b = self.buildings
        inside = (b[:, 0] <= x) & (x <= b[:, 2]) & (b[:, 1] <= y) & (y <= b[:, 3])
        return float(b[inside, 4].max()) if inside.any() else 0.0


def _rect(x0, y0, x1, y1, z):
    return np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], float)


def _ngon(cx, cy, z, r, n, phase=0.0):
    a = phase + np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([cx + r * np.cos(a), cy + r * np.sin(a), np.full(n, z)], 1)


def _place(poly2d: np.ndarray, x, y, z, yaw, scale) -> np.ndarray:
    """Rotate/scale a 2-D shape (unit coordinates) and put it at (x, y, z)."""
    c, s = np.cos(yaw), np.sin(yaw)
    p = poly2d * scale
    return np.stack([x + c * p[:, 0] - s * p[:, 1], y + s * p[:, 0] + c * p[:, 1], np.full(len(p), z)], 1)


# Letter and symbol shapes in unit coordinates (about -0.5..0.5).
_H = np.array([[-.5, -.5], [-.3, -.5], [-.3, -.1], [.3, -.1], [.3, -.5], [.5, -.5], [.5, .5], [.3, .5],
               [.3, .1], [-.3, .1], [-.3, .5], [-.5, .5]])
_T = np.array([[-.5, .5], [.5, .5], [.5, .3], [.1, .3], [.1, -.5], [-.1, -.5], [-.1, .3], [-.5, .3]])
_BAR = np.array([[-.5, -.09], [.5, -.09], [.5, .09], [-.5, .09]])


def _marking(pad: Pad, deck, mark, rng) -> list:
    """Polygons of one pad or decoy marking, bottom to top."""
    x, y, z, s, yaw = pad.x, pad.y, pad.z + 0.02, pad.size, pad.yaw
    out = []
    square = pad.style in ("square_h", "square_x", "hospital", "tlof_number")
    if pad.style == "h_only":
        outline = _place(np.array([[-.5, -.5], [.5, -.5], [.5, .5], [-.5, .5]]), x, y, z, yaw, s * 0.62)
    elif square:
        outline = _place(np.array([[-.5, -.5], [.5, -.5], [.5, .5], [-.5, .5]]), x, y, z, yaw, s)
    else:
        outline = _ngon(x, y, z, s / 2, 64)
    pad.outline = outline
    if pad.style != "h_only":
        out.append((outline, deck))
        ring_w = 0.06 * s
        inner = (_place(np.array([[-.5, -.5], [.5, -.5], [.5, .5], [-.5, .5]]), x, y, z + 0.01, yaw, s - 2 * ring_w)
                 if square else _ngon(x, y, z + 0.01, s / 2 - ring_w, 64))
        out.insert(len(out), (outline.copy() + [0, 0, 0.005], mark))  # ring = mark disc minus inner deck
        out.append((inner, deck))
    else:
        out.append((_place(np.array([[-.5, -.5], [.5, -.5], [.5, .5], [-.5, .5]]), x, y, z, yaw, s * 0.8), deck))
    zt = z + 0.03
    style = pad.style
    if style in HELD_OUT_STYLES:
        return out + _held_out_marking(style, x, y, zt, yaw, s, mark)
    if style.endswith("_h") or style == "h_only":
        out.append((_place(_H, x, y, zt, yaw, s * 0.5), mark))
    elif style.endswith("_x"):
        out += [(_place(_BAR, x, y, zt, yaw + a, s * 0.62), mark) for a in (np.pi / 4, -np.pi / 4)]
    elif style == "circle_plus":
        out += [(_place(_BAR, x, y, zt, yaw + a, s * 0.6), mark) for a in (0, np.pi / 2)]
    elif style == "circle_t":
        out.append((_place(_T, x, y, zt, yaw, s * 0.5), mark))
    elif style == "double_ring":
        out.append((_ngon(x, y, zt, s * 0.3, 48), mark))
        out.append((_ngon(x, y, zt + 0.005, s * 0.22, 48), deck))
    return out


_CROSS_RED, _WHITE = (200, 30, 36), (245, 245, 242)
_CORNER = np.array([[-.5, -.5], [-.2, -.5], [-.2, -.42], [-.42, -.42], [-.42, -.2], [-.5, -.2]])
# A digit as seven-segment bars (unit cell -0.5..0.5 wide, -0.5..0.5 high): the segments of "5" and "3".
_SEGMENTS = {"a": (0.0, 0.45, 0.8, 0.1), "b": (0.35, 0.22, 0.1, 0.45), "c": (0.35, -0.22, 0.1, 0.45),
             "d": (0.0, -0.45, 0.8, 0.1), "e": (-0.35, -0.22, 0.1, 0.45), "f": (-0.35, 0.22, 0.1, 0.45),
             "g": (0.0, 0.0, 0.8, 0.1)}
_DIGITS = {"3": "abcdg", "5": "acdfg"}


def _box2d(cx, cy, w, h) -> np.ndarray:
    return np.array([[cx - w / 2, cy - h / 2], [cx + w / 2, cy - h / 2], [cx + w / 2, cy + h / 2], [cx - w / 2, cy + h / 2]])


def _held_out_marking(style, x, y, z, yaw, s, mark) -> list:
    """The symbols of the held-out styles, on their square deck."""
    if style == "hospital":
        # a white square, a red cross over most of it, a red H in a white disc at its centre
        out = [(_place(_box2d(0, 0, 0.86, 0.86), x, y, z, yaw, s), _WHITE)]
        out += [(_place(_box2d(0, 0, w, h), x, y, z + 0.005, yaw, s), _CROSS_RED) for w, h in ((0.8, 0.38), (0.38, 0.8))]
        return out + [(_ngon(x, y, z + 0.01, s * 0.17, 32), _WHITE), (_place(_H, x, y, z + 0.015, yaw, s * 0.2), _CROSS_RED)]
    # tlof_number: four corner marks and "5" "3" (a 5.3 t limit) at the centre
    out = [(_place(_CORNER @ np.diag([sx, sy]), x, y, z, yaw, s * 0.78), mark) for sx in (1, -1) for sy in (1, -1)]
    for cx, digit in ((-0.14, "5"), (0.14, "3")):
        for seg in _DIGITS[digit]:
            sx, sy, w, h = _SEGMENTS[seg]
            out.append((_place(_box2d(cx + sx * 0.22, sy * 0.4, w * 0.22, h * 0.4), x, y, z, yaw, s), mark))
    return out


def _twin(lots, decoys, px, py, pad_size, rng, cfg) -> int | None:
    """A lot for the twin pad: twin_dist_m from the pad, big enough, not a decoy's (None if the city has none)."""
    taken = {i for i, _ in decoys}
    cands = [i for i, (x0, y0, x1, y1, _) in enumerate(lots[1:], start=1)
             if i not in taken and min(x1 - x0, y1 - y0) >= pad_size + 2
             and cfg.twin_dist_m[0] <= np.hypot((x0 + x1) / 2 - px, (y0 + y1) / 2 - py) <= cfg.twin_dist_m[1]]
    return int(rng.choice(cands)) if cands else None


def _occluders(pad: Pad, share: float, rng) -> list:
    """Outlines (n,3) of what stands on the pad: a vehicle or a crate of ``share`` of the pad's area,
    wholly inside the marking (so the share covered is the share asked)."""
    square = pad.style in ("square_h", "square_x", "hospital", "tlof_number")
    side = pad.size * (0.62 if pad.style == "h_only" else 1.0)
    area = side * side if square or pad.style == "h_only" else np.pi * (side / 2) ** 2
    aspect = rng.uniform(1.6, 2.4) if rng.random() < 0.6 else rng.uniform(1.0, 1.3)  # a vehicle, or a crate
    w = np.sqrt(share * area / aspect)
    length = w * aspect
    half_diag = 0.5 * np.hypot(w, length)
    room = max(0.0, 0.45 * side - half_diag)  # inside the marking's inscribed circle, with a margin
    r, a = rng.uniform(0, room), rng.uniform(0, 2 * np.pi)
    return [_place(_box2d(0, 0, length, w), pad.x + r * np.cos(a), pad.y + r * np.sin(a), pad.z + 0.6,
                   rng.uniform(0, np.pi), 1.0)]


def _building(polys, normals, x0, y0, x1, y1, h, roof, rng, sun_dir):
    """Walls (outward normals recorded) and roof of a box building."""
    corners = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
    wall_normals = [(0, -1), (1, 0), (0, 1), (-1, 0)]
    for i in range(4):
        (ax, ay), (bx, by) = corners[i], corners[(i + 1) % 4]
        n = np.array([*wall_normals[i], 0.0])
        shade = 0.55 + 0.35 * max(0.0, float(n @ sun_dir))  # walls facing the sun are lit
        rgb = tuple(int(c * shade) for c in roof)
        normals[len(polys)] = n
        polys.append((np.array([[ax, ay, 0], [bx, by, 0], [bx, by, h], [ax, ay, h]], float), rgb, 2))
    # The roof inside a darker parapet rim: details that tell roofs apart.
    inset = min(0.6, (x1 - x0) / 10)
    darker = tuple(int(c * 0.85) for c in roof)
    polys.append((_rect(x0, y0, x1, y1, h), darker, 2))
    polys.append((_rect(x0 + inset, y0 + inset, x1 - inset, y1 - inset, h + 0.01), roof, 2))


def _roof_units(polys, x0, y0, x1, y1, h, rng, keep_out=None):
    for _ in range(int(rng.integers(0, 4))):
        w, d = rng.uniform(1.0, 3.5, 2)
        if x1 - x0 < 2.5 * w or y1 - y0 < 2.5 * d:
            continue
        cx, cy = rng.uniform(x0 + w, x1 - w), rng.uniform(y0 + d, y1 - d)
        if keep_out is not None and np.hypot(cx - keep_out[0], cy - keep_out[1]) < keep_out[2]:
            continue
        g = int(rng.integers(150, 215))
        polys.append((_rect(cx - w / 2, cy - d / 2, cx + w / 2, cy + d / 2, h + 1.2), (g, g, g - 6), 2))


def _shadow(x0, y0, x1, y1, h, sun_dir):
    """Ground shadow of a box: the hull of its base and its roof pushed away from the sun."""
    off = -sun_dir[:2] / max(sun_dir[2], 0.2) * h
    pts = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)
    allp = np.vstack([pts, pts + off])
    hull = _convex_hull(allp)
    return np.column_stack([hull, np.full(len(hull), 0.01)])


def _cross2(a, b) -> float:
    return a[0] * b[1] - a[1] * b[0]


def _convex_hull(p: np.ndarray) -> np.ndarray:
    p = p[np.lexsort((p[:, 1], p[:, 0]))]

    def half(points):
        h = []
        for q in points:
            while len(h) >= 2 and _cross2(h[-1] - h[-2], q - h[-2]) <= 0:
                h.pop()
            h.append(q)
        return h

    lower, upper = half(p), half(p[::-1])
    return np.array(lower[:-1] + upper[:-1])


def _grid(lo, hi, rng, cfg):
    """Road centre lines along one axis covering [lo, hi]."""
    lines, v = [], lo
    while v < hi:
        lines.append((v, rng.uniform(*cfg.road_m)))
        v += rng.uniform(*cfg.block_m)
    return lines


def make_scene(seed: int, pad_xy: tuple[float, float] = (-80.0, 75.0), cfg: SceneConfig | None = None) -> Scene:
    """Build the city for ``seed`` with the helipad centred on ``pad_xy`` (m)."""
    cfg = cfg or SceneConfig()
    rng = np.random.default_rng(seed)
    px, py = map(float, pad_xy)
    e = cfg.extent_m
    az, el = rng.uniform(0, 2 * np.pi), rng.uniform(np.radians(35), np.radians(70))
    sun_dir = np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
    ground = _GROUND[int(rng.integers(len(_GROUND)))]

    # The pad building is a block of its own so the road grid never cuts it.
    pad_size = rng.uniform(*cfg.pad_m)
    half = pad_size / 2 + rng.uniform(2.5, 6.0)
    pad_bld = (px - half, py - half, px + half, py + half, rng.uniform(*cfg.pad_height_m))

    xs, ys = _grid(px - e, px + e, rng, cfg), _grid(py - e, py + e, rng, cfg)
    ground_polys, shadows, raised = [], [], []
    asphalt = (62, 64, 66)
    for x, w in xs:
        ground_polys.append((_rect(x - w / 2, py - e, x + w / 2, py + e, 0.0), asphalt, 0))
    for y, w in ys:
        ground_polys.append((_rect(px - e, y - w / 2, px + e, y + w / 2, 0.0), asphalt, 0))
    _road_marks(ground_polys, xs, ys, px, py, e, rng, cfg)

    lots = [pad_bld]
    for (xa, wa), (xb, wb) in zip(xs, xs[1:]):
        for (ya, ha), (yb, hb) in zip(ys, ys[1:]):
            block = (xa + wa / 2 + 1.5, ya + ha / 2 + 1.5, xb - wb / 2 - 1.5, yb - hb / 2 - 1.5)
            if block[2] - block[0] < 8 or block[3] - block[1] < 8:
                continue
            _park_or_lots(block, lots, ground_polys, rng, cfg, pad_bld)
    # Decoy roofs: pick existing lots at the right distance and give them a marking.
    decoys = _decoys(lots, px, py, pad_size, rng, cfg)

    buildings = np.array(lots, float)
    order = np.argsort(buildings[:, 4], kind="stable")  # painter's order: low roofs first
    normals: dict[int, np.ndarray] = {}
    pad = Pad(px, py, pad_bld[4], pad_size, PAD_STYLES[int(rng.integers(len(PAD_STYLES)))], rng.uniform(0, 2 * np.pi))
    if cfg.pad_style:
        pad.style = _checked_style(cfg.pad_style)
    deck, mark = _DECKS[int(rng.integers(len(_DECKS)))], _MARKS[int(rng.integers(len(_MARKS)))]
    extra = np.random.default_rng([seed, VARIATION_STREAM])  # twin and occluders: never the city's own draws
    twin_i = _twin(lots, decoys, px, py, pad_size, extra, cfg) if cfg.twin_pad else None
    twin = None
    occluders = _occluders(pad, cfg.occlusion, extra) if cfg.occlusion > 0 else []
    spans = []  # per building (in `order`): its [start, end) in `raised`
    for i in order:
        x0, y0, x1, y1, h = buildings[i]
        shadows.append((_shadow(x0, y0, x1, y1, h, sun_dir), (0, 0, 0), 1))
        roof = _ROOFS[int(rng.integers(len(_ROOFS)))]
        spans.append([len(raised), 0])
        _building(raised, normals, x0, y0, x1, y1, h, roof, rng, sun_dir)
        if i == 0:
            raised += _layer(_marking(pad, deck, mark, rng))
            raised += [(o, _OCCLUDER_RGB[k % len(_OCCLUDER_RGB)], 2) for k, o in enumerate(occluders)]
            _roof_units(raised, x0, y0, x1, y1, h, rng, keep_out=(px, py, pad_size * 0.75))
            spans[-1][1] = len(raised)
            continue
        keep_out = None
        if i == twin_i:
            twin = Pad((x0 + x1) / 2, (y0 + y1) / 2, h, pad.size, pad.style, extra.uniform(0, 2 * np.pi))
            raised += _layer(_marking(twin, deck, mark, extra))
            keep_out = (twin.x, twin.y, twin.size * 0.75)  # the city's own draws, but nothing on the twin
        d = next((d for d in decoys if d[0] == i), None)
        if d is not None:
            dp = d[1]
            dp.z = h
            raised += _layer(_marking(dp, _DECKS[int(rng.integers(len(_DECKS)))], _MARKS[int(rng.integers(len(_MARKS)))], rng))
            _roof_units(raised, x0, y0, x1, y1, h, rng, keep_out=(dp.x, dp.y, dp.size * 0.75))
        else:
            _roof_units(raised, x0, y0, x1, y1, h, rng, keep_out=keep_out)
        spans[-1][1] = len(raised)
    trees = _trees(lots, xs, ys, px, py, e, rng, cfg)
    polys = ground_polys + shadows + trees + raised
    offset = len(ground_polys) + len(shadows) + len(trees)
    wall_normals = {k + offset: v for k, v in normals.items()}
    return Scene(seed=seed, pad=pad, decoys=[d[1] for d in decoys], ground_rgb=ground, polys=polys,
                 wall_normals=wall_normals, buildings=buildings, sun_dir=sun_dir, n_flat=offset,
                 spans=np.array(spans) + offset, span_boxes=buildings[order, :4], twin=twin, occluders=occluders)


def _checked_style(style: str) -> str:
    if style not in PAD_STYLES + HELD_OUT_STYLES:
        raise ValueError(f"pad style {style!r}: expected one of {PAD_STYLES + HELD_OUT_STYLES}")
    return style


VARIATION_STREAM = 2  # the random stream (beside the city's seed) of the twin pad and the occluders
_OCCLUDER_RGB = [(38, 40, 44), (170, 150, 60), (200, 200, 205)]  # a dark vehicle, a yellow tug, a grey crate


def _layer(items):
    return [(p, c, 2) for p, c in items]


_CAR_RGB = [(200, 30, 30), (30, 60, 160), (230, 230, 230), (20, 20, 22), (150, 150, 155), (210, 180, 40),
            (40, 120, 70), (120, 20, 60)]


def _road_marks(polys, xs, ys, px, py, e, rng, cfg):
    """Dashed centre lines and some cars: clutter the experts must ignore.
    Polygons of one colour are kept together: the renderer fills each run at once."""
    paint = (210, 210, 200)
    cars = []
    for x, _ in xs:
        for y0 in np.arange(py - e, py + e, 9.0):
            polys.append((_rect(x - 0.12, y0, x + 0.12, y0 + 3.0, 0.005), paint, 0))
        _cars(cars, x, None, py - e, py + e, rng, cfg)
    for y, _ in ys:
        for x0 in np.arange(px - e, px + e, 9.0):
            polys.append((_rect(x0, y - 0.12, x0 + 3.0, y + 0.12, 0.005), paint, 0))
        _cars(cars, None, y, px - e, px + e, rng, cfg)
    polys += sorted(cars, key=lambda p: p[1])


def _cars(polys, x, y, lo, hi, rng, cfg):
    n = rng.poisson(cfg.cars_per_road_100m * (hi - lo) / 100)
    for t in rng.uniform(lo, hi, n):
        side = rng.choice([-1.8, 1.8])
        rgb = _CAR_RGB[int(rng.integers(len(_CAR_RGB)))]
        if x is not None:
            polys.append((_rect(x + side - 0.9, t, x + side + 0.9, t + 4.2, 1.4), rgb, 0))
        else:
            polys.append((_rect(t, y + side - 0.9, t + 4.2, y + side + 0.9, 1.4), rgb, 0))


def _park_or_lots(block, lots, ground_polys, rng, cfg, pad_bld):
    x0, y0, x1, y1 = block
    if _overlaps(block, pad_bld, margin=3.0):
        _split_around(block, lots, rng, cfg, pad_bld)
        return
    if rng.random() < 0.12:
        ground_polys.append((_rect(x0, y0, x1, y1, 0.003), (70, 120, 60), 0))
        return
    _subdivide(x0, y0, x1, y1, lots, rng, cfg, depth=0)


def _subdivide(x0, y0, x1, y1, lots, rng, cfg, depth):
    w, h = x1 - x0, y1 - y0
    if depth >= 3 or max(w, h) < 16 or (depth > 0 and rng.random() < 0.3):
        gap = 0.8
        lots.append((x0 + gap, y0 + gap, x1 - gap, y1 - gap, rng.uniform(*cfg.height_m)))
        return
    if w > h:
        c = rng.uniform(x0 + 0.35 * w, x0 + 0.65 * w)
        _subdivide(x0, y0, c, y1, lots, rng, cfg, depth + 1)
        _subdivide(c, y0, x1, y1, lots, rng, cfg, depth + 1)
    else:
        c = rng.uniform(y0 + 0.35 * h, y0 + 0.65 * h)
        _subdivide(x0, y0, x1, c, lots, rng, cfg, depth + 1)
        _subdivide(x0, c, x1, y1, lots, rng, cfg, depth + 1)


def _overlaps(a, b, margin=0.0):
    return not (a[2] + margin <= b[0] or b[2] + margin <= a[0] or a[3] + margin <= b[1] or b[3] + margin <= a[1])


def _split_around(block, lots, rng, cfg, pad_bld):
    """Fill a block that holds the pad building with lots that avoid it."""
    x0, y0, x1, y1 = block
    bx0, by0, bx1, by1, _ = pad_bld
    m = 2.5
    for r in [(x0, y0, bx0 - m, y1), (bx1 + m, y0, x1, y1), (bx0 - m, y0, bx1 + m, by0 - m), (bx0 - m, by1 + m, bx1 + m, y1)]:
        r = (max(r[0], x0), max(r[1], y0), min(r[2], x1), min(r[3], y1))
        if r[2] - r[0] >= 6 and r[3] - r[1] >= 6:
            _subdivide(*r, lots, rng, cfg, depth=1)


def _decoys(lots, px, py, pad_size, rng, cfg):
    """Choose roofs at high-altitude view distance for helipad-like markings."""
    n = int(rng.integers(cfg.n_decoys[0], cfg.n_decoys[1] + 1))
    cands = []
    for i, (x0, y0, x1, y1, h) in enumerate(lots[1:], start=1):
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        d = np.hypot(cx - px, cy - py)
        if cfg.decoy_dist_m[0] <= d <= cfg.decoy_dist_m[1] and min(x1 - x0, y1 - y0) >= pad_size * 0.8 + 2:
            cands.append(i)
    rng.shuffle(cands)
    out = []
    for i in cands[:n]:
        x0, y0, x1, y1, h = lots[i]
        size = min(pad_size * rng.uniform(0.85, 1.15), min(x1 - x0, y1 - y0) - 2)
        style = DECOY_STYLES[int(rng.integers(len(DECOY_STYLES)))]
        out.append((i, Pad((x0 + x1) / 2, (y0 + y1) / 2, h, size, style, rng.uniform(0, 2 * np.pi))))
    return out


def _trees(lots, xs, ys, px, py, e, rng, cfg):
    """Tree crowns along the roads, 4-8 m up (drawn above the ground layer)."""
    out = []
    b = np.array(lots)
    for x, w in xs[::2]:
        for t in rng.uniform(py - e, py + e, int(rng.integers(*cfg.trees_per_block)) * 4):
            tx = x + (w / 2 + 1.2) * rng.choice([-1, 1])
            if not ((b[:, 0] <= tx) & (tx <= b[:, 2]) & (b[:, 1] <= t) & (t <= b[:, 3])).any():
                g = (70, 95, 120)[int(rng.integers(3))]
                out.append((_ngon(tx, t, rng.uniform(4, 8), rng.uniform(1.5, 3.0), 10), (40, g, 38), 0))
    return sorted(out, key=lambda p: p[1])
