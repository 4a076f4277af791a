"""The closed loop in one process: every service's pure core, no Zenoh.

    python -m experiments.replay --model dual --start X,Y,Z [--scene-seed S] [--backend B] [--out run.json]

Runs exactly what the distributed stack runs in lock-step (sim core ->
expert cores -> fusion core -> controller core -> sim core), frame by frame,
so a trial can be studied, profiled and regression-tested without
processes. Both paths use the same cores, so in lock-step they fly the same
trial; the distributed run is the one the experiments report.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

from common.messages import ResetRequest
from common.argtypes import check_start, floats, join_negative_values, non_negative
from detector.backends import BACKENDS
from services.controller.core import Controller, ControllerConfig
from services.expert.node import ExpertConfig, ExpertCore, load_detector
from services.fusion.core import MODES, SMOOTHINGS, Fusion, FusionConfig
from services.sim.core import SimConfig, SimCore
from services.fusion.gates import GATES

log = logging.getLogger("replay")


@dataclass
class Step:
    seq: int
    t: float
    x: float
    y: float
    z: float
    agl: float
    roll: float
    pitch: float
    phase: str
    expert: str
    box: list
    raw_box: list
    dets: dict = field(default_factory=dict)
    cmd: list = field(default_factory=list)


class OracleDetector:
    """A perfect detector (the true pad box, plus pixel noise) for testing the
    loop without trained weights. It reads the sim's pose: never use it to
    report landing results."""

    input_size = 448

    def __init__(self, sim: SimCore, noise_px: float = 1.0, seed: int = 0):
        import numpy as np

        self.sim, self.noise, self.rng = sim, noise_px, np.random.default_rng(seed)

    def detect(self, img, with_sigma: bool = False, window=None):
        """The true box (noisy) in frame px, as an expert's ``detect``; the sigma column and a window are not
        modelled (no sigma column; the whole frame is always seen)."""
        import numpy as np

        from world.camera import pad_box

        st = self.sim.state()
        box = pad_box(self.sim.renderer.scene.pad, (st.x, st.y, st.z, st.roll, st.pitch, st.yaw), self.sim.cam, 0.3)
        if box is None:
            return np.zeros((0, 5))
        return np.array([[*(np.array(box) + self.rng.normal(0, self.noise, 4)), 0.9]])


def _compose_expert_env() -> dict[str, str]:
    from common.launch import compose_env, load_compose

    services = load_compose(Path(__file__).resolve().parents[2] / "compose.yaml")["services"]
    return compose_env(services["far_expert"])


def compose_backend() -> str:
    """The experts' backend as compose.yaml runs them (the far expert's; both are the same)."""
    return _compose_expert_env().get("EXPERT_BACKEND", "torch")


def precision_for(backend: str) -> str:
    """compose.yaml's EXPERT_PRECISION when ``backend`` is compose's own, else f32 (bf16 is openvino's alone)."""
    env = _compose_expert_env()
    return env.get("EXPERT_PRECISION", "f32") if backend == env.get("EXPERT_BACKEND", "torch") else "f32"


def load_experts(mode: str, weights: dict[str, str] | None = None, backend: str | None = None,
                 conf: float | None = None, nms_iou: float | None = None, device: str = "cpu") -> dict[str, ExpertCore]:
    """Each expert's core of ``mode``, loaded as its service loads it (:func:`services.expert.node.load_detector`,
    one thread): ``weights`` (default weights/<far|near>.pt) on ``backend`` (default compose.yaml's, at its
    precision; another backend at f32), the services' default thresholds unless given."""
    cfg = ExpertConfig()
    weights = weights or {"far": "weights/far.pt", "near": "weights/near.pt"}
    backend = backend or compose_backend()
    args = {"backend": backend, "conf": cfg.conf if conf is None else conf, "precision": precision_for(backend),
            "nms_iou": cfg.nms_iou if nms_iou is None else nms_iou, "threads": 1, "device": device, "window_input": 0}
    names = ("far", "near") if mode == "dual" else (mode,)
    return {n: ExpertCore(n, load_detector(n, SimpleNamespace(weights=weights[n], **args))) for n in names}


def fly(req: ResetRequest, experts: dict[str, ExpertCore], fusion_cfg: FusionConfig,
        controller_cfg: ControllerConfig = ControllerConfig(), sim_cfg: SimConfig = SimConfig()):
    """Fly one lock-step trial; returns (final Event or None, [Step])."""
    sim = SimCore(sim_cfg)
    sim.reset(req)
    for e in experts.values():
        if isinstance(e.detector, OracleDetector):
            e.detector.sim = sim
    fusion, ctrl = Fusion(fusion_cfg), Controller(controller_cfg)
    fusion.set_expected(experts)
    reset = sim.reset_event()
    fusion.on_event(reset)
    ctrl.on_event(reset)
    steps, end = [], None
    while end is None:
        state, frame = sim.observe()
        dets = {n: e.update(frame) for n, e in experts.items()}
        targets = []
        for d in dets.values():
            targets += fusion.on_detections(d, now_s=state.t)
        target = targets[-1] if targets else None
        cmd, events = ctrl.update(target, state, state.t)
        steps.append(Step(frame.seq, state.t, state.x, state.y, state.z, state.agl, state.roll, state.pitch, cmd.phase,
                          target.expert if target else "none", list(target.box) if target else [],
                          list(target.raw_box) if target else [], {n: d.boxes[:3] for n, d in dets.items()},
                          [cmd.vx, cmd.vy, cmd.vz]))
        for ev in events:
            if ev.kind == "abort":
                end = ev
        cmd.seq, cmd.trial = frame.seq, frame.trial
        for ev in sim.advance(cmd):
            end = ev
    return end, steps


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m experiments.replay", description=__doc__.splitlines()[0])
    p.add_argument("--model", choices=MODES, default="dual")
    p.add_argument("--start", type=floats(3, "--start"), required=True, help="X,Y,Z, m")
    p.add_argument("--helipad", type=floats(2, "--helipad"), default=[-80.0, 75.0])
    p.add_argument("--scene-seed", type=int, default=0)
    p.add_argument("--wind", type=non_negative("--wind"), default=0.0, help="steady wind, m/s")
    p.add_argument("--gate", default="paper", choices=GATES)
    p.add_argument("--smoothing", default="ma5", choices=SMOOTHINGS)
    p.add_argument("--out", type=Path, default=None, help="write every step as JSON here")
    p.add_argument("--backend", choices=BACKENDS, default=None,
                   help="what runs the experts' networks (default: compose.yaml's EXPERT_BACKEND)")
    p.add_argument("--oracle", action="store_true", help="true pad boxes instead of the detectors (loop testing only)")
    a = p.parse_args(join_negative_values(sys.argv[1:] if argv is None else list(argv)))
    check_start(p, a)
    return a


def main(a) -> int:
    req = ResetRequest(trial="replay", x=a.start[0], y=a.start[1], z=a.start[2], scene_seed=a.scene_seed,
                       helipad_x=a.helipad[0], helipad_y=a.helipad[1], wind_mps=a.wind)
    experts = ({n: ExpertCore(n, OracleDetector(None, seed=i)) for i, n in enumerate(("far", "near"))}
               if a.oracle else load_experts(a.model, backend=a.backend))
    if a.oracle and a.model != "dual":
        experts = {a.model: experts[a.model]}
    end, steps = fly(req, experts, FusionConfig(mode=a.model, gate=a.gate, smoothing=a.smoothing))
    if a.out:
        a.out.write_text(json.dumps([s.__dict__ for s in steps]))
    err = math.hypot(steps[-1].x - a.helipad[0], steps[-1].y - a.helipad[1])
    print(f"{end.kind if end else 'none'} after {steps[-1].t:.1f} s, {len(steps)} frames, error {err:.3f} m")
    return 0 if end is not None and end.kind == "touchdown" else 1


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING)
    sys.exit(main(parse_args()))
