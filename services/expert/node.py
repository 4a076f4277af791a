"""An expert detector service: newest camera frame in, Detections out.

    python -m services.far_expert  [--weights weights/far.pt]  [options]
    python -m services.near_expert [--weights weights/near.pt] [options]

Reads ``{ns}/sim/frame`` (or ``{ns}/camera/frame`` with ``--frame-source
camera``: a real camera, services.camera); publishes ``{ns}/expert/<far|near>/detections``
for every frame it processes (boxes in frame pixels, after NMS, with the
frame's seq and the inference time); holds ``{ns}/alive/<far|near>_expert``.

A slow detector must never work on stale images: the subscriber keeps only
the newest frame (a ring of one), and frames it overwrote are counted; a
frame not newer than the last one processed (same trial, seq not higher) is
skipped, counted and logged once. At exit one line of counts is logged.

With fusion's ``--schedule gated``, ``{ns}/fusion/schedule`` says which experts
run on the next frame; an expert not asked answers that frame at once with an
empty ``skipped`` Detections (so fusion never waits for it), except on the
schedule's probe frames. No schedule, one older than the previous frame, or
fusion's liveliness token gone: it runs on every frame.
"""
from __future__ import annotations

import argparse
import logging
import os
import threading
import time
from dataclasses import dataclass

from common.messages import Detections, Frame, MessageError, Schedule

# A JPEG of a few kB may claim up to 65535x65535 px, and OpenCV decodes all of
# it before Frame.image can compare the size (30000x30000: 5 GB and 30 s).
# Cap what it decodes at the largest Frame. OpenCV reads this when it loads,
# so it must be set before anything imports cv2 (nothing above does).
os.environ.setdefault("OPENCV_IO_MAX_IMAGE_PIXELS", str(Frame.MAX_SIDE ** 2))

import numpy as np  # noqa: E402
import zenoh  # noqa: E402

from common import session as zs  # noqa: E402
from common import params  # noqa: E402
from common.params import check, param  # noqa: E402
from common.keys import FRAME_SOURCES, Keys  # noqa: E402
from common.service import Inbox, Latest, payload_bytes, stop_on_signals  # noqa: E402
from common.trial_gate import TrialGate  # noqa: E402
from detector.backends import BACKENDS, DEVICES, PRECISIONS  # noqa: E402  (torch-free: numpy and OpenCV)
from detector.inference import window_at  # noqa: E402

log = logging.getLogger("expert")

DEFAULT_WEIGHTS = {"far": "weights/far.pt", "near": "weights/near.pt"}


class ExpertCore:
    """Pure core: Frame -> Detections (no Zenoh).

    ``admit(frame)`` says whether a frame is new: one whose (trial, seq) is not
    newer than the last frame processed (a duplicate, or out of order) is
    skipped and counted in ``counts`` by kind (``duplicate``, ``out_of_order``),
    the first of each kind logged at WARNING, later ones at DEBUG. A frame of
    another trial is new: each trial's seqs start again.
    """

    def __init__(self, name: str, detector):
        self.name, self.detector = name, detector
        # Its weights file's confidence calibration (detector.calibration); none: conf_cal is not sent.
        cal = getattr(detector, "calibration", None)
        self.calibration = cal if cal is not None and not cal.identity else None
        # The trial and seq of the last frame processed; an expert keeps nothing per trial worth
        # protecting, so a late frame of an old trial is simply processed (no ended trials).
        self.gate = TrialGate(log, remember_ended=False)
        self.counts = self.gate.counts
        # The side, px, of its network for a window of the frame (0: always the whole frame), and frames read so.
        self.window_input = int(getattr(detector, "window_input", 0) or 0)
        self.windowed = 0

    def admit(self, frame: Frame) -> bool:
        kind = self.gate.seq_fault(frame.trial, frame.seq)
        if kind is None:
            return True
        self.gate.ignore(kind, f"frame seq {frame.seq} of trial {frame.trial!r} skipped: not newer than the last "
                               f"processed, seq {self.gate.last_seq}")
        return False

    @staticmethod
    def standing(frame: Frame, schedule: Schedule | None, fusion_alive: bool) -> Schedule | None:
        """Fusion's ``schedule`` if it stands for ``frame``: of the frame's trial, made for this frame or the one
        before, while fusion is alive. Anything else (no schedule, an older one, fusion gone) is no schedule:
        the expert runs on the whole frame, so a dead fusion or a lost message never starves the experts."""
        if schedule is None or not fusion_alive or schedule.trial != frame.trial:
            return None
        return schedule if 0 <= frame.seq - schedule.seq <= 1 else None

    def skips(self, frame: Frame, schedule: Schedule | None, fusion_alive: bool) -> bool:
        """Whether a standing schedule does not ask for this expert on ``frame`` (nor probes this seq)."""
        standing = self.standing(frame, schedule, fusion_alive)
        return standing is not None and not standing.asks(self.name, frame.seq)

    def window_centre(self, frame: Frame, schedule: Schedule | None, fusion_alive: bool) -> list[float] | None:
        """The centre of the window to read ``frame`` in (a standing schedule's, for an expert with a window
        input), or None: the whole frame."""
        standing = self.standing(frame, schedule, fusion_alive)
        return standing.window if self.window_input and standing is not None and standing.window else None

    def skipped(self, frame: Frame, received_ns: int = 0) -> Detections:
        """The answer to a skipped frame: no boxes, ``skipped`` set (fusion pairs it and does not wait)."""
        self.gate.follow(frame.trial)
        self.gate.accept(frame.seq)
        self.counts["by_schedule"] += 1
        return Detections(seq=frame.seq, t=frame.t, trial=frame.trial, expert=self.name, skipped=True,
                          input_size=int(self.detector.input_size), frame_stamp_ns=frame.stamp_ns,
                          received_ns=received_ns, fx=frame.fx, fy=frame.fy, cx=frame.cx, cy=frame.cy)

    def update(self, frame: Frame, key: str = "frame", received_ns: int = 0,
               window_centre: list[float] | None = None) -> Detections:
        """Detect on ``frame`` (raises MessageError for a JPEG that does not decode).
        ``received_ns``: wall clock when the frame arrived (0 = unknown), passed on
        with the frame's stamp so that transport is measured where frames are used.
        ``window_centre``: read only the window around it (:meth:`window_centre`; needs a window input)."""
        img = frame.image(key)
        window = None
        if window_centre and self.window_input:
            window = window_at(img.shape[:2], window_centre, self.window_input, self.detector.input_size)
            self.windowed += 1
        t0, c0 = time.perf_counter(), time.thread_time()
        boxes = np.asarray(self.detector.detect(img, with_sigma=True, window=window), dtype=np.float64)
        ms = (time.perf_counter() - t0) * 1000.0
        cpu_ms = (time.thread_time() - c0) * 1000.0  # one intra-op thread: the runtime computes on this one
        rows = boxes.reshape(len(boxes), -1) if boxes.size else np.zeros((0, 6))
        rows[:, 4] = np.clip(rows[:, 4], 0.0, 1.0)
        sigma = [round(s, 3) for s in rows[:, 5].tolist()] if rows.shape[1] > 5 else []
        cal = self.calibration
        conf_cal = [round(p, 4) for p in cal.apply(rows[:, 4], rows[:, 2], rows[:, 3]).tolist()] if cal else []
        self.gate.follow(frame.trial)
        self.gate.accept(frame.seq)
        return Detections(seq=frame.seq, t=frame.t, trial=frame.trial, expert=self.name, boxes=rows[:, :5].tolist(),
                          sigma_px=sigma, conf_cal=conf_cal, cpu_ms=cpu_ms, window=list(window or ()),
                          inference_ms=ms, input_size=int(self.detector.input_size),
                          frame_stamp_ns=frame.stamp_ns, received_ns=received_ns,
                          fx=frame.fx, fy=frame.fy, cx=frame.cx, cy=frame.cy)


class ExpertNode:
    """Thin Zenoh shell: subscriber -> newest-frame slot -> worker -> publisher."""

    def __init__(self, session, keys: Keys, core: ExpertCore, frame_source: str = "sim"):
        self.keys, self.core = keys, core
        self.frame_key = keys.frames_from(frame_source)
        self.inbox = Inbox(log)
        self.slot: Latest[tuple[int, bytes]] = Latest()  # (received_ns, payload)
        self.pub = session.declare_publisher(keys.detections(core.name))
        self.sub = session.declare_subscriber(self.frame_key, self._receive)
        self.token = session.liveliness().declare_token(keys.alive(f"{core.name}_expert"))
        self.processed = 0
        # Fusion's schedule (--schedule gated): the newest one, and whether fusion is alive to stand by it.
        self.schedule: Schedule | None = None
        self.fusion_alive = False
        self._fusion_key = keys.alive("fusion")
        self.schedule_sub = session.declare_subscriber(keys.schedule, self._on_schedule)
        self.fusion_sub = session.liveliness().declare_subscriber(self._fusion_key, self._on_fusion, history=True)

    def _on_schedule(self, sample) -> None:
        sched = self.inbox.decode(Schedule, payload_bytes(sample), str(sample.key_expr))
        if sched is not None:
            self.schedule = sched  # one reference swap: the worker reads whichever it finds

    def _on_fusion(self, sample) -> None:
        self.fusion_alive = sample.kind == zenoh.SampleKind.PUT
        if not self.fusion_alive:
            self.schedule = None  # fusion gone: run every frame

    def _receive(self, sample) -> None:
        payload = payload_bytes(sample)
        self.slot.put((time.time_ns(), payload))  # stamped after the copy out of Zenoh: part of transport

    def run(self, stop: threading.Event) -> None:
        while not stop.is_set():
            item = self.slot.take(timeout=0.1)
            if item is None:
                continue
            received_ns, payload = item
            frame = self.inbox.decode(Frame, payload, self.frame_key)
            if frame is None or not self.core.admit(frame):
                continue
            if self.core.skips(frame, self.schedule, self.fusion_alive):
                self.pub.put(self.core.skipped(frame, received_ns).encode())
                continue
            try:
                det = self.core.update(frame, self.frame_key, received_ns,
                                       self.core.window_centre(frame, self.schedule, self.fusion_alive))
            except (MessageError, ValueError) as e:  # undecodable JPEG, impossible image
                self.inbox.drop(self.frame_key, e.reason if isinstance(e, MessageError) else str(e))
                continue
            self.pub.put(det.encode())
            self.processed += 1


def load_detector(expert: str, args):
    """The detector of its weights file on ``args.backend`` (torch is imported only for the torch backend, or
    when a refused exported file falls back to it, which is logged); a bad weights file is a one-line SystemExit."""
    from detector.backends import WeightsError, WindowInputError, load_expert

    try:
        return load_expert(args.weights, args.backend, conf_threshold=args.conf, nms_iou=args.nms_iou,
                           threads=args.threads, device=args.device, precision=args.precision,
                           window_input=args.window_input)
    except WeightsError as e:
        raise SystemExit(f"{expert}_expert: --weights: {e}") from None
    except WindowInputError as e:
        raise SystemExit(f"{expert}_expert: --window-input (env EXPERT_WINDOW_INPUT): {e}") from None
    except ValueError as e:  # a device this machine lacks
        raise SystemExit(f"{expert}_expert: --device (env EXPERT_DEVICE): {e}") from None


# Linux scheduling policies an expert may take (no privilege needed for any of them).
POLICIES = {"other": os.SCHED_OTHER, "batch": os.SCHED_BATCH, "idle": os.SCHED_IDLE}


def claim_cpu(cpus: set[int] | None) -> None:
    """Keep this process on ``cpus`` (before torch and Zenoh start their threads, which inherit it)."""
    if cpus:
        os.sched_setaffinity(0, cpus)


def process_threads() -> set[int]:
    """Native ids of this process's threads now (Linux's /proc/self/task)."""
    return {int(t) for t in os.listdir("/proc/self/task")}


def lower_inference_thread(nice: int, policy: str = "other", tids: set[int] | None = None) -> None:
    """Lower the threads that run the network, the calling thread unless ``tids`` are given (main: every thread
    up after the warm-up, i.e. this one and the runtime's intra-op pool, before Zenoh starts): scheduling
    ``policy``, then ``nice`` added (Linux keeps both per thread). Called once Zenoh's threads run, which keep
    the process's: a frame for this expert is taken off the link at once, not behind its own convolution on a
    shared core (the loop's transport tail at 20 Hz). The light services (router, sim, fusion, controller)
    preempt the convolution; ``idle`` (SCHED_IDLE) makes every normal thread that wakes preempt it (the
    scheduler's rule for that class); it still gets every idle cycle. All of the pool, not the calling thread
    alone: with ``--threads 2`` a pool thread left at the process's niceness starves the other expert's lowered
    share of the same frame (measured, session 31: the far expert 61 ms a frame in the loop, 32 alone)."""
    for tid in {threading.get_native_id()} if tids is None else tids:
        try:
            if policy != "other":
                os.sched_setscheduler(tid, POLICIES[policy], os.sched_param(0))
            if nice:
                os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + nice))
        except ProcessLookupError:  # a pool thread that has ended since
            continue


def main(expert: str, args: argparse.Namespace) -> None:
    keys = zs.keys_from_args(args)
    conf = zs.config_from_args(args)  # a bad login/TLS combination exits here, before torch loads
    claim_cpu(cpu_set(args.cpus))
    detector = load_detector(expert, args)
    warm_up(detector)
    compute = process_threads()  # this thread and the runtime's pool, which the warm-up started; not Zenoh's
    stop = stop_on_signals()
    with zs.open_session(conf, stop) as session:
        node = ExpertNode(session, keys, ExpertCore(expert, detector), args.frame_source)
        lower_inference_thread(args.nice, args.policy, compute)  # Zenoh's threads are up and keep the process's
        log.info("%s expert ready on %s (frames %s, input %d, window input %s, conf %.2f, %d threads, inference "
                 "policy %s nice %d, cpus %s, weights %s, backend %s %s, confidence %s)", expert, keys.ns,
                 node.frame_key, detector.input_size, node.core.window_input or "none", args.conf, args.threads,
                 args.policy, os.nice(0),
                 ",".join(map(str, sorted(os.sched_getaffinity(0)))), args.weights, detector.backend,
                 detector.precision,
                 "calibrated" if node.core.calibration else "uncalibrated (no fit in the weights file)")
        node.run(stop)
        skipped = " ".join(f"{k}={n}" for k, n in sorted(node.core.counts.items())) or "none"
        log.info("%s expert stopped: %d frames processed (%d in a window), %d overwritten unseen, %d bad dropped, "
                 "skipped: %s", expert, node.processed, node.core.windowed, node.slot.overwritten, node.inbox.dropped,
                 skipped)


def warm_up(detector, calls: int = 2) -> None:
    """A few detections on a blank frame before the service says it is alive: torch optimises a traced
    graph on its first calls (seconds for the far network on a busy host), and no real frame may wait for
    that (a restarted expert must answer its first frame at its usual speed)."""
    t0 = time.perf_counter()
    blank = np.zeros((448, 448, 3), np.uint8)
    for _ in range(calls):
        detector.detect(blank, with_sigma=True)
    log.info("warmed up in %.1f s (%d detections on a blank frame)", time.perf_counter() - t0, calls)


def cpu_set(text: str) -> set[int] | None:
    """``"0,1"`` -> {0, 1}; empty -> None (any CPU). ValueError unless they are CPUs this process may use."""
    if not text.strip():
        return None
    allowed = os.sched_getaffinity(0)
    try:
        cpus = {int(c) for c in text.split(",") if c.strip()}
    except ValueError:
        raise ValueError(f"{text!r} is not comma-separated CPU numbers") from None
    if not cpus or not cpus <= allowed:
        raise ValueError(f"{text!r} not among this machine's CPUs {sorted(allowed)}")
    return cpus


def _cpu_problem(text: str) -> str | None:
    try:
        cpu_set(text)
    except ValueError as e:
        return str(e)
    return None


@dataclass(frozen=True)
class ExpertConfig:
    """Everything an expert service is told (both experts take the same options)."""

    weights: str = param("", "weights file, its input size is the expert's (empty: weights/<far|near>.pt)")
    backend: str = param("torch", "what runs the network: torch (the weights file), or onnxruntime or openvino (the "
                                  "exported file beside it, weights/<far|near>.onnx from python -m experiments.export; "
                                  "one not made from the weights file is refused and torch runs, logged)",
                         choices=BACKENDS)
    precision: str = param("f32", "the network's arithmetic: f32 (torch's boxes within 1e-3 px), or bf16 (openvino "
                                  "only, on a CPU with AVX512_BF16 or AMX, else f32, logged; held to the test-set "
                                  "bound of weights/MODEL_CARD.md)", choices=PRECISIONS)
    device: str = param("cpu", "where the network runs: cpu, or cuda (a GPU; resize, decoding and NMS stay on the "
                               "CPU; onnxruntime needs its CUDA provider, else torch runs, logged; refused at start "
                               "on a machine without CUDA)", choices=DEVICES)
    conf: float = param(0.5, "confidence threshold, chosen on validation scenes (weights/MODEL_CARD.md)", lo=0.0,
                        hi=1.0)
    nms_iou: float = param(0.5, "NMS IoU threshold", lo=0.0, hi=1.0)
    window_input: int = param(0, "side of the network's input for a window of the frame, read when fusion's "
                                 "schedule names one (fusion --schedule-window): the window is this / the input "
                                 "of each frame side, so the pad keeps its whole-frame scale (0: always the whole "
                                 "frame; a multiple of 32 below the input; openvino or torch backend)", "px",
                              lo=0, hi=4096)
    threads: int = param(1, "intra-op threads of torch or the backend's runtime (two experts share two cores)",
                         "threads", lo=1, hi=64)
    nice: int = param(10, "niceness added to the inference thread (Zenoh's threads keep the process's): the "
                          "network yields the CPU to the light services and to this expert's own frame "
                          "intake", lo=0, hi=19)
    policy: str = param("other", "Linux scheduling policy of the inference thread: other, batch or idle "
                                 "(SCHED_IDLE: any light service that wakes preempts the network)",
                        choices=tuple(POLICIES))
    frame_source: str = param("sim", "whose frames to read: sim ({ns}/sim/frame) or camera ({ns}/camera/frame, "
                                     "services.camera)", choices=FRAME_SOURCES)
    cpus: str = param("", "CPU numbers to run on, comma-separated, e.g. 1 (empty: any)", validate=_cpu_problem,
                      range_note="this machine's CPUs")

    def __post_init__(self) -> None:
        check(self)


ENV_PREFIX = "EXPERT"
DECLARATIONS = [(ExpertConfig, ENV_PREFIX)]  # the README table is generated from these


def build_parser(expert: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=f"python -m services.{expert}_expert",
                                description=f"The {expert}-range helipad expert: frames in, detections out.")
    params.add_options(p, ExpertConfig, ENV_PREFIX, "expert")
    zs.add_args(p)
    return p


def parse_args(expert: str, argv=None) -> argparse.Namespace:
    p = build_parser(expert)
    args = p.parse_args(argv)
    args.weights = args.weights or DEFAULT_WEIGHTS[expert]
    if args.precision == "bf16" and args.backend != "openvino":
        p.error(f"--precision (env EXPERT_PRECISION) bf16: only --backend openvino runs bf16, not {args.backend}")
    return args


def entry(expert: str) -> None:
    args = parse_args(expert)
    zs.setup_logging(args.log_level, f"{expert}_expert")
    main(expert, args)
