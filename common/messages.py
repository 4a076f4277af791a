"""Every message type of the system, with msgpack encoding and validated decoding.

Each message is a msgpack map. Every message carries a header:

| field      | type  | meaning                                              |
|------------|-------|------------------------------------------------------|
| ``v``      | int   | schema version: which optional fields it may carry   |
| ``seq``    | int   | frame sequence number the message belongs to         |
| ``t``      | float | simulation time, s                                   |
| ``stamp_ns`` | int | wall clock (``time.time_ns()``) when published       |
| ``trial``  | str   | id of the trial the message belongs to               |

Units are SI (m, s, rad, m/s) unless the field name says otherwise
(``_px`` pixels, ``_deg`` degrees, ``_ms`` milliseconds).

Versions (:data:`SCHEMA_HISTORY`): a schema only ever gains optional fields,
and ``v`` says which a payload may carry. ``encode`` writes the *lowest*
version that holds the fields the message sets (a Detections without
intrinsics is still version 1), so code that knows only older versions keeps
reading every message it can; a payload with a newer ``v`` than this code
knows is rejected, naming both versions, and so is a payload carrying a field
newer than its own ``v``. Decoding ignores unknown fields.

World frame: x east, y north, z up, metres (the frame of the paper's numbers;
helipad at (-80, 75) by default).

Decoding never raises anything but :class:`MessageError`, whose text names
the key and the reason.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Any, ClassVar, get_type_hints

import msgpack
import numpy as np

from common.keys import EXPERTS

SCHEMA_VERSION = 8
SCHEMA_HISTORY = {
    1: "the header and every field not listed under a later version (Detections gained frame_stamp_ns and "
       "received_ns within version 1: optional there)",
    2: "Detections and Target: the frame's intrinsics fx, fy, cx, cy; Event kinds source_end, source_lost, "
       "source_back (services.camera), link_lost, link_back (services.mavlink_bridge)",
    3: "ResetRequest: the robustness benchmark's pad_style, twin_pad, occlusion, frame_drop and camera_latency_ms; "
       "Event kind decoy_landing (a touchdown on the twin pad); the message Truth (the sim's ground truth of each "
       "frame, for evaluation); the message PadPrior (a mission's surveyed pad position)",
    4: "Detections: sigma_px, each box centre's standard deviation from the DFL head; Target: sigma_px of the "
       "chosen box",
    5: "Detections: conf_cal, each box's calibrated confidence (the probability that it is the pad, from the "
       "expert's fit on validation frames, detector.calibration)",
    6: "Detections: skipped (the expert was not asked to run on the frame: fusion's schedule) and cpu_ms (the "
       "detection's CPU time); the message Schedule (which experts run on the next frame)",
    7: "Target: unseen (no box chosen because an expert of the mode never looked at the frame: in real time it "
       "was still busy with an earlier one; no news rather than a miss)",
    8: "Schedule: window (the centre of the part of the next frame an expert with a window input reads); "
       "Detections: window (the part of the frame it read)",
}
MAX_BOXES = 300  # detections per frame after NMS; more is a malformed message
MAX_NAMES = 16  # names in a list of names (a Schedule's experts)


class MessageError(ValueError):
    """A payload that is not a valid message. ``str()`` names key and reason."""

    def __init__(self, key: str, reason: str):
        super().__init__(f"{key}: {reason}")
        self.key = key
        self.reason = reason


@dataclass
class Message:
    seq: int = 0
    t: float = 0.0
    trial: str = ""
    stamp_ns: int = 0
    # Of a decoded message: the payload's schema version (encode writes the lowest one that fits). Not part of
    # equality: the same message is the same whichever version carried it.
    v: int = field(default=1, compare=False)

    KIND: ClassVar[str] = "message"

    def encode(self) -> bytes:
        # A shallow map: dataclasses.asdict deep-copies every list (100 us for 5 boxes) only to pack it.
        d = {name: getattr(self, name) for name in _field_names(type(self))}
        v = d["v"] = self.schema_version()
        for name, since in _SINCE.get(type(self), {}).items():
            if since > v:
                del d[name]  # at its default: older decoders need not see it
        d["stamp_ns"] = self.stamp_ns or time.time_ns()
        return msgpack.packb(d, use_bin_type=True)

    def schema_version(self) -> int:
        """The lowest schema version holding every field this message sets (not at its default)."""
        v = _TYPE_SINCE.get(type(self), 1)
        for name, since in _SINCE.get(type(self), {}).items():
            if since > v and getattr(self, name) != _DEFAULTS[type(self)][name]:
                v = since
        return v

    @classmethod
    def decode(cls, payload: bytes | bytearray | memoryview, key: str = "?"):
        try:
            d = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=True)
        except Exception as e:  # msgpack raises many types; all mean "not msgpack"
            raise MessageError(key, f"not a msgpack {cls.KIND}: {type(e).__name__}") from None
        if not isinstance(d, dict):
            raise MessageError(key, f"expected a map for {cls.KIND}, got {type(d).__name__}")
        v = d.get("v")
        if type(v) is not int:
            raise MessageError(key, f"{cls.KIND}: missing or non-integer schema version 'v'")
        if v > SCHEMA_VERSION or v < _TYPE_SINCE.get(cls, 1):
            raise MessageError(key, f"{cls.KIND}: schema version {v} not supported (this code knows "
                                    f"{_TYPE_SINCE.get(cls, 1)}..{SCHEMA_VERSION})")
        kwargs = {}
        for f in dataclasses.fields(cls):
            if f.name not in d:
                if f.name != "v" and f.name not in _OPTIONAL.get(cls, ()):
                    raise MessageError(key, f"{cls.KIND}: missing field {f.name!r}")
                continue
            kwargs[f.name] = _check(key, cls.KIND, f.name, _hints(cls)[f.name], d[f.name])
        for name, since in _SINCE.get(cls, {}).items():
            if since > v and name in d:
                raise MessageError(key, f"{cls.KIND}.{name}: a field of schema version {since} in a version {v} payload")
        msg = cls(**kwargs)
        msg.validate(key)
        return msg

    def validate(self, key: str) -> None:
        """Cross-field checks; subclasses override. Raise MessageError."""


_OPTIONAL: dict[type, tuple[str, ...]] = {}
_HINTS: dict[type, dict[str, Any]] = {}


def _field_names(cls) -> tuple[str, ...]:
    if cls not in _NAMES:
        _NAMES[cls] = tuple(f.name for f in dataclasses.fields(cls))
    return _NAMES[cls]


_NAMES: dict[type, tuple[str, ...]] = {}


def _hints(cls) -> dict[str, Any]:
    if cls not in _HINTS:
        _HINTS[cls] = get_type_hints(cls)
    return _HINTS[cls]


def _check(key: str, kind: str, name: str, typ: Any, value: Any) -> Any:
    where = f"{kind}.{name}"
    if typ is bool:
        if type(value) is not bool:
            raise MessageError(key, f"{where}: expected bool, got {type(value).__name__}")
        return value
    if typ is int:
        if type(value) is not int:
            raise MessageError(key, f"{where}: expected int, got {type(value).__name__}")
        if not -(2**63) <= value < 2**63:
            raise MessageError(key, f"{where}: integer out of range")
        return value
    if typ is float:
        if type(value) not in (int, float):
            raise MessageError(key, f"{where}: expected a number, got {type(value).__name__}")
        if not math.isfinite(value):
            raise MessageError(key, f"{where}: not finite ({value})")
        return float(value)
    if typ is str:
        if type(value) is not str:
            raise MessageError(key, f"{where}: expected str, got {type(value).__name__}")
        return value
    if typ is bytes:
        if type(value) is not bytes:
            raise MessageError(key, f"{where}: expected bytes, got {type(value).__name__}")
        return value
    if typ == list[float]:
        return _numbers(key, where, value)
    if typ == list[str]:
        if not isinstance(value, list) or len(value) > MAX_NAMES or not all(type(v) is str for v in value):
            raise MessageError(key, f"{where}: expected a list of at most {MAX_NAMES} strings")
        return value
    if typ == list[list[float]]:
        if not isinstance(value, list):
            raise MessageError(key, f"{where}: expected a list of rows, got {type(value).__name__}")
        if len(value) > MAX_BOXES:
            raise MessageError(key, f"{where}: {len(value)} rows, at most {MAX_BOXES}")
        return [_numbers(key, f"{where}[{i}]", row) for i, row in enumerate(value)]
    if typ == dict[str, float]:
        if not isinstance(value, dict) or not all(type(k) is str for k in value):
            raise MessageError(key, f"{where}: expected a map of str to number")
        return {k: _check(key, kind, f"{name}.{k}", float, x) for k, x in value.items()}
    raise TypeError(f"no checker for {where}: {typ}")  # a bug in this module, not bad input


def _numbers(key: str, where: str, value: Any) -> list[float]:
    if not isinstance(value, list):
        raise MessageError(key, f"{where}: expected a list of numbers, got {type(value).__name__}")
    out = []
    for x in value:
        if type(x) not in (int, float) or not math.isfinite(x):
            raise MessageError(key, f"{where}: element {x!r} is not a finite number")
        out.append(float(x))
    return out


def _intrinsics(key: str, msg: "Message") -> None:
    if msg.fx < 0 or msg.fy < 0:
        raise MessageError(key, f"{msg.KIND}.fx/fy: focal lengths must be positive (or 0 = unknown), got {msg.fx}, {msg.fy}")


def _box(key: str, where: str, box: list[float], n: int) -> None:
    if box and len(box) != n:
        raise MessageError(key, f"{where}: expected {n} numbers or none, got {len(box)}")


@dataclass
class Truth(Message):
    """The sim's ground truth of one rendered frame (same seq and trial): where the pad and the twin pad
    lie in the image, ``[u_px, v_px, w_px, h_px]`` clipped to the frame, or empty when out of view.
    For evaluation only (the benchmark's diagnosis, an oracle gate): no service steers by it."""

    pad_box: list[float] = field(default_factory=list)
    twin_box: list[float] = field(default_factory=list)
    KIND: ClassVar[str] = "Truth"

    def validate(self, key: str) -> None:
        _box(key, "Truth.pad_box", self.pad_box, 4)
        _box(key, "Truth.twin_box", self.twin_box, 4)


@dataclass
class PadPrior(Message):
    """Where a mission believes its pad is: world frame x, y and roof height z, m, with the
    standard deviation of that belief per horizontal axis, m (a survey and GNSS/INS error).
    Read by fusion's ``prior`` gate for the trial named in ``trial`` ("" = every trial)."""

    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    sigma_m: float = 5.0
    KIND: ClassVar[str] = "PadPrior"

    def validate(self, key: str) -> None:
        for name in ("x", "y", "z"):
            if not abs(getattr(self, name)) <= 1e5:  # written so that NaN fails too
                raise MessageError(key, f"PadPrior.{name}: {getattr(self, name)} is out of range (|value| <= 1e5)")
        if not 0.0 < self.sigma_m <= 1000.0:
            raise MessageError(key, f"PadPrior.sigma_m: {self.sigma_m} outside (0, 1000] m")


@dataclass
class Schedule(Message):
    """Fusion's word on which experts run on frame ``seq`` (of ``trial``): the others skip it, except on
    every ``probe_every``-th seq (seq % probe_every == 0), when all run. An expert holding no schedule for
    this frame or the one before runs (a dead fusion never starves them). ``window``: ``[u, v]`` frame px, the
    centre of the part of the frame an expert with a window input reads on that frame (the pad's last box;
    fusion's ``--schedule-window``), empty = the whole frame."""

    run: list[str] = field(default_factory=list)
    probe_every: int = 5
    window: list[float] = field(default_factory=list)
    KIND: ClassVar[str] = "Schedule"
    MAX_WINDOW_PX: ClassVar[float] = 1e5  # |u|, |v| at most: a centre beyond it is no frame's

    def validate(self, key: str) -> None:
        bad = [e for e in self.run if e not in EXPERTS]
        if bad or len(set(self.run)) != len(self.run):
            raise MessageError(key, f"Schedule.run: {self.run} must be distinct experts of {EXPERTS}")
        if not 1 <= self.probe_every <= 1000:
            raise MessageError(key, f"Schedule.probe_every: {self.probe_every} outside 1..1000 frames")
        _box(key, "Schedule.window", self.window, 2)
        if not all(abs(x) <= self.MAX_WINDOW_PX for x in self.window):
            raise MessageError(key, f"Schedule.window: {self.window} outside +-{self.MAX_WINDOW_PX:g} px")

    def asks(self, expert: str, seq: int) -> bool:
        """Whether ``expert`` runs on frame ``seq`` by this schedule (the probe included)."""
        return expert in self.run or seq % self.probe_every == 0


@dataclass
class Frame(Message):
    """A camera image. ``data`` is ``height*width*3`` bytes for ``rgb8``
    (row-major, RGB) or a JPEG file for ``jpeg``. Intrinsics in pixels."""

    width: int = 448
    height: int = 448
    encoding: str = "rgb8"
    data: bytes = b""
    fx: float = 224.0
    fy: float = 224.0
    cx: float = 224.0
    cy: float = 224.0
    KIND: ClassVar[str] = "Frame"
    ENCODINGS: ClassVar[tuple[str, ...]] = ("rgb8", "jpeg")
    MAX_SIDE: ClassVar[int] = 4096

    def validate(self, key: str) -> None:
        if not (0 < self.width <= self.MAX_SIDE and 0 < self.height <= self.MAX_SIDE):
            raise MessageError(key, f"Frame.width/height: {self.width}x{self.height} outside 1..{self.MAX_SIDE}")
        if self.encoding not in self.ENCODINGS:
            raise MessageError(key, f"Frame.encoding: {self.encoding!r} not one of {self.ENCODINGS}")
        if self.encoding == "rgb8" and len(self.data) != self.width * self.height * 3:
            raise MessageError(key, f"Frame.data: {len(self.data)} bytes, expected {self.width}x{self.height}x3 = {self.width * self.height * 3}")
        if self.fx <= 0 or self.fy <= 0:
            raise MessageError(key, f"Frame.fx/fy: focal lengths must be positive, got {self.fx}, {self.fy}")

    @classmethod
    def from_image(cls, img: np.ndarray, encoding: str = "rgb8", **kw) -> "Frame":
        h, w = img.shape[:2]
        if encoding == "jpeg":
            import cv2

            ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(img[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, 90])
            if not ok:
                raise ValueError(f"Frame.from_image: OpenCV could not encode a {w}x{h} image as JPEG")
            data = buf.tobytes()
        else:
            data = np.ascontiguousarray(img, dtype=np.uint8).tobytes()
        return cls(width=w, height=h, encoding=encoding, data=data, **kw)

    def image(self, key: str = "?") -> np.ndarray:
        """The picture as an (height, width, 3) uint8 RGB array."""
        if self.encoding == "rgb8":
            return np.frombuffer(self.data, np.uint8).reshape(self.height, self.width, 3)
        import cv2

        if not self.data:
            raise MessageError(key, "Frame.data: empty JPEG")
        try:
            img = cv2.imdecode(np.frombuffer(self.data, np.uint8), cv2.IMREAD_COLOR)
        except cv2.error:
            img = None
        if img is None or img.shape[:2] != (self.height, self.width):
            raise MessageError(key, "Frame.data: JPEG does not decode to the stated size")
        return img[..., ::-1]


@dataclass
class VehicleState(Message):
    """Vehicle pose and motion in the world frame (x east, y north, z up)."""

    x: float = 0.0
    y: float = 0.0
    z: float = 0.0  # altitude above the world ground plane, m
    vx: float = 0.0
    vy: float = 0.0
    vz: float = 0.0  # m/s, up positive
    roll: float = 0.0  # rad, right wing down positive
    pitch: float = 0.0  # rad, nose up positive
    yaw: float = 0.0  # rad, heading: 0 = facing east (+x), CCW positive
    agl: float = 0.0  # height of the vehicle above whatever surface is below it, m
    on_ground: bool = False
    KIND: ClassVar[str] = "VehicleState"


@dataclass
class Detections(Message):
    """Every box of one expert on one frame, after NMS, in frame pixels.
    Each row is ``[u_px, v_px, w_px, h_px, conf]`` (centre, size, 0..1)."""

    expert: str = ""
    boxes: list[list[float]] = field(default_factory=list)
    inference_ms: float = 0.0
    input_size: int = 0
    # The frame's own stamp_ns, and this expert's wall clock when its subscriber
    # received it (ns; 0 = not recorded): frame transport as the consumer saw it.
    frame_stamp_ns: int = 0
    received_ns: int = 0
    # The frame's pinhole intrinsics, px (0 = not sent): a box's ray needs them
    # (the MAVLink bridge's LANDING_TARGET angles), and a real camera's are its own.
    fx: float = 0.0
    fy: float = 0.0
    cx: float = 0.0
    cy: float = 0.0
    # Each box's centre standard deviation, px, from the DFL head's side distributions (empty = not sent).
    sigma_px: list[float] = field(default_factory=list)
    # Each box's calibrated confidence, 0..1: the probability that it is the pad (empty = not sent).
    conf_cal: list[float] = field(default_factory=list)
    # True: the expert skipped this frame as fusion's schedule asked (no boxes: it did not look).
    skipped: bool = False
    cpu_ms: float = 0.0  # CPU time of the detection (the detecting thread's), ms; 0 = not measured
    # The part of the frame the expert read, [x0, y0, w, h] frame px (fusion's schedule window); empty = all.
    window: list[float] = field(default_factory=list)
    KIND: ClassVar[str] = "Detections"

    def validate(self, key: str) -> None:
        _intrinsics(key, self)
        for i, row in enumerate(self.boxes):
            if len(row) != 5:
                raise MessageError(key, f"Detections.boxes[{i}]: expected 5 numbers (u, v, w, h, conf), got {len(row)}")
            if row[2] < 0 or row[3] < 0 or not 0.0 <= row[4] <= 1.0:
                raise MessageError(key, f"Detections.boxes[{i}]: negative size or confidence outside 0..1")
        if self.sigma_px and len(self.sigma_px) != len(self.boxes):
            raise MessageError(key, f"Detections.sigma_px: {len(self.sigma_px)} values for {len(self.boxes)} boxes")
        if not all(0.0 <= s <= 1e4 for s in self.sigma_px):  # written so that NaN fails too
            raise MessageError(key, "Detections.sigma_px: each must be in 0..1e4 px")
        if self.conf_cal and len(self.conf_cal) != len(self.boxes):
            raise MessageError(key, f"Detections.conf_cal: {len(self.conf_cal)} values for {len(self.boxes)} boxes")
        if not all(0.0 <= p <= 1.0 for p in self.conf_cal):
            raise MessageError(key, "Detections.conf_cal: each must be in 0..1")
        if self.skipped and self.boxes:
            raise MessageError(key, "Detections.skipped: a skipped frame has no boxes")
        if not 0.0 <= self.cpu_ms <= 1e6:
            raise MessageError(key, f"Detections.cpu_ms: {self.cpu_ms} outside 0..1e6 ms")
        _box(key, "Detections.window", self.window, 4)
        if self.window and not (self.window[2] > 0 and self.window[3] > 0):
            raise MessageError(key, f"Detections.window: {self.window} must have a positive width and height")

    def best(self) -> list[float] | None:
        """The highest-confidence box, or None."""
        return max(self.boxes, key=lambda b: b[4]) if self.boxes else None


# A box side, or its centre's offset from the frame centre, beyond this many
# frame sizes cannot be a detection: finite but huge numbers would overflow
# fusion's smoothing and the controller's loop into inf/NaN.
MAX_BOX_FRAMES = 10.0


def box_within_reach(u: float, v: float, w: float, h: float, width: float, height: float) -> bool:
    """Whether a box (centre u, v; size w, h; px) can be in a ``width`` x ``height`` frame (NaN: no)."""
    lw, lh = MAX_BOX_FRAMES * width, MAX_BOX_FRAMES * height
    return abs(u - width / 2) <= lw and abs(v - height / 2) <= lh and w <= lw and h <= lh


@dataclass
class Target(Message):
    """Fusion's output: which expert was chosen, its raw box, the smoothed box.
    Boxes are ``[u_px, v_px, w_px, h_px]`` or empty when there is none."""

    mode: str = "dual"
    expert: str = "none"  # "far", "near" or "none"
    raw_box: list[float] = field(default_factory=list)
    box: list[float] = field(default_factory=list)  # smoothed
    conf: float = 0.0
    distances_px: dict[str, float] = field(default_factory=dict)  # D_k per expert with a candidate
    valid: bool = False
    width: int = 448  # camera frame size, px
    height: int = 448
    fx: float = 0.0  # the frame's intrinsics, px, from the experts' Detections (0 = unknown)
    fy: float = 0.0
    cx: float = 0.0
    cy: float = 0.0
    sigma_px: float = 0.0  # the chosen box centre's standard deviation from its expert's DFL head (0 = unknown)
    # No box chosen and an expert of the mode never answered for this frame (real time: busy with an earlier
    # one): the frame was not looked at, which says nothing of where the pad is (the controller may fly on).
    unseen: bool = False
    KIND: ClassVar[str] = "Target"

    def validate(self, key: str) -> None:
        _intrinsics(key, self)
        _box(key, "Target.raw_box", self.raw_box, 4)
        if not 0.0 <= self.sigma_px <= 1e4:  # written so that NaN fails too
            raise MessageError(key, f"Target.sigma_px: {self.sigma_px} outside 0..1e4 px")
        _box(key, "Target.box", self.box, 4)
        if self.valid and len(self.box) != 4:
            raise MessageError(key, "Target: valid but no smoothed box")
        if self.valid and self.unseen:
            raise MessageError(key, "Target: valid and unseen at once")


@dataclass
class VelocityCommand(Message):
    """Velocity set-point in the vehicle's level heading frame (FLU):
    ``vx`` forward, ``vy`` left, ``vz`` up, m/s; ``yaw_rate`` rad/s, CCW."""

    vx: float = 0.0
    vy: float = 0.0
    vz: float = 0.0
    yaw_rate: float = 0.0
    phase: str = ""
    KIND: ClassVar[str] = "VelocityCommand"


EVENT_KINDS = ("reset", "touchdown", "crash", "timeout", "lost", "abort", "cmd_timeout",
               # a real camera's source (services.camera) and autopilot link (services.mavlink_bridge)
               "source_end", "source_lost", "source_back", "link_lost", "link_back",
               "decoy_landing")  # a touchdown on or within the radius of the scene's twin pad
FAILURE_KINDS = ("crash", "timeout", "lost", "abort", "decoy_landing")


@dataclass
class Event(Message):
    """Something that happened to a trial. Position in the world frame at the
    moment of the event; ``error_m`` is the horizontal distance to the pad
    centre (sim events only; -1 when unknown); ``vz`` the vertical speed."""

    kind: str = "reset"
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    vz: float = 0.0
    error_m: float = -1.0
    reason: str = ""
    source: str = ""  # publishing service
    KIND: ClassVar[str] = "Event"

    def validate(self, key: str) -> None:
        if self.kind not in EVENT_KINDS:
            raise MessageError(key, f"Event.kind: {self.kind!r} not one of {EVENT_KINDS}")
        if _KIND_SINCE.get(self.kind, 1) > self.v:
            raise MessageError(key, f"Event.kind: {self.kind!r} is of schema version {_KIND_SINCE[self.kind]}, "
                                    f"the payload says {self.v}")

    def schema_version(self) -> int:
        return _KIND_SINCE.get(self.kind, 1)


MODES = ("lockstep", "realtime")
WEATHERS = ("clear", "haze", "dusk", "noise", "night", "rain", "glare")


@dataclass
class ResetRequest(Message):
    """Start a trial. Position in the world frame, m; yaw in rad."""

    x: float = -80.0
    y: float = 75.0
    z: float = 80.0
    yaw: float = 0.0
    scene_seed: int = 0
    helipad_x: float = -80.0
    helipad_y: float = 75.0
    wind_mps: float = 0.0  # steady wind speed
    wind_dir_deg: float = 0.0  # direction the wind blows towards, deg from +x, CCW
    gust_mps: float = 0.0  # turbulence intensity (JSBSim Milspec), m/s
    weather: str = "clear"
    mode: str = "lockstep"
    camera_hz: float = 10.0
    time_limit_s: float = 300.0
    # The robustness benchmark (schema 3): the world and the camera made harder.
    pad_style: str = ""  # force the pad's style ("" = the city's own); world.scene.HELD_OUT_STYLES allowed
    twin_pad: bool = False  # a second genuine pad of the same style and size 30-70 m away
    occlusion: float = 0.0  # share of the pad's area covered, 0..0.5
    frame_drop: float = 0.0  # probability that the camera loses a frame, 0..1
    camera_latency_ms: float = 0.0  # frames reach the experts this late (lock-step: an older pose is rendered), ms
    KIND: ClassVar[str] = "ResetRequest"

    def validate(self, key: str) -> None:
        if self.mode not in MODES:
            raise MessageError(key, f"ResetRequest.mode: unknown mode {self.mode!r}; expected one of {MODES}")
        if self.weather not in WEATHERS:
            raise MessageError(key, f"ResetRequest.weather: unknown weather {self.weather!r}; expected one of {WEATHERS}")
        if self.z <= 0:
            raise MessageError(key, f"ResetRequest.z: {self.z} m is below ground")
        if not 0.5 <= self.camera_hz <= 100:
            raise MessageError(key, f"ResetRequest.camera_hz: {self.camera_hz} outside 0.5..100 Hz")
        if self.time_limit_s <= 0:
            raise MessageError(key, f"ResetRequest.time_limit_s: must be positive, got {self.time_limit_s}")
        if self.wind_mps < 0 or self.gust_mps < 0:
            raise MessageError(key, "ResetRequest: wind_mps and gust_mps must be >= 0")
        for name, hi in (("occlusion", 0.5), ("frame_drop", 1.0), ("camera_latency_ms", 2000.0)):
            if not 0.0 <= getattr(self, name) <= hi:  # written so that NaN fails too
                raise MessageError(key, f"ResetRequest.{name}: {getattr(self, name)} outside 0..{hi:g}")


@dataclass
class ResetReply(Message):
    ok: bool = False
    error: str = ""
    KIND: ClassVar[str] = "ResetReply"


# Fields that may be absent: those added after version 1 (none yet), and every
# field of a ResetRequest, whose defaults are the paper's trial settings.
_OPTIONAL[ResetRequest] = tuple(f.name for f in dataclasses.fields(ResetRequest))
_INTRINSICS = ("fx", "fy", "cx", "cy")
# Detections gained frame_stamp_ns and received_ns within schema 1; the others came later.
_OPTIONAL[Detections] = ("frame_stamp_ns", "received_ns", *_INTRINSICS, "sigma_px", "conf_cal", "skipped", "cpu_ms",
                         "window")
_OPTIONAL[Schedule] = ("window",)
_OPTIONAL[Target] = (*_INTRINSICS, "sigma_px", "unseen")
# The schema version that introduced each later field (SCHEMA_HISTORY), and each later Event kind.
_BENCHMARK = ("pad_style", "twin_pad", "occlusion", "frame_drop", "camera_latency_ms")
_SINCE: dict[type, dict[str, int]] = {Detections: {**{k: 2 for k in _INTRINSICS}, "sigma_px": 4, "conf_cal": 5,
                                                   "skipped": 6, "cpu_ms": 6, "window": 8},
                                      Schedule: {"window": 8},
                                      Target: {**{k: 2 for k in _INTRINSICS}, "sigma_px": 4, "unseen": 7},
                                      ResetRequest: {k: 3 for k in _BENCHMARK}}
_TYPE_SINCE = {Truth: 3, PadPrior: 3, Schedule: 6}  # message types added after version 1
_KIND_SINCE = {**{k: 2 for k in ("source_end", "source_lost", "source_back", "link_lost", "link_back")},
               "decoy_landing": 3}
_DEFAULTS = {cls: {f.name: f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
                   for f in dataclasses.fields(cls)} for cls in _SINCE}
