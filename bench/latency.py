"""Latency of the loop in real time, from one landing.

    python -m bench.latency [--start X,Y,Z] [--scene-seed S]

Runs the dual stack (router and service processes from compose.yaml) with
the sim in real-time mode (wall-clock pacing, 10 Hz camera) and one landing,
and reports p50/p95/p99 of:

- frame transport: publish (Frame.stamp_ns) to receipt here, through the router;
- each expert's inference (Detections.inference_ms, resize + network + NMS);
- fusion: the later expert's Detections published -> Target published;
- controller: Target published -> VelocityCommand published;
- end to end: Frame published -> VelocityCommand of that frame received here;

and the frames each expert never processed. All stamps are this machine's
wall clock. The last line is ``transport_p99_ms=<n> e2e_p95_ms=<n>``.
"""
from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from collections import defaultdict

import numpy as np

from common.keys import EXPERTS
from common.messages import Detections, Frame, MessageError, ResetRequest, Target, VelocityCommand
from experiments.cli import floats, join_negative_values
from experiments.runner import LandingRunner, ModelConfig

log = logging.getLogger("bench.latency")


class Probe:
    """Subscribes to every hop and keeps publish/receive stamps per seq."""

    def __init__(self, runner: LandingRunner, trial: str):
        self.trial, self.lock = trial, threading.Lock()
        self.frame_pub, self.transport_ms, self.cmd_recv = {}, [], {}
        self.det_pub = defaultdict(dict)  # expert -> seq -> stamp
        self.infer_ms = defaultdict(list)
        self.target_pub, self.cmd_pub = {}, {}
        k, s = runner.keys, runner.session
        self.subs = [s.declare_subscriber(k.frame, self._frame), s.declare_subscriber(k.target, self._target),
                     s.declare_subscriber(k.cmd, self._cmd)]
        self.subs += [s.declare_subscriber(k.detections(e), self._det) for e in EXPERTS]

    def _decode(self, cls, sample):
        try:
            msg = cls.decode(sample.payload.to_bytes(), str(sample.key_expr))
        except MessageError:
            return None
        return msg if msg.trial == self.trial else None

    def _frame(self, sample):
        now = time.time_ns()
        f = self._decode(Frame, sample)
        if f:
            with self.lock:
                self.frame_pub[f.seq] = f.stamp_ns
                self.transport_ms.append((now - f.stamp_ns) / 1e6)

    def _det(self, sample):
        d = self._decode(Detections, sample)
        if d:
            with self.lock:
                self.det_pub[d.expert][d.seq] = d.stamp_ns
                self.infer_ms[d.expert].append(d.inference_ms)

    def _target(self, sample):
        t = self._decode(Target, sample)
        if t:
            with self.lock:
                self.target_pub[t.seq] = t.stamp_ns

    def _cmd(self, sample):
        now = time.time_ns()
        c = self._decode(VelocityCommand, sample)
        if c:
            with self.lock:
                self.cmd_pub[c.seq], self.cmd_recv[c.seq] = c.stamp_ns, now

    def report(self) -> dict:
        with self.lock:
            fusion = [(self.target_pub[s] - max(d[s] for d in self.det_pub.values() if s in d)) / 1e6
                      for s in self.target_pub if any(s in d for d in self.det_pub.values())]
            ctrl = [(self.cmd_pub[s] - self.target_pub[s]) / 1e6 for s in self.cmd_pub if s in self.target_pub]
            e2e = [(self.cmd_recv[s] - self.frame_pub[s]) / 1e6 for s in self.cmd_recv if s in self.frame_pub]
            rows = {"frame transport": self.transport_ms, "fusion": fusion, "controller": ctrl, "end to end": e2e}
            rows.update({f"{e} inference": self.infer_ms[e] for e in EXPERTS})
            dropped = {e: len(self.frame_pub) - len(self.det_pub[e]) for e in EXPERTS}
            gaps = {e: _max_gap(sorted(self.det_pub[e])) for e in EXPERTS}
        return {"rows": {k: _pcts(v) for k, v in rows.items()}, "frames": len(self.frame_pub), "dropped": dropped,
                "max_gap": gaps}


def _pcts(v) -> dict:
    if not v:
        return {"n": 0}
    a = np.asarray(v)
    return {"n": len(a), "p50": float(np.percentile(a, 50)), "p95": float(np.percentile(a, 95)),
            "p99": float(np.percentile(a, 99))}


def _max_gap(seqs: list[int]) -> int:
    """The most consecutive frames an expert skipped (0 = kept up with every frame)."""
    return max((b - a - 1 for a, b in zip(seqs, seqs[1:])), default=0)


def main(a) -> int:
    model = ModelConfig("dual")
    req = ResetRequest(trial="latency", x=a.start[0], y=a.start[1], z=a.start[2], scene_seed=a.scene_seed,
                       mode="realtime", camera_hz=10.0, time_limit_s=a.time_limit_s)
    # In real time a frame an expert skipped never comes: decide after ~one frame period.
    with LandingRunner(model, namespace="bench/latency", extra_env={"FUSION_DEADLINE_S": "0.08"}) as runner:
        probe = Probe(runner, req.trial)
        res = runner.fly(req)
        time.sleep(0.3)
        rep = probe.report()
    print(f"landing in real time: {res.outcome} ({res.reason}), error {res.error_m:.2f} m, {rep['frames']} frames")
    print(f"{'hop':>18} {'n':>6} {'p50 ms':>8} {'p95 ms':>8} {'p99 ms':>8}")
    for name, r in rep["rows"].items():
        if r["n"]:
            print(f"{name:>18} {r['n']:6d} {r['p50']:8.2f} {r['p95']:8.2f} {r['p99']:8.2f}")
    for e in EXPERTS:
        print(f"{e} expert: {rep['dropped'][e]} frames not processed, at most {rep['max_gap'][e]} in a row")
    t99 = rep["rows"]["frame transport"].get("p99", float("nan"))
    e95 = rep["rows"]["end to end"].get("p95", float("nan"))
    print(f"transport_p99_ms={t99:.2f} e2e_p95_ms={e95:.2f}")
    return 0 if res.success else 1


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m bench.latency", description=__doc__.splitlines()[0])
    p.add_argument("--start", type=floats(3, "--start"), default=[-72.0, 68.0, 80.0], help="start X,Y,Z, m")
    p.add_argument("--scene-seed", type=int, default=0)
    p.add_argument("--time-limit-s", type=float, default=150.0)
    return p.parse_args(join_negative_values(sys.argv[1:] if argv is None else list(argv)))


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING)
    sys.exit(main(parse_args()))
