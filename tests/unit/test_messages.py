"""Message schema: exact round trips, and validated decoding of hostile input.

Decoding must never raise anything but MessageError, and the error's text
must start with the key the payload came from and name the field at fault,
so that the one log line a service writes for a dropped message says where
to look. Property tests (hypothesis) feed random bytes, random msgpack
structures and single mutations of valid messages.
"""
from __future__ import annotations

import dataclasses
import math
from typing import get_type_hints

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from common.keys import Keys
from common.messages import (_OPTIONAL, MAX_BOXES, SCHEMA_HISTORY, SCHEMA_VERSION, Detections, Event, Frame, Message,
                             MessageError, ResetReply, ResetRequest, Schedule, Target, VehicleState, VelocityCommand)

EXAMPLES = 400  # per property: enough to hit every field and mutation many times
PROPERTY = settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
# Properties whose examples are costly to generate (nested structures, many floats).
LIGHT_PROPERTY = settings(PROPERTY, max_examples=250)
STAMP = 1_700_000_000_123_456_789

KEYS = Keys("test/messages")
KEY_NAMES = [KEYS.frame, KEYS.state, KEYS.event, KEYS.reset, KEYS.detections("far"),
             KEYS.detections("near"), KEYS.target, KEYS.cmd]


def _image(h: int = 48, w: int = 64, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _smooth_image(h: int = 48, w: int = 64) -> np.ndarray:
    """A picture JPEG keeps close: gentle gradients, one block."""
    v, u = np.mgrid[0:h, 0:w]
    img = np.stack([u * 255 // w, v * 255 // h, np.full_like(u, 128)], -1).astype(np.uint8)
    img[10:30, 20:40] = (230, 40, 40)
    return img


def _header(seq: int = 7) -> dict:
    return dict(seq=seq, t=0.7, trial="trial-7", stamp_ns=STAMP)


# One valid, non-default instance of every message type.
SAMPLES: dict[type, Message] = {
    Frame: Frame.from_image(_image(), **_header(), fx=50.0, fy=51.0, cx=32.0, cy=24.0),
    VehicleState: VehicleState(**_header(), x=-80.5, y=75.25, z=91.0, vx=0.5, vy=-0.25, vz=-1.5, roll=0.05,
                               pitch=-0.02, yaw=3.0, agl=70.0, on_ground=False),
    Detections: Detections(**_header(), expert="far", boxes=[[224.0, 200.5, 30.0, 31.0, 0.9],
                                                              [10.0, 20.0, 5.0, 6.0, 0.25]],
                           inference_ms=41.5, input_size=832, sigma_px=[1.5, 4.25], conf_cal=[0.95, 0.125],
                           window=[112.0, 96.0, 224.0, 224.0]),
    Target: Target(**_header(), mode="dual", expert="near", raw_box=[220.0, 230.0, 40.0, 41.0],
                   box=[221.0, 229.0, 39.5, 40.5], conf=0.8, distances_px={"far": 12.5, "near": 4.0},
                   valid=True, sigma_px=1.25),
    VelocityCommand: VelocityCommand(**_header(), vx=0.3, vy=-0.4, vz=-2.0, yaw_rate=0.1, phase="descend"),
    Event: Event(**_header(), kind="touchdown", x=-79.0, y=76.0, z=20.15, vz=-0.8, error_m=1.41,
                 reason="touchdown at 0.80 m/s descent", source="sim"),
    ResetRequest: ResetRequest(**_header(seq=0), x=-70.0, y=80.0, z=90.0, yaw=1.0, scene_seed=12,
                               wind_mps=3.0, wind_dir_deg=45.0, gust_mps=0.5, weather="dusk",
                               camera_hz=10.0, time_limit_s=120.0),
    ResetReply: ResetReply(**_header(seq=0), ok=True, error=""),
    Schedule: Schedule(**_header(), run=["far"], probe_every=5, window=[230.5, 210.0]),
}
CLASSES = list(SAMPLES)


def _fields(cls) -> dict[str, object]:
    """Field name -> type of a message class (header included)."""
    hints = get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def _wire(msg: Message) -> dict:
    """The msgpack map a message is sent as."""
    return msgpack.unpackb(msg.encode(), raw=False)


def _pack(d: dict) -> bytes:
    return msgpack.packb(d, use_bin_type=True)


def _names_field(text: str, cls, name: str) -> bool:
    return f"{cls.KIND}.{name}" in text or f"missing field {name!r}" in text


# ----------------------------------------------------------------- round trips


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
def test_every_message_round_trips_exactly(cls):
    msg = SAMPLES[cls]
    back = cls.decode(msg.encode(), "k")
    assert type(back) is cls
    assert back == msg


def test_encode_fills_version_and_wall_clock_stamp():
    d = _wire(VelocityCommand(seq=3, trial="a"))
    assert d["v"] == 1 and d["stamp_ns"] > 1_600_000_000 * 10**9  # nothing newer than version 1 in it
    assert set(d) == set(_fields(VelocityCommand))


def test_the_version_says_which_optional_fields_a_payload_carries():
    assert SCHEMA_VERSION == max(SCHEMA_HISTORY) == 8
    old = _wire(Detections(seq=1, expert="far", frame_stamp_ns=5))
    assert old["v"] == 1 and "fx" not in old and old["frame_stamp_ns"] == 5  # readable by version-1 code
    new = _wire(Detections(seq=1, expert="far", fx=224.0, fy=224.0, cx=224.0, cy=224.0))
    assert new["v"] == 2 and new["fx"] == 224.0
    assert _wire(Target(seq=1, fx=300.0))["v"] == 2 and _wire(Target(seq=1))["v"] == 1
    assert _wire(Event(kind="link_lost"))["v"] == 2 and _wire(Event(kind="touchdown"))["v"] == 1
    assert _wire(Event(kind="decoy_landing"))["v"] == 3
    assert _wire(ResetRequest(trial="t"))["v"] == 1 and _wire(ResetRequest(trial="t", twin_pad=True))["v"] == 3
    sigma = _wire(Detections(seq=1, expert="far", boxes=[[1, 2, 3, 4, 0.5]], sigma_px=[1.5]))
    assert sigma["v"] == 4 and sigma["sigma_px"] == [1.5]
    assert "sigma_px" not in _wire(Detections(seq=1, expert="far", boxes=[[1, 2, 3, 4, 0.5]]))
    assert _wire(Target(seq=1, sigma_px=2.0))["v"] == 4
    assert _wire(Target(seq=1, unseen=True))["v"] == 7 and "unseen" not in _wire(Target(seq=1, sigma_px=2.0))
    cal = _wire(Detections(seq=1, expert="far", boxes=[[1, 2, 3, 4, 0.5]], sigma_px=[1.5], conf_cal=[0.7]))
    assert cal["v"] == 5 and cal["conf_cal"] == [0.7]
    assert Detections.decode(msgpack.packb(cal), "k").conf_cal == [0.7]
    del cal["conf_cal"]
    cal["v"] = 4  # a version-4 payload (no calibration) still decodes
    assert Detections.decode(msgpack.packb(cal), "k").conf_cal == []
    assert _wire(Detections(seq=1, expert="near", skipped=True))["v"] == 6
    assert _wire(Detections(seq=1, expert="near", cpu_ms=3.5))["v"] == 6
    assert _wire(Schedule(seq=1, run=["far"]))["v"] == 6 and _wire(Schedule(seq=1, window=[1.0, 2.0]))["v"] == 8
    assert _wire(Detections(seq=1, expert="far", window=[0, 0, 224, 224]))["v"] == 8


@pytest.mark.parametrize("conf_cal, why", [([0.5, 0.5], "2 values for 1 boxes"),
                                           ([float("nan")], "conf_cal: element nan"), ([1.5], "0..1")])
def test_calibrated_confidences_are_checked(conf_cal, why):
    payload = msgpack.packb(_wire(Detections(seq=1, expert="far", boxes=[[1, 2, 3, 4, 0.5]])) | {"v": 5,
                                                                                                "conf_cal": conf_cal})
    with pytest.raises(MessageError, match=why):
        Detections.decode(payload, "k")


def test_old_and_new_payloads_decode_both_ways():
    """A version-1 payload (as version-1 code wrote it) decodes here; what this code writes without
    version-2 fields is exactly a version-1 payload; a version-2 payload is refused by version-1 rules."""
    v1 = {"v": 1, "seq": 2, "t": 0.2, "trial": "a", "stamp_ns": 1, "expert": "near", "boxes": [[1, 2, 3, 4, 0.5]],
          "inference_ms": 3.0, "input_size": 512, "frame_stamp_ns": 7, "received_ns": 8}
    det = Detections.decode(_pack(v1), "k")
    assert det.v == 1 and det.fx == 0.0 and det.frame_stamp_ns == 7
    assert set(_wire(det)) == set(v1)  # re-encoded: the same fields, the same version
    t2 = Target.decode(Target(seq=4, fx=100.0, fy=100.0, cx=50.0, cy=50.0).encode(), "k")
    assert t2.v == 2 and t2.fx == 100.0
    with pytest.raises(MessageError, match=f"schema version {SCHEMA_VERSION + 1} not supported"):
        Target.decode(_pack({**_wire(Target(seq=1)), "v": SCHEMA_VERSION + 1}), "k")
    with pytest.raises(MessageError, match="ResetRequest.frame_drop: a field of schema version 3"):
        ResetRequest.decode(_pack({**_wire(ResetRequest(trial="t")), "frame_drop": 0.2}), "k")
    with pytest.raises(MessageError, match="Target.fx: a field of schema version 2 in a version 1 payload"):
        Target.decode(_pack({**_wire(Target(seq=1)), "fx": 1.0}), "k")
    with pytest.raises(MessageError, match="'link_back' is of schema version 2"):
        Event.decode(_pack({**_wire(Event(kind="touchdown")), "kind": "link_back"}), "k")


def test_rgb8_frame_round_trips_the_pixels():
    img = _image(37, 53, seed=3)
    frame = Frame.decode(Frame.from_image(img, seq=1).encode(), "k")
    assert (frame.width, frame.height, frame.encoding) == (53, 37, "rgb8")
    assert len(frame.data) == 53 * 37 * 3
    np.testing.assert_array_equal(frame.image(), img)


def test_jpeg_frame_round_trips_close_to_the_pixels():
    img = _smooth_image()
    sent = Frame.from_image(img, encoding="jpeg", seq=2, stamp_ns=STAMP, fx=40.0, fy=40.0, cx=32.0, cy=24.0)
    assert sent.data[:2] == b"\xff\xd8" and len(sent.data) < img.nbytes  # a JPEG, and smaller
    frame = Frame.decode(sent.encode(), "k")
    assert frame == sent and frame.encoding == "jpeg"
    out = frame.image()
    assert out.shape == img.shape and out.dtype == np.uint8
    assert np.abs(out.astype(int) - img).mean() < 4.0
    np.testing.assert_array_less(np.abs(out[15:25, 25:35].astype(int) - (230, 40, 40)), 20)  # RGB order kept


def test_jpeg_of_another_size_is_rejected_by_image():
    frame = Frame.from_image(_smooth_image(), encoding="jpeg")
    frame.width = 65
    with pytest.raises(MessageError, match=r"^cam: Frame\.data"):
        frame.image("cam")


def test_unknown_fields_are_ignored_and_reset_fields_are_optional():
    d = _wire(SAMPLES[VelocityCommand]) | {"future_field": [1, 2, 3]}
    assert VelocityCommand.decode(_pack(d), "k") == SAMPLES[VelocityCommand]
    req = ResetRequest.decode(_pack({"v": 1}), "k")
    assert req == ResetRequest()  # the paper's trial settings
    assert set(_OPTIONAL[ResetRequest]) == set(_fields(ResetRequest))


def test_detections_of_an_expert_from_before_the_transport_stamps_still_decode():
    d = _wire(SAMPLES[Detections])
    for name in ("frame_stamp_ns", "received_ns"):
        del d[name]
    det = Detections.decode(_pack(d), "k")
    assert det.frame_stamp_ns == det.received_ns == 0 and det.boxes == SAMPLES[Detections].boxes


def test_detections_best_is_highest_confidence():
    assert SAMPLES[Detections].best() == [224.0, 200.5, 30.0, 31.0, 0.9]
    assert Detections().best() is None


FINITE = st.floats(allow_nan=False, allow_infinity=False, width=64)


@LIGHT_PROPERTY
@given(st.tuples(*[FINITE] * 10), st.booleans(), st.integers(0, 2**63 - 1), st.text(max_size=20))
def test_vehicle_states_round_trip_bit_exactly(values, on_ground, seq, trial):
    names = ("x", "y", "z", "vx", "vy", "vz", "roll", "pitch", "yaw", "agl")
    msg = VehicleState(seq=seq, trial=trial, stamp_ns=STAMP, on_ground=on_ground, **dict(zip(names, values)))
    back = VehicleState.decode(msg.encode(), "k")
    assert back == msg
    assert all(math.copysign(1, getattr(back, n)) == math.copysign(1, v) for n, v in zip(names, values))


# ----------------------------------------------------------------- hostile input


def _decode_or_message_error(cls, payload: bytes, key: str):
    """Decode; a failure must be a MessageError with the key in front."""
    try:
        return cls.decode(payload, key)
    except MessageError as e:
        assert e.key == key and str(e).startswith(f"{key}: ") and e.reason
        return None


@PROPERTY
@given(st.binary(max_size=300), st.sampled_from(KEY_NAMES))
def test_random_bytes_raise_only_message_error(payload, key):
    for cls in CLASSES:
        msg = _decode_or_message_error(cls, payload, key)
        assert msg is None or type(msg) is cls


_SCALARS = (st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1)
            | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=8) | st.binary(max_size=8))
_VALUES = st.recursive(_SCALARS, lambda inner: st.lists(inner, max_size=6)
                       | st.dictionaries(st.text(max_size=6), inner, max_size=4), max_leaves=12)


@st.composite
def _structures(draw):
    """A msgpack map with a message's field names as keys and arbitrary values,
    usually with a valid version so that decoding gets past the header."""
    cls = draw(st.sampled_from(CLASSES))
    names = list(_fields(cls)) + ["junk"]
    d = draw(st.dictionaries(st.sampled_from(names), _VALUES, max_size=len(names)))
    if draw(st.integers(0, 9)) > 0:
        d["v"] = SCHEMA_VERSION
    return cls, d


@LIGHT_PROPERTY
@given(_structures(), st.sampled_from(KEY_NAMES))
def test_random_msgpack_maps_raise_only_message_error(case, key):
    cls, d = case
    msg = _decode_or_message_error(cls, _pack(d), key)
    assert msg is None or type(msg) is cls


@LIGHT_PROPERTY
@given(st.sampled_from(CLASSES), st.sampled_from(KEY_NAMES), st.data())
def test_every_field_mostly_keeps_its_valid_values(cls, key, data):
    """Random *well-typed* maps, with partly valid values, also fail only with MessageError."""
    d = _wire(SAMPLES[cls])
    for name in data.draw(st.lists(st.sampled_from(sorted(d)), max_size=3)):
        d[name] = data.draw(_VALUES)
    _decode_or_message_error(cls, _pack(d), key)


# --- single mutations of valid messages: the error names key and field

_WRONG_TYPE = {
    bool: [1, 0.0, "true", None, b"\x01", [True]],
    int: [1.5, "3", None, True, [1], b"3"],
    float: ["1.0", None, True, [1.0], b"1", {"a": 1.0}],
    str: [1, 1.5, None, b"abc", ["a"], True],
    bytes: ["abc", 1, None, [1, 2], True],
    list[float]: [1.0, "abc", {"a": 1.0}, ["x"], [None], [True], [[1.0]]],
    list[str]: [1.0, "far", {"a": 1.0}, [1], [None], [True], [["far"]], ["far"] * 17],
    list[list[float]]: [1.0, "x", [1.0], [["a", 1, 2, 3, 0.5]], {"a": 1.0}, [None]],
    dict[str, float]: [1.0, [1.0], {"a": "x"}, {"a": None}, {b"k": 1.0}, {"a": True}],
}
_NON_FINITE = [math.nan, math.inf, -math.inf]


def _required(cls) -> list[str]:
    return [n for n in _fields(cls) if n != "v" and n not in _OPTIONAL.get(cls, ())]


def _mutable(cls, typ_filter) -> list[str]:
    return [n for n, t in _fields(cls).items() if n != "v" and typ_filter(t)]


@PROPERTY
@given(st.sampled_from([c for c in CLASSES if _required(c)]), st.sampled_from(KEY_NAMES), st.data())
def test_a_missing_field_is_named(cls, key, data):
    name = data.draw(st.sampled_from(_required(cls)))
    d = _wire(SAMPLES[cls])
    del d[name]
    with pytest.raises(MessageError) as e:
        cls.decode(_pack(d), key)
    assert str(e.value).startswith(f"{key}: ") and _names_field(str(e.value), cls, name), str(e.value)


@PROPERTY
@given(st.sampled_from(CLASSES), st.sampled_from(KEY_NAMES), st.data())
def test_a_wrong_type_is_named(cls, key, data):
    name = data.draw(st.sampled_from(_mutable(cls, lambda t: True)))
    value = data.draw(st.sampled_from(_WRONG_TYPE[_fields(cls)[name]]))
    d = _wire(SAMPLES[cls]) | {name: value}
    with pytest.raises(MessageError) as e:
        cls.decode(_pack(d), key)
    assert str(e.value).startswith(f"{key}: ") and _names_field(str(e.value), cls, name), str(e.value)


def _non_finite_mutation(cls, name, typ, bad, data):
    d = _wire(SAMPLES[cls])
    if typ is float:
        d[name] = bad
    elif typ == list[float]:
        row = list(d[name]) or [1.0, 2.0, 3.0, 4.0]
        row[data.draw(st.integers(0, len(row) - 1))] = bad
        d[name] = row
    elif typ == list[list[float]]:
        rows = [list(r) for r in d[name]] or [[1.0, 2.0, 3.0, 4.0, 0.5]]
        i = data.draw(st.integers(0, len(rows) - 1))
        rows[i][data.draw(st.integers(0, 4))] = bad
        d[name] = rows
    else:  # dict[str, float]
        d[name] = {**d[name], data.draw(st.sampled_from(["far", "near", "x"])): bad}
    return d


@PROPERTY
@given(st.sampled_from(CLASSES), st.sampled_from(KEY_NAMES), st.sampled_from(_NON_FINITE), st.data())
def test_nan_and_inf_are_named(cls, key, bad, data):
    numeric = _mutable(cls, lambda t: t in (float, list[float], list[list[float]], dict[str, float]))
    name = data.draw(st.sampled_from(numeric))
    d = _non_finite_mutation(cls, name, _fields(cls)[name], bad, data)
    with pytest.raises(MessageError) as e:
        cls.decode(_pack(d), key)
    text = str(e.value)
    assert text.startswith(f"{key}: ") and f"{cls.KIND}.{name}" in text, text
    assert "finite" in text, text


@PROPERTY
@given(st.sampled_from(CLASSES), st.sampled_from(KEY_NAMES),
       st.one_of(st.integers(SCHEMA_VERSION + 1, 2**63 - 1), st.integers(-(2**63), 0),
                 st.sampled_from([None, "1", 1.0, True, b"\x01", [1]]), st.just("drop")))
def test_a_wrong_version_is_rejected(cls, key, v):
    d = _wire(SAMPLES[cls])
    if v == "drop":
        del d["v"]
    else:
        d["v"] = v
    with pytest.raises(MessageError) as e:
        cls.decode(_pack(d), key)
    text = str(e.value)
    assert text.startswith(f"{key}: {cls.KIND}") and "version" in text, text


@PROPERTY
@given(st.sampled_from(KEY_NAMES), st.integers(1, 64), st.integers(1, 64), st.integers(-300, 300))
def test_a_wrong_frame_data_size_is_named(key, w, h, delta):
    size = w * h * 3 + delta
    assume(delta != 0 and size >= 0)
    d = _wire(SAMPLES[Frame]) | {"width": w, "height": h, "data": bytes(size)}
    with pytest.raises(MessageError) as e:
        Frame.decode(_pack(d), key)
    text = str(e.value)
    assert text.startswith(f"{key}: Frame.data") and str(size) in text and str(w * h * 3) in text, text


@PROPERTY
@given(st.sampled_from(KEY_NAMES), st.integers(0, 12).filter(lambda n: n != 5), st.integers(0, 3), st.data())
def test_a_detection_row_of_the_wrong_length_is_named(key, n, at, data):
    rows = [list(r) for r in SAMPLES[Detections].boxes] + [[1.0, 1.0, 1.0, 1.0, 0.5]] * 2
    rows[at] = data.draw(st.lists(FINITE, min_size=n, max_size=n))
    d = _wire(SAMPLES[Detections]) | {"boxes": rows}
    with pytest.raises(MessageError) as e:
        Detections.decode(_pack(d), key)
    assert str(e.value).startswith(f"{key}: Detections.boxes[{at}]"), str(e.value)


@PROPERTY
@given(st.sampled_from(KEY_NAMES), st.sampled_from(["raw_box", "box"]), st.integers(1, 8).filter(lambda n: n != 4))
def test_a_target_box_of_the_wrong_length_is_named(key, name, n):
    d = _wire(SAMPLES[Target]) | {name: [100.0] * n}
    with pytest.raises(MessageError) as e:
        Target.decode(_pack(d), key)
    assert str(e.value).startswith(f"{key}: Target.{name}"), str(e.value)


@pytest.mark.parametrize("extra", [1, 50])
def test_too_many_boxes_is_named(extra):
    d = _wire(SAMPLES[Detections]) | {"boxes": [[1.0, 2.0, 3.0, 4.0, 0.5]] * (MAX_BOXES + extra)}
    with pytest.raises(MessageError, match=rf"^k: Detections\.boxes: {MAX_BOXES + extra} rows, at most {MAX_BOXES}"):
        Detections.decode(_pack(d), "k")
    d["boxes"], d["sigma_px"], d["conf_cal"] = d["boxes"][:MAX_BOXES], [1.0] * MAX_BOXES, [0.5] * MAX_BOXES
    assert len(Detections.decode(_pack(d), "k").boxes) == MAX_BOXES  # the limit itself is fine


@pytest.mark.parametrize("cls,field,value,match", [
    (Detections, "boxes", [[1.0, 2.0, -3.0, 4.0, 0.5]], r"Detections\.boxes\[0\]"),
    (Detections, "boxes", [[1.0, 2.0, 3.0, 4.0, 1.5]], r"Detections\.boxes\[0\]"),
    (Event, "kind", "landed", r"Event\.kind"),
    (Frame, "encoding", "png", r"Frame\.encoding"),
    (ResetRequest, "mode", "warp", r"ResetRequest\.mode"),
    (ResetRequest, "weather", "snow", r"ResetRequest\.weather"),
    (ResetRequest, "z", -5.0, r"ResetRequest\.z"),
    (ResetRequest, "camera_hz", 0.1, r"ResetRequest\.camera_hz"),
    (ResetRequest, "time_limit_s", 0.0, r"ResetRequest\.time_limit_s"),
    (ResetRequest, "gust_mps", -1.0, r"gust_mps"),
    (Target, "box", [], r"Target: valid but no smoothed box"),
])
def test_cross_field_checks_name_the_field(cls, field, value, match):
    d = _wire(SAMPLES[cls]) | {field: value}
    with pytest.raises(MessageError, match=rf"^k: .*{match}"):
        cls.decode(_pack(d), "k")


def test_a_target_cannot_be_valid_and_unseen():
    d = _wire(SAMPLES[Target]) | {"unseen": True, "v": 7}
    with pytest.raises(MessageError, match=r"^k: Target: valid and unseen at once"):
        Target.decode(_pack(d), "k")
    old = _wire(Target(seq=1)) | {"unseen": True}  # a version-1 payload cannot carry the version-7 field
    with pytest.raises(MessageError, match=r"Target\.unseen: a field of schema version 7"):
        Target.decode(_pack(old), "k")


def test_an_empty_jpeg_raises_message_error_from_image():
    frame = Frame.decode(Frame(width=4, height=4, encoding="jpeg", data=b"").encode(), "cam")
    with pytest.raises(MessageError, match=r"^cam: Frame\.data"):
        frame.image("cam")


@PROPERTY
@given(st.binary(min_size=1, max_size=200), st.integers(1, 64), st.integers(1, 64))
def test_garbage_jpeg_raises_only_message_error_from_image(data, w, h):
    frame = Frame.decode(Frame(width=w, height=h, encoding="jpeg", data=data).encode(), "cam")
    with pytest.raises(MessageError, match=r"^cam: Frame\.data"):
        frame.image("cam")


def test_truth_is_a_schema_3_message_and_refuses_older_payloads():
    import msgpack

    from common.messages import Truth

    t = Truth(seq=4, trial="x", pad_box=[1.0, 2.0, 3.0, 4.0], stamp_ns=5)
    back = Truth.decode(t.encode(), "k")
    assert back == t and back.v == 3
    old = msgpack.unpackb(t.encode())
    old["v"] = 2
    with pytest.raises(MessageError, match="schema version 2 not supported"):
        Truth.decode(msgpack.packb(old), "k")
    with pytest.raises(MessageError, match="Truth.pad_box"):
        Truth.decode(Truth(pad_box=[1.0, 2.0]).encode(), "k")


def test_the_schedule_is_a_schema_6_message_with_its_probe():
    from common.messages import Schedule

    s = Schedule(seq=10, trial="x", run=["near"], probe_every=5, stamp_ns=7)
    back = Schedule.decode(s.encode(), "k")
    assert back == s and back.v == 6
    assert s.asks("near", 11) and not s.asks("far", 11) and s.asks("far", 10)  # 10 % 5 == 0: the probe
    for bad, why in ((["near", "near"], "distinct"), (["mid"], "distinct experts")):
        with pytest.raises(MessageError, match=f"Schedule.run: .* must be {why}"):
            Schedule.decode(Schedule(run=bad).encode(), "k")
    with pytest.raises(MessageError, match="Schedule.probe_every"):
        Schedule.decode(Schedule(probe_every=0).encode(), "k")


@pytest.mark.parametrize("cls,window,why", [
    (Schedule, [1.0], "Schedule.window: expected 2 numbers or none"),
    (Schedule, [2e5, 1.0], "Schedule.window: .* outside"),
    (Detections, [0.0, 0.0, 224.0], "Detections.window: expected 4 numbers or none"),
    (Detections, [0.0, 0.0, 0.0, 224.0], "Detections.window: .* positive width and height"),
])
def test_a_bad_window_is_named(cls, window, why):
    kw = {"expert": "far"} if cls is Detections else {}
    with pytest.raises(MessageError, match=why):
        cls.decode(cls(seq=1, window=window, **kw).encode(), "k")


def test_a_skipped_frame_has_no_boxes_and_cpu_time_is_bounded():
    with pytest.raises(MessageError, match="skipped frame has no boxes"):
        Detections.decode(Detections(expert="far", skipped=True, boxes=[[1, 2, 3, 4, 0.5]]).encode(), "k")
    with pytest.raises(MessageError, match="cpu_ms"):
        Detections.decode(Detections(expert="far", cpu_ms=-1.0).encode(), "k")


@pytest.mark.parametrize("kwargs, phrase", [
    ({"boxes": [[1, 2, 3, 4, 0.5]], "sigma_px": [1.0, 2.0]}, "2 values for 1 boxes"),
    ({"boxes": [[1, 2, 3, 4, 0.5]], "sigma_px": [float("nan")]}, "sigma_px"),
    ({"boxes": [[1, 2, 3, 4, 0.5]], "sigma_px": [-1.0]}, "sigma_px"),
])
def test_bad_box_uncertainties_are_refused(kwargs, phrase):
    with pytest.raises(MessageError, match=phrase):
        Detections.decode(Detections(seq=1, expert="far", **kwargs).encode(), "k")
