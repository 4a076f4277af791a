"""Viewer core: decoded messages in, the page's updates out (JSON-able dicts). No Zenoh, no sockets.

| update        | from          | fields |
|---------------|---------------|--------|
| ``frame``     | Frame         | seq, t, trial, width, height, jpeg (base64); at most ``max_fps`` a second |
| ``detections``| Detections    | expert, seq, boxes ``[[u, v, w, h, conf], ...]`` (px) |
| ``target``    | Target        | seq, t, expert, valid, raw_box, box, conf, distances (D_k, px) |
| ``state``     | VehicleState  | seq, t, x, y, z, agl (m) |
| ``phase``     | VelocityCommand | t, phase: each change of the controller's phase |
| ``event``     | Event         | kind, t, source, reason; a reset also clears the page's plots |
| ``pad``       | options       | x, y, size (m): the helipad in the top-down view |

:meth:`ViewerCore.snapshot` is what a page that connects now needs to draw
the present: the newest frame, boxes and target, and the plot and path
history (at most ``history`` points each).
"""
from __future__ import annotations

import base64
from collections import deque
from dataclasses import dataclass

import numpy as np

from common.keys import EXPERTS
from common.messages import Detections, Event, Frame, Message, Target, VehicleState, VelocityCommand

RECENT_EVENTS = 8  # events a new page is shown


@dataclass(frozen=True)
class ViewerConfig:
    max_fps: float = 10.0     # frames sent to the browser per second, at most; > 0
    jpeg_quality: int = 80    # 1..100, for rgb8 frames
    history: int = 3000       # points kept for the plots and the path (5 min at 10 Hz); >= 1

    def __post_init__(self) -> None:
        if not self.max_fps > 0 or not 1 <= self.jpeg_quality <= 100 or self.history < 1:
            raise ValueError(f"viewer config out of range: {self}")


def jpeg_of(frame: Frame, quality: int) -> bytes:
    """The frame as a JPEG file (a JPEG frame as it came)."""
    if frame.encoding == "jpeg":
        return frame.data
    import cv2

    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(frame.image()[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError(f"could not JPEG-encode a {frame.width}x{frame.height} frame")
    return buf.tobytes()


class ViewerCore:
    """See the module doc. ``update(msg, now_s)`` returns the updates to send now."""

    def __init__(self, cfg: ViewerConfig = ViewerConfig(), pad: dict | None = None):
        self.cfg = cfg
        self.pad = {"type": "pad", **pad} if pad else None
        self._last_frame_s = -float("inf")
        self.latest: dict[str, dict] = {}  # "frame", "detections/<expert>", "target", "state", "phase"
        self.history: deque[dict] = deque(maxlen=cfg.history)  # state and target updates, oldest first
        self.events: deque[dict] = deque(maxlen=RECENT_EVENTS)
        self.frames_sent = 0

    def update(self, msg: Message, now_s: float) -> list[dict]:
        out = self._updates(msg, now_s)
        for u in out:
            slot = u["type"] if u["type"] != "detections" else f"detections/{u['expert']}"
            if u["type"] in ("state", "target"):
                self.history.append(u)
            if u["type"] == "event":
                self.events.append(u)
            else:
                self.latest[slot] = u
        return out

    def _updates(self, msg: Message, now_s: float) -> list[dict]:
        head = {"seq": msg.seq, "t": msg.t, "trial": msg.trial}
        if isinstance(msg, Frame):
            if now_s - self._last_frame_s < 1.0 / self.cfg.max_fps:
                return []
            self._last_frame_s = now_s
            self.frames_sent += 1
            data = base64.b64encode(jpeg_of(msg, self.cfg.jpeg_quality)).decode()
            return [{"type": "frame", **head, "width": msg.width, "height": msg.height, "jpeg": data}]
        if isinstance(msg, Detections):
            if msg.expert not in EXPERTS:  # only the known experts get a slot (any name could come in)
                return []
            return [{"type": "detections", **head, "expert": msg.expert, "boxes": msg.boxes}]
        if isinstance(msg, Target):
            return [{"type": "target", **head, "expert": msg.expert, "valid": msg.valid, "raw_box": msg.raw_box,
                     "box": msg.box, "conf": msg.conf, "distances": msg.distances_px,
                     "width": msg.width, "height": msg.height}]
        if isinstance(msg, VehicleState):
            return [{"type": "state", **head, "x": msg.x, "y": msg.y, "z": msg.z, "agl": msg.agl}]
        if isinstance(msg, VelocityCommand):
            previous = self.latest.get("phase", {})
            if previous.get("phase") == msg.phase and previous.get("trial") == msg.trial:
                return []
            return [{"type": "phase", **head, "phase": msg.phase}]
        if isinstance(msg, Event):
            if msg.kind == "reset":
                self.history.clear()
                self.latest.clear()
                self.events.clear()
            return [{"type": "event", **head, "kind": msg.kind, "source": msg.source, "reason": msg.reason}]
        return []

    def snapshot(self) -> list[dict]:
        """Updates that bring a new page to the present (history first, then the newest of each kind)."""
        return ([self.pad] if self.pad else []) + list(self.events) + list(self.history) + [
            u for slot, u in self.latest.items() if slot not in ("state", "target")] + [
            self.latest[s] for s in ("state", "target") if s in self.latest]
