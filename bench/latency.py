"""Latency of the loop in real time, from real-time landings.

    python -m bench.latency [--start X,Y,Z] [--scene-seed S] [--paper-starts K] [--pin-experts [split|shared]]
                            [--camera-hz H] [--schedule both|gated] [--schedule-rule expert|size]
                            [--schedule-ambiguous-both] [--schedule-window] [--expert-threads N]
                            [--record DIR] [--floor-frames N]

Runs the dual stack (router and service processes from compose.yaml) with
the sim in real-time mode (wall-clock pacing, ``--camera-hz`` camera, default
10 Hz; fusion decides a frame about one frame period after its first
detections; ``--schedule gated``: fusion's compute-aware expert schedule) and one landing
(or, with ``--paper-starts K``, the first K starts of the paper's protocol as
``make run`` draws them, one after another), and reports, pooled over the
landings, p50/p95/p99 of:

- frame transport: publish (Frame.stamp_ns) to receipt by each expert's
  subscriber, through the router (pooled, and per expert);
- each expert's inference (Detections.inference_ms, resize + network + NMS) on
  the frames it ran its network (not those fusion's schedule let it skip);
- fusion: the later expert's Detections published -> Target published;
- controller: Target published -> VelocityCommand published;
- end to end: Frame published -> VelocityCommand of that frame received here;
  also split by the frames on which one expert ran and those on which both did
  (the schedule's probes and hand-over band, where they compete for the CPUs);

and the frames each expert never processed; an expert whose median inference
is longer than the camera's period is named (that host cannot keep up at this
rate, whatever the schedule). All stamps are this machine's
wall clock. After the landings it measures the link's floor in the same run:
bench.transport's raw frame through a router of its own with nothing else
loading it, at the camera's rate (``--floor-frames``, default 1000: its p99 is then
the tenth-largest sample, not the second of 200, which moved by 2x between runs; 0
to leave it out). The
last line is ``transport_p99_ms=<n> floor_p99_ms=<n> e2e_p95_ms=<n>``. With
``--record DIR`` every landing is flown twice, without and then with
services.recorder recording it, each variant reported on its own, and the
last line adds ``e2e_p95_ms_recording=<n> e2e_p95_delta_ms=<n>``.
"""
from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from common.keys import EXPERTS
from common.messages import Detections, Frame, MessageError, ResetRequest, Target, VehicleState, VelocityCommand
from common.argtypes import floats, join_negative_values, non_negative_int, positive_float, positive_int
from experiments.runner import LandingRunner, ModelConfig
from experiments.trials import PAPER_PROTOCOL as PAPER, schedule_env, schedule_service_env
from services.fusion.core import SCHEDULE_RULES, SCHEDULES

log = logging.getLogger("bench.latency")

DEADLINE_PERIODS = 0.8  # fusion decides a frame this many camera periods after its first detections
FLOOR_FRAMES = 1000  # the floor's p99 is its 10th-largest sample (of 200 it was the 2nd, and moved by 2x)


class Probe:
    """Subscribes to every hop and keeps publish/receive stamps per seq.

    Frame transport is what each expert saw: its Detections carry the frame's
    stamp and the wall clock at which its subscriber had the frame. The probe
    counts frames by the sim's VehicleState (published with each frame) and
    does not subscribe to frames itself unless ``probe_frames``: a third
    602 kB copy per frame, decoded in this busy process, would load the very
    path it measures (its own receipt times are then a row of their own).
    """

    def __init__(self, runner: LandingRunner, trial: str, probe_frames: bool = False):
        self.trial, self.lock = trial, threading.Lock()
        self.frames, self.frame_stamp, self.cmd_recv = set(), {}, {}
        self.det_pub = defaultdict(dict)  # expert -> seq -> stamp
        self.infer_ms, self.transport_ms = defaultdict(list), defaultdict(list)  # by expert (or "probe")
        self.ran = defaultdict(set)  # seq -> the experts that ran their network on it (not skipped by the schedule)
        self.target_pub, self.cmd_pub = {}, {}
        self.unseen = 0  # Targets fusion marked unseen (an expert never answered their frame, no box chosen)
        k, s = runner.keys, runner.session
        self.subs = [s.declare_subscriber(k.state, self._state), s.declare_subscriber(k.target, self._target),
                     s.declare_subscriber(k.cmd, self._cmd)]
        self.subs += [s.declare_subscriber(k.detections(e), self._det) for e in EXPERTS]
        if probe_frames:
            self.subs.append(s.declare_subscriber(k.frame, self._frame))

    def _decode(self, cls, sample):
        try:
            msg = cls.decode(sample.payload.to_bytes(), str(sample.key_expr))
        except MessageError:
            return None
        return msg if msg.trial == self.trial else None

    def _state(self, sample):
        st = self._decode(VehicleState, sample)
        if st:
            with self.lock:
                self.frames.add(st.seq)

    def _frame(self, sample):
        now = time.time_ns()
        f = self._decode(Frame, sample)
        if f:
            with self.lock:
                self.transport_ms["probe"].append((now - f.stamp_ns) / 1e6)

    def _det(self, sample):
        d = self._decode(Detections, sample)
        if d:
            with self.lock:
                self.det_pub[d.expert][d.seq] = d.stamp_ns
                if not d.skipped:  # a skipped frame's 0 ms is no inference time
                    self.infer_ms[d.expert].append(d.inference_ms)
                    self.ran[d.seq].add(d.expert)
                if d.frame_stamp_ns and d.received_ns:
                    self.frame_stamp[d.seq] = d.frame_stamp_ns
                    self.transport_ms[d.expert].append((d.received_ns - d.frame_stamp_ns) / 1e6)

    def _target(self, sample):
        t = self._decode(Target, sample)
        if t:
            with self.lock:
                self.target_pub[t.seq] = t.stamp_ns
                self.unseen += t.unseen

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
            e2e = {s: (self.cmd_recv[s] - self.frame_stamp[s]) / 1e6 for s in self.cmd_recv if s in self.frame_stamp}
            rows = {"frame transport": [v for e in EXPERTS for v in self.transport_ms[e]]}
            rows.update({f"transport to {name}": v for name, v in sorted(self.transport_ms.items())})
            rows.update({"fusion": fusion, "controller": ctrl, "end to end": list(e2e.values())})
            rows.update(split_by_ran(e2e, self.ran))
            rows.update({f"{e} inference": self.infer_ms[e] for e in EXPERTS})
            dropped = {e: len(self.frames) - len(self.det_pub[e]) for e in EXPERTS}
            gaps = {e: _max_gap(sorted(self.det_pub[e])) for e in EXPERTS}
        return {"samples": rows, "frames": len(self.frames), "dropped": dropped, "max_gap": gaps,
                "unseen": self.unseen}

    def close(self) -> None:
        for sub in self.subs:
            sub.undeclare()


def split_by_ran(e2e: dict[int, float], ran: dict[int, set]) -> dict[str, list[float]]:
    """``e2e`` (seq -> ms) in two rows: the frames on which one expert ran its network, and those on which both
    did. A frame no expert's answer says ran is in neither."""
    rows: dict[str, list[float]] = {"e2e, one expert": [], "e2e, both experts": []}
    for seq, ms in e2e.items():
        n = len(ran.get(seq, ()))
        if n:
            rows["e2e, one expert" if n == 1 else "e2e, both experts"].append(ms)
    return rows


def _pcts(v) -> dict:
    if not v:
        return {"n": 0}
    a = np.asarray(v)
    return {"n": len(a), "p50": float(np.percentile(a, 50)), "p95": float(np.percentile(a, 95)),
            "p99": float(np.percentile(a, 99))}


def _max_gap(seqs: list[int]) -> int:
    """The most consecutive frames an expert skipped (0 = kept up with every frame)."""
    return max((b - a - 1 for a, b in zip(seqs, seqs[1:])), default=0)


def requests(a) -> list[ResetRequest]:
    """The landings to fly: ``--start``, or the paper's first K starts (seed 0)."""
    if not a.paper_starts:
        return [ResetRequest(trial="latency", x=a.start[0], y=a.start[1], z=a.start[2], scene_seed=a.scene_seed,
                             mode="realtime", camera_hz=a.camera_hz, time_limit_s=a.time_limit_s)]
    from experiments.trials import draw_starts

    starts = draw_starts(max(10, a.paper_starts), 0, PAPER["x0"], PAPER["y0"], PAPER["z0"])[:a.paper_starts]
    return [ResetRequest(trial=f"latency-{s['trial']}", x=s["x"], y=s["y"], z=s["z"], yaw=s["yaw"],
                         scene_seed=a.scene_seed, helipad_x=PAPER["helipad"][0], helipad_y=PAPER["helipad"][1],
                         mode="realtime", camera_hz=a.camera_hz, time_limit_s=a.time_limit_s) for s in starts]


def merge(reports: list[dict]) -> dict:
    """Pool the per-landing samples: percentiles of all hops of all landings."""
    out = {"rows": defaultdict(list), "frames": 0, "dropped": defaultdict(int), "max_gap": defaultdict(int),
           "unseen": 0}
    for rep in reports:
        for k, v in rep["samples"].items():
            out["rows"][k] += v
        out["frames"] += rep["frames"]
        out["unseen"] += rep.get("unseen", 0)
        for e in EXPERTS:
            out["dropped"][e] += rep["dropped"][e]
            out["max_gap"][e] = max(out["max_gap"][e], rep["max_gap"][e])
    out["rows"] = {k: _pcts(v) for k, v in out["rows"].items()}
    return out


def expert_env(pin: str | None, policy: str | None, backend: str | None = None, threads: int | None = None) -> dict:
    """Per-expert environment: ``pin`` "split" puts the far expert (the loop's
    long pole) alone on the last CPU and the near one on the others; "shared"
    puts both on the last CPU, leaving the others to the router, sim, fusion
    and controller (the transport path); ``policy`` is their scheduling policy
    (``--policy`` of the experts); ``backend`` ``NAME[:PRECISION]`` what runs
    their networks (f32 unless a precision is given); ``threads`` each
    expert's intra-op threads (EXPERT_THREADS)."""
    env = {e: {} for e in ("far_expert", "near_expert")}
    if backend:
        name, _, precision = backend.partition(":")
        for e in env.values():
            e.update(EXPERT_BACKEND=name, EXPERT_PRECISION=precision or "f32")
    if pin:
        cpus = sorted(os.sched_getaffinity(0))
        far = cpus[-1:]
        near = far if pin == "shared" else (cpus[:-1] or far)  # one CPU only: nothing to split
        env["far_expert"]["EXPERT_CPUS"] = ",".join(map(str, far))
        env["near_expert"]["EXPERT_CPUS"] = ",".join(map(str, near))
    for e in env.values():
        if policy:
            e["EXPERT_POLICY"] = policy
        if threads:
            e["EXPERT_THREADS"] = str(threads)
    return env


def service_env(a) -> dict:
    """Each expert's environment: :func:`expert_env`'s, with the schedule's (the far expert's window input)."""
    env = expert_env(a.pin_experts, a.expert_policy, a.expert_backend, a.expert_threads)
    for name, extra in schedule_service_env(a).items():
        env[name].update(extra)
    return env


def expert_backend(text: str) -> str:
    """``--expert-backend``'s value, checked: a backend and, after a colon, a precision it runs (argparse type)."""
    from detector.backends import check_precision

    name, _, precision = text.partition(":")
    try:
        check_precision(name, precision or "f32")
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"--expert-backend: {e}") from None
    return text


def main(a) -> int:
    model = ModelConfig("dual")
    variants = ("plain", "recorded") if a.record else ("plain",)
    reports, results = {v: [] for v in variants}, []
    rule = (f" (rule {a.schedule_rule}{', ambiguous both' * a.schedule_ambiguous_both}"
            f"{', far expert in a window' * a.schedule_window})") * (a.schedule == "gated")
    print(f"experts: {a.expert_backend or 'compose.yaml backend and precision'}, schedule {a.schedule}{rule}, "
          f"pinned {a.pin_experts or 'no'}, policy {a.expert_policy or 'compose.yaml'}, "
          f"threads {a.expert_threads or 'compose.yaml'}")
    # In real time a frame an expert skipped never comes: decide after ~one frame period.
    env = {"FUSION_DEADLINE_S": f"{DEADLINE_PERIODS / a.camera_hz:.4f}", "FUSION_SCHEDULE": a.schedule,
           **schedule_env(a)}
    with LandingRunner(model, namespace="bench/latency", extra_env=env,
                       service_env=service_env(a)) as runner:
        for req in requests(a):
            for variant in variants:  # each start flown once per variant, one after the other
                if variant == "recorded":  # a trial id of its own: the experts skip seqs not newer than a trial's last
                    req = dataclasses.replace(req, trial=f"{req.trial}-recorded")
                probe = Probe(runner, req.trial, a.probe_frames)
                mcap = a.record / f"{req.trial}.mcap" if variant == "recorded" else None
                res = runner.fly(req, record_mcap=mcap)
                time.sleep(0.3)
                probe.close()
                reports[variant].append(probe.report())
                results.append(res)
                print(f"landing in real time from ({req.x:.1f}, {req.y:.1f}, {req.z:.0f}){' recorded' * bool(mcap)}: "
                      f"{res.outcome} ({res.reason}), error {res.error_m:.2f} m, {reports[variant][-1]['frames']} frames",
                      flush=True)
    landed = sum(r.success for r in results)
    print(f"landed {landed} of {len(results)}; mean error of the landings "
          f"{np.mean([r.error_m for r in results if r.success] or [float('nan')]):.2f} m")
    reps = {v: merge(reports[v]) for v in variants}
    for v, rep in reps.items():
        print_report(f"{v} ({'services.recorder writing ' + str(a.record) if v == 'recorded' else 'no recorder'})"
                     if a.record else None, rep)
    for line in too_slow(reps["plain"], a.camera_hz):
        print(line)
    t99 = reps["plain"]["rows"]["frame transport"].get("p99", float("nan"))
    e95 = {v: rep["rows"]["end to end"].get("p95", float("nan")) for v, rep in reps.items()}
    floor = link_floor_p99(a.floor_frames, a.camera_hz)
    last = f"transport_p99_ms={t99:.2f} floor_p99_ms={floor:.2f} e2e_p95_ms={e95['plain']:.2f}"
    if a.record:
        last += f" e2e_p95_ms_recording={e95['recorded']:.2f} e2e_p95_delta_ms={e95['recorded'] - e95['plain']:.2f}"
    print(last)
    return 0 if landed == len(results) else 1


def link_floor_p99(frames: int, hz: float) -> float:
    """p99 of bench.transport's raw frame through a fresh router at ``hz``, nothing else loading it, ms (NaN
    with ``frames`` 0): the floor the loop's transport is held against, measured in the same run."""
    if frames <= 0:
        return float("nan")
    from bench.transport import measure

    arrivals, lost = measure(frames, hz, "tcp", "default")
    p99 = float(np.percentile(arrivals, 99)) if arrivals else float("nan")
    print(f"link floor (bench.transport, tcp, {hz:g} Hz): {len(arrivals)} frames, {lost} lost, p99 {p99:.2f} ms")
    return p99


def too_slow(rep: dict, camera_hz: float) -> list[str]:
    """A line for each expert whose median inference (over the frames it ran) is longer than the camera's frame
    period: on such a host it cannot keep up with the camera, and no schedule brings its frames inside the period,
    so the run says little about the loop."""
    period_ms = 1000.0 / camera_hz
    lines = []
    for e in EXPERTS:
        r = rep["rows"].get(f"{e} inference", {})
        if r.get("n") and r["p50"] > period_ms:
            lines.append(f"{e} expert: inference p50 {r['p50']:.1f} ms over the {camera_hz:g} Hz camera's "
                         f"{period_ms:.0f} ms period: this host cannot keep up at this rate")
    return lines


def print_report(title: str | None, rep: dict) -> None:
    if title:
        print(title)
    print(f"{'hop':>20} {'n':>6} {'p50 ms':>8} {'p95 ms':>8} {'p99 ms':>8}")
    for name, r in rep["rows"].items():
        if r["n"]:
            print(f"{name:>20} {r['n']:6d} {r['p50']:8.2f} {r['p95']:8.2f} {r['p99']:8.2f}")
    for e in EXPERTS:
        print(f"{e} expert: {rep['dropped'][e]} of {rep['frames']} frames not processed, "
              f"at most {rep['max_gap'][e]} in a row")
    print(f"fusion: {rep['unseen']} of {rep['frames']} Targets unseen (no box, and an expert never answered for "
          f"the frame)")


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m bench.latency", description=__doc__.splitlines()[0])
    p.add_argument("--start", type=floats(3, "--start"), default=[-72.0, 68.0, 80.0], help="start X,Y,Z, m")
    p.add_argument("--scene-seed", type=int, default=0)
    p.add_argument("--time-limit-s", type=positive_float("--time-limit-s"), default=150.0, help="per landing, s")
    p.add_argument("--camera-hz", type=positive_float("--camera-hz"), default=10.0, help="camera rate, Hz")
    p.add_argument("--schedule", choices=SCHEDULES, default="both",
                   help="fusion's expert schedule: both (every expert on every frame) or gated")
    p.add_argument("--schedule-rule", choices=SCHEDULE_RULES, default="expert",
                   help="with --schedule gated, fusion's rule: expert (as judged) or size (by the box's size alone)")
    p.add_argument("--schedule-ambiguous-both", action="store_true",
                   help="with --schedule gated: both experts after a frame with several boxes of an expert")
    p.add_argument("--schedule-window", action="store_true",
                   help="with --schedule gated: the far expert reads only a window of the frame around the chosen box "
                        "(experiments.trials --schedule-window)")
    p.add_argument("--floor-frames", type=non_negative_int("--floor-frames"), default=FLOOR_FRAMES,
                   help=f"frames of the link-floor measurement after the landings (default {FLOOR_FRAMES}; 0: none)")
    p.add_argument("--pin-experts", nargs="?", const="split", choices=("split", "shared"), default=None,
                   help="split (the default when given): the far expert alone on the last CPU, the near expert "
                        "on the others; shared: both experts on the last CPU, the others left to the transport path")
    p.add_argument("--expert-policy", choices=("other", "batch", "idle"), default=None,
                   help="the experts' Linux scheduling policy (default: compose.yaml's EXPERT_POLICY)")
    p.add_argument("--expert-threads", type=positive_int("--expert-threads"), default=None, metavar="N",
                   help="each expert's intra-op threads (default: compose.yaml's EXPERT_THREADS); with more than one, "
                        "leave --pin-experts out so an expert alone on a frame has every CPU")
    p.add_argument("--expert-backend", type=expert_backend, default=None, metavar="NAME[:PRECISION]",
                   help="what runs the experts' networks, e.g. onnxruntime or openvino:bf16 (default: compose.yaml's "
                        "EXPERT_BACKEND and EXPERT_PRECISION; f32 unless a precision is given)")
    p.add_argument("--probe-frames", action="store_true",
                   help="also receive every frame here and report its transport to this process (adds load)")
    p.add_argument("--paper-starts", type=positive_int("--paper-starts"), default=None, metavar="K",
                   help="fly the first K starts of the paper's protocol (seed 0) instead of --start")
    p.add_argument("--record", type=Path, default=None, metavar="DIR",
                   help="fly every landing twice, without and with services.recorder writing DIR/<trial>-recorded.mcap, "
                        "and report both (the recorder's overhead)")
    a = p.parse_args(join_negative_values(sys.argv[1:] if argv is None else list(argv)))
    if a.record is not None and a.record.exists() and not a.record.is_dir():
        p.error(f"--record: {str(a.record)!r} is a file; give a directory for the recordings")
    return a


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING)
    sys.exit(main(parse_args()))
