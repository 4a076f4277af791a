"""Recorder core: (key, payload, receipt time) -> the MCAP messages to write. No Zenoh, no I/O.

Every message that decodes as its key's type is written twice or more:

- raw, on a channel whose topic is the key itself (``message_encoding``
  ``msgpack``, schema: the type's JSON Schema), byte for byte as it went over
  Zenoh, so nothing is lost and :mod:`experiments.landing.replay_mcap` can feed it
  back to the services' cores;
- as Foxglove's well-known schemas and as JSON (table below).

| topic                        | schema / encoding              | from |
|------------------------------|--------------------------------|------|
| ``/camera/image``            | foxglove.CompressedImage (JPEG) or foxglove.RawImage | Frame |
| ``/camera/calibration``      | foxglove.CameraCalibration     | Frame |
| ``/expert/<far|near>/annotations`` | foxglove.ImageAnnotations: a box per detection, confidence, D_k of the best | Detections |
| ``/fusion/annotations``      | foxglove.ImageAnnotations: chosen box highlighted, smoothed box, D_k | Target |
| ``/tf``                      | foxglove.FrameTransform world -> vehicle | VehicleState |
| ``/vehicle/pose``            | foxglove.PoseInFrame (world)   | VehicleState |
| ``/scene/pad``               | foxglove.SceneUpdate: the helipad disc (at start and each reset) | options |
| ``/vehicle/state``, ``/fusion/target``, ``/controller/cmd``, ``/events`` | JSON, JSON Schema | the messages |
| ``/controller/phase``        | JSON: each change of the controller's phase | VelocityCommand |

Times: ``log_time`` = when the recorder received the message (wall clock,
ns); ``publish_time`` = the message's ``stamp_ns``; ``sequence`` = its
``seq``; the Foxglove messages' ``timestamp`` = its simulation time ``t``.

A payload that does not decode as its key's type, or on a key that has no
type, is dropped and counted (:class:`common.service.Inbox`), never written.
"""
from __future__ import annotations

import json
import logging
from collections import Counter
from dataclasses import dataclass
from typing import Any

from common.keys import EXPERTS, Keys
from common.messages import Detections, Event, Frame, Message, Target, VehicleState, VelocityCommand
from common.service import Inbox
from recording.channels import Pad, message_types
from recording.mcap_file import Write
from recording import foxglove as fx
from recording.schemas import JsonSchema, json_fields, message_schema, object_schema

log = logging.getLogger("recorder")

IMAGE_FORMATS = ("jpeg", "raw")
IMAGE, CALIBRATION, TARGET_ANNOTATIONS = "/camera/image", "/camera/calibration", "/fusion/annotations"
TF, POSE, PAD = "/tf", "/vehicle/pose", "/scene/pad"
STATE_JSON, TARGET_JSON, CMD_JSON, PHASE_JSON, EVENTS_JSON = (
    "/vehicle/state", "/fusion/target", "/controller/cmd", "/controller/phase", "/events")
PHASE_SCHEMA = object_schema("PhaseChange", {"trial": "string", "seq": "integer", "t": "number",
                                             "phase": "string", "previous": "string"})


def annotations_topic(expert: str) -> str:
    return f"/expert/{expert}/annotations"


@dataclass(frozen=True)
class RecorderConfig:
    image: str = "jpeg"      # rgb8 frames as JPEG (CompressedImage) or as they are (RawImage); JPEG frames stay JPEG
    jpeg_quality: int = 90   # 1..100, for rgb8 frames written as JPEG
    pad: Pad | None = None   # the helipad's scene entity; None = not written

    def __post_init__(self) -> None:
        if self.image not in IMAGE_FORMATS:
            raise ValueError(f"image {self.image!r}: expected one of {IMAGE_FORMATS}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality {self.jpeg_quality}: expected 1..100")


def _u32(n: int) -> int:
    return n if 0 <= n < 2**32 else 0  # MCAP's sequence is a uint32; the raw payload keeps the real seq


def _u64(n: int) -> int:
    return n if 0 <= n < 2**64 else 0


class RecorderCore:
    """Turns received payloads into :class:`Write` records (see the module doc).

    ``counts`` holds the messages written per topic, ``inbox`` what was dropped,
    ``unviewable`` the decoded messages whose Foxglove view could not be built
    (their raw record is still written).
    """

    def __init__(self, keys: Keys, cfg: RecorderConfig = RecorderConfig()):
        self.cfg = cfg
        self.types = message_types(keys)
        self._expert_of = {keys.detections(e): e for e in EXPERTS}
        self.inbox = Inbox(log)
        self.counts: Counter[str] = Counter()
        self.unviewable = 0
        self._size = (448, 448)  # last frame's width, height, px: the centre D_k is measured from
        self._phase = ("", "")  # (trial, phase) of the last command

    def start(self, now_ns: int) -> list[Write]:
        """What a new file begins with: the pad, where it is known."""
        return self._count([self._proto(PAD, fx.pad_scene(**vars(self.cfg.pad)), now_ns, 0)] if self.cfg.pad else [])

    def record(self, key: str, payload: bytes, receipt_ns: int) -> list[Write]:
        cls = self.types.get(key)
        if cls is None:
            self.inbox.drop(key, "no message type for this key")
            return []
        msg = self.inbox.decode(cls, payload, key)
        if msg is None:
            return []
        times = dict(log_time_ns=receipt_ns, publish_time_ns=_u64(msg.stamp_ns), sequence=_u32(msg.seq))
        out = [Write(key, "msgpack", message_schema(cls), bytes(payload), **times)]
        try:
            views = self._views(key, msg)
        except (ValueError, OverflowError, TypeError) as e:  # a decodable but unshowable message
            self.unviewable += 1
            level = logging.WARNING if self.unviewable == 1 else logging.DEBUG
            log.log(level, "%s: seq %d recorded raw only: %s (so far: %d)", key, msg.seq, e, self.unviewable)
            views = []
        for topic, view in views:
            if isinstance(view, tuple):  # (JsonSchema, dict)
                out.append(Write(topic, "json", view[0], json.dumps(view[1]).encode(), **times))
            else:
                out.append(Write(topic, "protobuf", type(view), view.SerializeToString(), **times))
        return self._count(out)

    def _count(self, writes: list[Write]) -> list[Write]:
        for w in writes:
            self.counts[w.topic] += 1
        return writes

    @staticmethod
    def _proto(topic: str, view, log_time_ns: int, publish_time_ns: int) -> Write:
        return Write(topic, "protobuf", type(view), view.SerializeToString(), log_time_ns, publish_time_ns)

    def _views(self, key: str, msg: Message) -> list[tuple[str, Any]]:
        if isinstance(msg, Frame):
            self._size = (msg.width, msg.height)
            return [(IMAGE, fx.image(msg, self.cfg.image, self.cfg.jpeg_quality)), (CALIBRATION, fx.calibration(msg))]
        if isinstance(msg, Detections):
            return [(annotations_topic(self._expert_of[key]), fx.expert_annotations(msg, *self._size))]
        if isinstance(msg, Target):
            return [(TARGET_ANNOTATIONS, fx.target_annotations(msg)), (TARGET_JSON, _as_json(msg))]
        if isinstance(msg, VehicleState):
            return [(TF, fx.vehicle_transform(msg)), (POSE, fx.vehicle_pose(msg)), (STATE_JSON, _as_json(msg))]
        if isinstance(msg, VelocityCommand):
            return [(CMD_JSON, _as_json(msg)), *self._phase_change(msg)]
        if isinstance(msg, Event):
            views = [(EVENTS_JSON, _as_json(msg))]
            if msg.kind == "reset" and self.cfg.pad:
                views.append((PAD, fx.pad_scene(**vars(self.cfg.pad), t=msg.t)))
            return views
        return []

    def _phase_change(self, cmd: VelocityCommand) -> list[tuple[str, Any]]:
        trial, previous = self._phase
        if trial == cmd.trial and previous == cmd.phase:
            return []
        previous = previous if trial == cmd.trial else ""
        self._phase = (cmd.trial, cmd.phase)
        return [(PHASE_JSON, (PHASE_SCHEMA, {"trial": cmd.trial, "seq": cmd.seq, "t": cmd.t, "phase": cmd.phase,
                                             "previous": previous}))]

    def summary(self) -> str:
        by_key = " ".join(f"{k}={n}" for k, n in sorted(self.inbox.by_key.items())) or "none"
        return (f"written={sum(self.counts.values())} frames={self.counts[IMAGE]} unviewable={self.unviewable} "
                f"dropped_bad={self.inbox.dropped} ({by_key})")


def _as_json(msg: Message) -> tuple[JsonSchema, dict]:
    return message_schema(type(msg)), json_fields(msg)
