"""Every Zenoh key expression of the system, built from one namespace.

Nothing outside this module spells a key by hand. A namespace (default
``aav/0``) prefixes every key so that many vehicles, or many trials at once,
share one Zenoh network without crosstalk.

| key                               | publisher            | message          |
|-----------------------------------|----------------------|------------------|
| ``{ns}/sim/frame``                | sim                  | Frame            |
| ``{ns}/sim/state``                | sim                  | VehicleState     |
| ``{ns}/sim/event``                | sim                  | Event            |
| ``{ns}/sim/truth``                | sim                  | Truth (evaluation only) |
| ``{ns}/sim/reset``  (queryable)   | sim                  | ResetRequest/Reply |
| ``{ns}/mission/pad_prior``        | harness (a mission)  | PadPrior         |
| ``{ns}/expert/far/detections``    | far_expert           | Detections       |
| ``{ns}/expert/near/detections``   | near_expert          | Detections       |
| ``{ns}/fusion/target``            | fusion               | Target           |
| ``{ns}/fusion/schedule``          | fusion (``--schedule gated``) | Schedule |
| ``{ns}/controller/cmd``           | controller           | VelocityCommand  |
| ``{ns}/controller/event``         | controller           | Event            |
| ``{ns}/camera/frame``             | camera               | Frame            |
| ``{ns}/camera/event``             | camera               | Event            |
| ``{ns}/mavlink/state``            | mavlink_bridge       | VehicleState     |
| ``{ns}/mavlink/event``            | mavlink_bridge       | Event            |
| ``{ns}/worker/trial`` (queryable) | experiments.worker   | trial spec/row (JSON) |
| ``{ns}/alive/<service>``          | every service        | liveliness token |
| ``{ns}/**``                       | (recorder, viewer subscribe) | everything above |

The camera and the MAVLink bridge are the vehicle's services (a real camera,
a real autopilot: compose.vehicle.yaml); the experts read the camera's frames
and the controller the bridge's state when told to (``--frame-source``,
``--state-source``).
"""
from __future__ import annotations

import re
from dataclasses import dataclass

DEFAULT_NAMESPACE = "aav/0"
EXPERTS = ("far", "near")
SERVICES = ("sim", "far_expert", "near_expert", "fusion", "controller")
VEHICLE_SERVICES = ("camera", "mavlink_bridge")  # off the simulator: compose.vehicle.yaml
OBSERVERS = ("recorder", "viewer")  # subscribe only (MCAP recorder, live viewer); each has a login of its own
FRAME_SOURCES = ("sim", "camera")  # who publishes the frames an expert reads
STATE_SOURCES = ("sim", "mavlink")  # who publishes the VehicleState the controller reads
WORKERS_ALIVE = "**/alive/worker"  # every trial worker's liveliness token, whatever its namespace

# Chunks of a key expression: no wildcards, no '$', no empty chunks.
_CHUNK = re.compile(r"^[A-Za-z0-9_\-.]+$")


def validate_namespace(ns: str) -> str:
    """Return ``ns`` unchanged, or raise ValueError naming what is wrong."""
    if not ns or ns.startswith("/") or ns.endswith("/"):
        raise ValueError(f"namespace {ns!r}: must be non-empty chunks separated by '/'")
    for chunk in ns.split("/"):
        if not _CHUNK.match(chunk):
            raise ValueError(f"namespace {ns!r}: chunk {chunk!r} may only hold letters, digits, '_', '-', '.'")
    return ns


@dataclass(frozen=True)
class Keys:
    """The key expressions of one vehicle's namespace."""

    ns: str = DEFAULT_NAMESPACE

    def __post_init__(self) -> None:
        validate_namespace(self.ns)

    @property
    def frame(self) -> str:
        return f"{self.ns}/sim/frame"

    @property
    def state(self) -> str:
        return f"{self.ns}/sim/state"

    @property
    def camera_frame(self) -> str:
        return f"{self.ns}/camera/frame"

    @property
    def camera_event(self) -> str:
        return f"{self.ns}/camera/event"

    @property
    def mavlink_state(self) -> str:
        return f"{self.ns}/mavlink/state"

    @property
    def mavlink_event(self) -> str:
        return f"{self.ns}/mavlink/event"

    def frames_from(self, source: str) -> str:
        """The frame key of ``source`` (:data:`FRAME_SOURCES`)."""
        if source not in FRAME_SOURCES:
            raise ValueError(f"unknown frame source {source!r}; expected one of {FRAME_SOURCES}")
        return self.frame if source == "sim" else self.camera_frame

    def state_from(self, source: str) -> str:
        """The VehicleState key of ``source`` (:data:`STATE_SOURCES`)."""
        if source not in STATE_SOURCES:
            raise ValueError(f"unknown state source {source!r}; expected one of {STATE_SOURCES}")
        return self.state if source == "sim" else self.mavlink_state

    @property
    def event(self) -> str:
        return f"{self.ns}/sim/event"

    @property
    def truth(self) -> str:
        return f"{self.ns}/sim/truth"

    @property
    def pad_prior(self) -> str:
        return f"{self.ns}/mission/pad_prior"

    @property
    def reset(self) -> str:
        return f"{self.ns}/sim/reset"

    def detections(self, expert: str) -> str:
        if expert not in EXPERTS:
            raise ValueError(f"unknown expert {expert!r}; expected one of {EXPERTS}")
        return f"{self.ns}/expert/{expert}/detections"

    @property
    def target(self) -> str:
        return f"{self.ns}/fusion/target"

    @property
    def schedule(self) -> str:
        return f"{self.ns}/fusion/schedule"

    @property
    def cmd(self) -> str:
        return f"{self.ns}/controller/cmd"

    @property
    def controller_event(self) -> str:
        return f"{self.ns}/controller/event"

    @property
    def worker_trial(self) -> str:
        """A remote trial worker's queryable (experiments.worker): a trial spec in, its row out."""
        return f"{self.ns}/worker/trial"

    def alive(self, service: str) -> str:
        return f"{self.ns}/alive/{service}"

    @property
    def alive_any(self) -> str:
        return f"{self.ns}/alive/*"

    @property
    def everything(self) -> str:
        """Every key of the namespace (what the recorder and the viewer subscribe to)."""
        return f"{self.ns}/**"
