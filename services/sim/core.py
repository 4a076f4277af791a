"""The simulator's pure core: one trial of JSBSim flight seen by the camera.

No Zenoh in here. :class:`SimCore` takes a :class:`ResetRequest`, then in
turn hands out the current (VehicleState, Frame) and advances by one camera
period under a VelocityCommand, returning the Events that happened.

Episode ends (each an Event, after which the core waits for the next reset):

| kind        | when                                                        |
|-------------|-------------------------------------------------------------|
| touchdown   | first gear contact at a vertical speed below the crash limit |
| crash       | contact too fast, too tilted, or into a roof edge            |
| timeout     | simulation time reached the trial's ``time_limit_s``         |
| decoy_landing | a touchdown on or within the radius of the twin pad (``twin_pad``) |

The benchmark's camera faults (ResetRequest, schema 3): ``frame_drop`` loses
each frame with that probability (``observe`` then returns no frame: the
shell publishes the state alone and flies the last command for that period);
``camera_latency_ms`` in lock-step renders the pose of that long ago
(interpolated between the camera steps; real time delays the publication
instead, in the shell). Both draw from streams of their own: without them a
trial's frames and flight are what they were, bit for bit.

``error_m`` of a touchdown or crash is the horizontal distance from the
vehicle to the trial's pad centre ``(helipad_x, helipad_y)``.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from common.messages import Event, Frame, MessageError, ResetRequest, Truth, VehicleState, VelocityCommand
from common.params import check, param
from world.camera import WEATHER_PRESETS, CameraModel, Renderer, pad_box
from services.sim.dynamics import Dynamics, DynamicsConfig
from world.scene import HELD_OUT_STYLES, PAD_STYLES, SceneConfig, make_scene

log = logging.getLogger("sim.core")

DROP_STREAM = 3  # the random stream (beside the trial's) that loses frames with ResetRequest.frame_drop
MAX_WIND_MPS = 50.0  # a reset's wind_mps or gust_mps beyond this is refused, m/s (1e308 gave NaN states)


def check_wind(req: ResetRequest, key: str) -> None:
    """Raise MessageError for a wind no vehicle flies in."""
    for name in ("wind_mps", "gust_mps"):
        if getattr(req, name) > MAX_WIND_MPS:
            raise MessageError(key, f"ResetRequest.{name}: {getattr(req, name):g} m/s above {MAX_WIND_MPS:g}")


@dataclass(frozen=True)
class SimConfig:
    """Simulator parameters."""

    physics_hz: float = param(300.0, "JSBSim and rate-loop integration rate", "Hz", lo=250.0, hi=2000.0)
    width: int = param(448, "camera frame width", "px", lo=32, hi=4096)
    height: int = param(448, "camera frame height", "px", lo=32, hi=4096)
    fov_deg: float = param(90.0, "camera horizontal field of view", "deg", lo=10.0, hi=150.0)
    encoding: str = param("rgb8", "frame encoding: rgb8 (raw) or jpeg (links between machines)",
                          choices=Frame.ENCODINGS)
    scene_cache: int = param(4, "cities kept built (one takes ~0.2 s to build)", "scenes", lo=1)

    def __post_init__(self) -> None:
        check(self)


class SimCore:
    """One vehicle in one city. ``reset`` -> (``observe``, ``advance``)* -> Event."""

    def __init__(self, cfg: SimConfig = SimConfig()):
        self.cfg = cfg
        self.cam = CameraModel(cfg.width, cfg.height, cfg.fov_deg)
        self.dyn = Dynamics(DynamicsConfig(physics_hz=cfg.physics_hz))
        self._scenes: dict[tuple, Renderer] = {}
        self.req: ResetRequest | None = None
        self.renderer: Renderer | None = None
        self.seq = 0
        self.done = True
        self.rng = np.random.default_rng(0)
        self.truth: Truth | None = None  # of the last rendered frame

    def reset(self, req: ResetRequest, key: str = "reset") -> None:
        """Start the trial ``req``; raises MessageError naming a bad field, leaving the core as it was."""
        self._check(req, key)
        renderer = self._renderer(req.scene_seed, (req.helipad_x, req.helipad_y), scene_config(req))
        ground = renderer.scene.surface_height(req.x, req.y)
        if req.z <= ground + 1.0:
            raise MessageError(key, f"ResetRequest.z: {req.z} m is not above the surface ({ground:.1f} m) at ({req.x}, {req.y})")
        self.renderer, self.req = renderer, req
        self.dyn.reset(req.x, req.y, req.z, req.yaw, ground_height_fn=renderer.scene.surface_height,
                       wind_mps=req.wind_mps, wind_dir_deg=req.wind_dir_deg, gust_mps=req.gust_mps,
                       seed=req.scene_seed)
        self.rng = np.random.default_rng([req.scene_seed, _trial_hash(req.trial)])
        self.drop_rng = np.random.default_rng([req.scene_seed, _trial_hash(req.trial), DROP_STREAM])
        self.poses: list[tuple[float, tuple]] = []  # (t, pose) of each step, for camera_latency_ms
        self.dropped = 0
        self.weather = WEATHER_PRESETS[req.weather]
        self.seq, self.done = 0, False
        log.info("trial %s: start (%.1f, %.1f, %.1f) yaw %.2f, scene %d, pad (%.1f, %.1f) %s, wind %.1f m/s, %s, %s",
                 req.trial, req.x, req.y, req.z, req.yaw, req.scene_seed, req.helipad_x, req.helipad_y,
                 renderer.scene.pad.style, req.wind_mps, req.weather, req.mode)

    @staticmethod
    def _check(req: ResetRequest, key: str) -> None:
        req.validate(key)  # a request built in code (not decoded) gets the schema's checks too
        for name in ("x", "y", "z", "yaw", "helipad_x", "helipad_y"):
            if not abs(getattr(req, name)) <= 1e5:  # written so that NaN fails too
                raise MessageError(key, f"ResetRequest.{name}: {getattr(req, name)} is out of range (|value| <= 1e5)")
        if not 0 <= req.scene_seed < 2**32:
            raise MessageError(key, f"ResetRequest.scene_seed: {req.scene_seed} outside 0..2^32-1")
        if not req.trial:
            raise MessageError(key, "ResetRequest.trial: empty trial id")
        check_wind(req, key)
        if req.pad_style and req.pad_style not in PAD_STYLES + HELD_OUT_STYLES:
            raise MessageError(key, f"ResetRequest.pad_style: {req.pad_style!r} not one of "
                                    f"{PAD_STYLES + HELD_OUT_STYLES}")

    def _renderer(self, seed: int, pad_xy, scene_cfg: SceneConfig) -> Renderer:
        k = (seed, float(pad_xy[0]), float(pad_xy[1]), scene_cfg.pad_style, scene_cfg.twin_pad, scene_cfg.occlusion)
        if k not in self._scenes:
            if len(self._scenes) >= self.cfg.scene_cache:
                self._scenes.pop(next(iter(self._scenes)))
            self._scenes[k] = Renderer(make_scene(seed, pad_xy, scene_cfg), self.cam, noise_seed=seed)
        return self._scenes[k]

    @property
    def t(self) -> float:
        return self.dyn.t

    def state(self) -> VehicleState:
        s = self.dyn.state()
        return VehicleState(seq=self.seq, t=self.t, trial=self.req.trial, x=s.x_m, y=s.y_m, z=s.z_m,
                            vx=s.vx_mps, vy=s.vy_mps, vz=s.vz_mps, roll=s.roll_rad, pitch=s.pitch_rad,
                            yaw=s.yaw_rad, agl=s.agl_m, on_ground=s.on_ground)

    def observe(self) -> tuple[VehicleState, Frame | None]:
        """The state and the camera frame of the current step (seq); no frame when the camera lost it."""
        st = self.state()
        pose = (st.x, st.y, st.z, st.roll, st.pitch, st.yaw)
        req = self.req
        if req.camera_latency_ms > 0:
            self.poses.append((self.t, pose))
            del self.poses[:-(int(math.ceil(req.camera_latency_ms / 1000.0 * req.camera_hz)) + 2)]  # what is needed
        if req.frame_drop > 0 and self.drop_rng.random() < req.frame_drop:
            self.dropped += 1
            self.truth = None
            return st, None
        if req.camera_latency_ms > 0 and req.mode == "lockstep":
            pose = pose_at(self.poses, self.t - req.camera_latency_ms / 1000.0)
        img = self.renderer.render(pose, self.weather, self.rng)
        self.truth = self.truth_of(pose)
        frame = Frame.from_image(img, encoding=self.cfg.encoding, seq=self.seq, t=self.t, trial=req.trial,
                                 fx=self.cam.fx, fy=self.cam.fy, cx=self.cam.cx, cy=self.cam.cy)
        return st, frame

    def truth_of(self, pose: tuple) -> Truth:
        """Where the pad and the twin pad lie in the frame rendered from ``pose`` (for evaluation)."""
        scene = self.renderer.scene
        pad = pad_box(scene.pad, pose, self.cam)
        twin = pad_box(scene.twin, pose, self.cam) if scene.twin is not None else None
        return Truth(seq=self.seq, t=self.t, trial=self.req.trial,
                     pad_box=[round(float(v), 2) for v in pad] if pad else [],
                     twin_box=[round(float(v), 2) for v in twin] if twin else [])

    def advance(self, cmd: VelocityCommand | None) -> list[Event]:
        """Fly one camera period with ``cmd`` (None: hover) and return what happened."""
        if self.done:
            return []
        c = cmd or VelocityCommand()
        contact = self.dyn.step(c.vx, c.vy, c.vz, c.yaw_rate, 1.0 / self.req.camera_hz)
        self.seq += 1
        if contact:
            return [self._end(contact, f"{contact} at {-self.dyn.touchdown_vz:.2f} m/s descent")]
        if self.t >= self.req.time_limit_s - 1e-9:
            return [self._end("timeout", f"time limit {self.req.time_limit_s:.0f} s reached")]
        return []

    def _end(self, kind: str, reason: str) -> Event:
        self.done = True
        s = self.dyn.state()
        err = math.hypot(s.x_m - self.req.helipad_x, s.y_m - self.req.helipad_y)
        twin = self.renderer.scene.twin
        if kind == "touchdown" and twin is not None and math.hypot(s.x_m - twin.x, s.y_m - twin.y) <= twin.size / 2:
            kind, reason = "decoy_landing", f"{reason}, on the twin pad at ({twin.x:.1f}, {twin.y:.1f})"
        vz = self.dyn.touchdown_vz if kind != "timeout" else s.vz_mps
        log.info("trial %s: %s at (%.2f, %.2f, %.2f), %.2f m from the pad, t=%.1f s", self.req.trial, kind,
                 s.x_m, s.y_m, s.z_m, err, self.t)
        return Event(kind=kind, seq=self.seq, t=self.t, trial=self.req.trial, x=s.x_m, y=s.y_m, z=s.z_m,
                     vz=float(vz) if math.isfinite(vz) else 0.0, error_m=err, reason=reason, source="sim")

    def reset_event(self) -> Event:
        s = self.dyn.state()
        return Event(kind="reset", seq=0, t=0.0, trial=self.req.trial, x=s.x_m, y=s.y_m, z=s.z_m, source="sim",
                     reason=f"scene {self.req.scene_seed}")


def scene_config(req: ResetRequest) -> SceneConfig:
    """The city's variations a trial asks for (none: the default city)."""
    return SceneConfig(pad_style=req.pad_style, twin_pad=req.twin_pad, occlusion=req.occlusion)


def pose_at(poses: list[tuple[float, tuple]], t: float) -> tuple:
    """The pose at time ``t``, linear between the recorded steps (angles the short way round), clamped
    to the first and last; ``poses`` is (t, (x, y, z, roll, pitch, yaw)) in time order."""
    if t <= poses[0][0]:
        return poses[0][1]
    for (ta, a), (tb, b) in zip(reversed(poses[:-1]), reversed(poses[1:])):
        if ta <= t <= tb:
            f = (t - ta) / (tb - ta) if tb > ta else 0.0
            out = [pa + f * (pb - pa) for pa, pb in zip(a[:3], b[:3])]
            out += [pa + f * math.remainder(pb - pa, 2 * math.pi) for pa, pb in zip(a[3:], b[3:])]
            return tuple(out)
    return poses[-1][1]


def _trial_hash(trial: str) -> int:
    """A stable (not Python-hash-randomised) integer of a trial id."""
    h = 2166136261
    for ch in trial.encode():
        h = ((h ^ ch) * 16777619) & 0xFFFFFFFF
    return h

