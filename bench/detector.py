"""Per-frame latency and memory of the near (512 px) and far (832 px) helipad experts on CPU, per backend.

Times ``detect`` on 448x448 synthetic camera frames (resize to the network
input, forward pass, decoding and NMS) with one thread (torch: one intra-op
thread; ONNX Runtime: intra- and inter-op 1; OpenVINO: one thread, one
stream), for every backend of detector.backends whose runtime is installed
and whose exported file is there, and OpenVINO again at bf16
(``openvino-bf16``; ``--int8``: also the int8 file on ONNX Runtime, timed
only). The backends take
turns, a few frames each, so that a busy host slows them alike; each median is over
``--frames`` frames after a warm-up. Then, per backend and expert, a fresh
process (multiprocessing, spawn) imports only that backend, loads the expert,
runs a few frames and reads its VmRSS from /proc/self/status. Ends with

    near_ms=<best> far_ms=<best> backend=<name> torch_near_ms=<n> torch_far_ms=<n>

where the best backend is the one with the lowest near + far median among
those held to the accuracy bound (:data:`WITHIN_BOUND`: torch's boxes within
1e-3 px, or OpenVINO's bf16, within issue 14's test-set bound; int8 is not),
named by its runtime (``backend=openvino`` for openvino-bf16: the line before it
says the precision). Budget (one thread): near <= 30 ms, far <= 80 ms; issue 14's targets: the
best backend >= 1.8x faster than torch for both experts, an expert process
<= 200 MB RSS.

    python -m bench.detector [--weights-dir weights] [--frames N] [--backends torch,onnxruntime,openvino,openvino-bf16]
                             [--int8]
                             [--device cpu|cuda]
"""
from __future__ import annotations

import argparse
import importlib.util
import logging
import multiprocessing
import os
import sys
import time

import cv2
import numpy as np

from common.argtypes import positive_int
from detector.backends import BACKENDS, DEVICES
from detector.exported import exported_path
from detector.inference import EXPERT_INPUT_SIZE as EXPERTS  # input side, px, of each expert

log = logging.getLogger("bench.detector")

FRAME_SIZE = 448  # camera frame side, px
WARMUP_FRAMES = 5
TURN_FRAMES = 5  # frames one backend runs before the next takes its turn
RSS_FRAMES = 3  # detects the RSS child runs before reading its memory
BUDGET_MS = {"near": 30.0, "far": 80.0}
TARGET_SPEEDUP, TARGET_RSS_MB = 1.8, 200.0
INT8 = "onnxruntime-int8"  # --int8: weights/<expert>.int8.onnx (experiments.export --int8) on ONNX Runtime
BF16 = "openvino-bf16"  # the exported file in OpenVINO at bf16 (EXPERT_BACKEND=openvino EXPERT_PRECISION=bf16)
VARIANTS = (*BACKENDS, BF16)  # what --backends may name
# What may be the summary's best: torch's boxes within 1e-3 px (tests/training/test_backend_parity.py), or bf16,
# whose test-set mAP50 per band and decoy false positives meet issue 14's bound (the same test; the model card's
# "Exported files"). int8 does not (the far expert's decoy false positives rise).
WITHIN_BOUND = (*BACKENDS, BF16)
RUNTIME_MODULE = {"torch": "torch", "onnxruntime": "onnxruntime", "openvino": "openvino", BF16: "openvino",
                  INT8: "onnxruntime"}


def synthetic_frames(n: int, size: int = FRAME_SIZE, seed: int = 0) -> list[np.ndarray]:
    """``n`` RGB uint8 frames: blurred-noise ground with a helipad (circle + 'H') at a random place and scale."""
    rng = np.random.default_rng(seed)
    frames = []
    for _ in range(n):
        ground = cv2.GaussianBlur(rng.integers(40, 160, (size, size, 3), dtype=np.uint8), (0, 0), 3)
        r = int(rng.integers(8, size // 4))
        cx, cy = (int(v) for v in rng.integers(r, size - r, 2))
        cv2.circle(ground, (cx, cy), r, (230, 230, 230), max(1, r // 8))
        font_scale = r / 25
        cv2.putText(ground, "H", (cx - r // 2, cy + r // 2), cv2.FONT_HERSHEY_SIMPLEX, font_scale,
                    (240, 240, 240), max(1, r // 6))
        frames.append(ground)
    return frames


def available(backend: str, weights_dir: str) -> str | None:
    """Why ``backend`` cannot be timed here (None: it can)."""
    if importlib.util.find_spec(RUNTIME_MODULE[backend]) is None:
        return f"{RUNTIME_MODULE[backend]} is not installed"
    if backend != "torch":
        files = [_exported(os.path.join(weights_dir, f"{n}.pt"), backend) for n in EXPERTS]
        missing = [p for p in files if not os.path.isfile(p)]
        if missing:
            return f"{', '.join(missing)} missing (python -m experiments.export{' --int8' if backend == INT8 else ''})"
    return None


def make_expert(name: str, backend: str, weights_dir: str, device: str = "cpu"):
    """The expert ``name`` on ``backend`` and ``device``: never a fallback, so a refused exported file
    (or a runtime without that device) stops the benchmark."""
    path = os.path.join(weights_dir, f"{name}.pt")
    if backend == "torch":
        from detector.expert import Expert, default_config  # torch is imported only here

        if os.path.isfile(path):
            return Expert(path, input_size=EXPERTS[name], threads=1, device=device)
        log.info("%s: %s not found, timing a randomly initialised default config", name, path)
        return Expert(input_size=EXPERTS[name], cfg=default_config(name), threads=1, device=device)
    from detector.backends import ExportedExpert

    runtime, precision = runtime_of(backend)
    return ExportedExpert(_exported(path, backend), path, threads=1, device=device, backend=runtime,
                          precision=precision)


def runtime_of(variant: str) -> tuple[str, str]:
    """``openvino-bf16`` -> (``openvino``, ``bf16``); the int8 file runs on ONNX Runtime; others at f32."""
    return {BF16: ("openvino", "bf16"), INT8: ("onnxruntime", "f32")}.get(variant, (variant, "f32"))


def _exported(weights: str, backend: str) -> str:
    return exported_path(weights, "int8-static" if backend == INT8 else "none")


def time_turns(experts: dict, frames: list[np.ndarray], n: int) -> dict[str, float]:
    """Median ms of ``detect`` per backend over ``n`` frames each, the backends taking turns of TURN_FRAMES."""
    for ex in experts.values():
        for i in range(WARMUP_FRAMES):
            ex.detect(frames[i % len(frames)])
    times: dict[str, list[float]] = {b: [] for b in experts}
    i = 0
    while len(next(iter(times.values()))) < n:
        for backend, ex in experts.items():
            for k in range(min(TURN_FRAMES, n - len(times[backend]))):
                frame = frames[(i + k) % len(frames)]
                t0 = time.perf_counter()
                ex.detect(frame)
                times[backend].append(time.perf_counter() - t0)
        i += TURN_FRAMES
    return {b: float(np.median(t) * 1e3) for b, t in times.items()}


def rss_child(backend: str, name: str, weights_dir: str, queue, device: str = "cpu") -> None:
    """In a fresh process: load one expert, run a few frames, report (VmRSS MB, torch loaded?)."""
    logging.basicConfig(level=logging.WARNING)
    ex = make_expert(name, backend, weights_dir, device)
    for frame in synthetic_frames(RSS_FRAMES):
        ex.detect(frame)
    queue.put((vm_rss_mb(), "torch" in sys.modules))


def vm_rss_mb(status_path: str = "/proc/self/status") -> float:
    """This process's resident set size, MB (VmRSS)."""
    with open(status_path) as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"{status_path}: no VmRSS line")


def measure_rss(backend: str, name: str, weights_dir: str, device: str = "cpu") -> tuple[float, bool]:
    """(RSS MB, torch loaded) of a fresh spawned process holding expert ``name`` on ``backend``."""
    ctx = multiprocessing.get_context("spawn")  # not fork: the child must not inherit this process's imports
    queue = ctx.Queue()
    proc = ctx.Process(target=rss_child, args=(backend, name, weights_dir, queue, device))
    proc.start()
    try:
        return queue.get(timeout=300)
    finally:
        proc.join(timeout=30)


def best_backend(ms: dict[str, dict[str, float]]) -> str:
    """The variant with the lowest near + far median, among those within the accuracy bound (int8 is not)."""
    return min((b for b in ms if b in WITHIN_BOUND), key=lambda b: ms[b]["near"] + ms[b]["far"])


def summary_line(ms: dict[str, dict[str, float]]) -> str:
    best = best_backend(ms)
    return (f"near_ms={ms[best]['near']:.1f} far_ms={ms[best]['far']:.1f} backend={runtime_of(best)[0]} "
            f"torch_near_ms={ms['torch']['near']:.1f} torch_far_ms={ms['torch']['far']:.1f}")


def main(weights_dir: str = "weights", frames: int = 50, backends: tuple[str, ...] = VARIANTS,
         int8: bool = False, device: str = "cpu") -> dict:
    """Time and weigh every available backend; returns ``{backend: {expert: median ms}}`` and prints the table."""
    backends = (*backends, INT8) if int8 else backends
    skipped = {b: why for b in backends if (why := available(b, weights_dir))}
    for b, why in skipped.items():
        log.warning("%s: not measured: %s", b, why)
    run = [b for b in backends if b not in skipped]
    if "torch" not in run:
        raise SystemExit(f"bench.detector: torch cannot be measured ({skipped['torch']}): it is the baseline")
    images = synthetic_frames(16)
    ms: dict[str, dict[str, float]] = {b: {} for b in run}
    for name in EXPERTS:
        for b, v in time_turns({b: make_expert(name, b, weights_dir, device) for b in run}, images, frames).items():
            ms[b][name] = v
    rss = {(b, n): measure_rss(b, n, weights_dir, device) for b in run for n in EXPERTS}
    _print_table(ms, rss)
    best = best_backend(ms)
    print(f"best: {best} ({runtime_of(best)[0]} at {runtime_of(best)[1]})")
    print(summary_line(ms))
    return ms


def _print_table(ms, rss) -> None:
    print(f"{'expert':<6} {'backend':<16} {'1 thr ms':>8} {'vs torch':>8} {'budget':>7} {'RSS MB':>7}  torch loaded")
    for name in EXPERTS:
        for b in ms:
            mb, has_torch = rss[(b, name)]
            ok = "ok" if ms[b][name] <= BUDGET_MS[name] else "OVER"
            print(f"{name:<6} {b:<16} {ms[b][name]:>8.1f} {ms['torch'][name] / ms[b][name]:>7.2f}x "
                  f"{BUDGET_MS[name]:>4.0f}{ok:>3} {mb:>7.0f}  {'yes' if has_torch else 'no'}")
    best = best_backend(ms)
    speedups = [ms["torch"][n] / ms[best][n] for n in EXPERTS]
    worst_rss = max(rss[(best, n)][0] for n in EXPERTS)
    print(f"targets: best backend {best} >= {TARGET_SPEEDUP}x torch for both experts: "
          f"{'met' if min(speedups) >= TARGET_SPEEDUP else 'NOT met'} ({min(speedups):.2f}x at worst); "
          f"expert process <= {TARGET_RSS_MB:.0f} MB: {'met' if worst_rss <= TARGET_RSS_MB else 'NOT met'} "
          f"({worst_rss:.0f} MB at most)")


def backend_list(text: str) -> tuple[str, ...]:
    """``torch,onnxruntime`` -> a tuple of known backends (argparse type)."""
    names = tuple(b.strip() for b in text.split(",") if b.strip())
    bad = [b for b in names if b not in VARIANTS]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"--backends: {text!r}: expected a comma-separated list of "
                                         f"{', '.join(VARIANTS)}")
    return names


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m bench.detector", description=__doc__.split("\n\n")[0])
    p.add_argument("--weights-dir", default="weights",
                   help="folder holding near.pt, far.pt and their .onnx (default: weights)")
    p.add_argument("--frames", type=positive_int("--frames"), default=50,
                   help="timed frames per expert and backend (default: 50)")
    p.add_argument("--backends", type=backend_list, default=VARIANTS,
                   help=f"comma-separated, torch among them (default: {','.join(VARIANTS)}; {BF16}: openvino at "
                        "bf16, f32 on a CPU without bf16)")
    p.add_argument("--int8", action="store_true",
                   help="also time weights/<expert>.int8.onnx on ONNX Runtime (python -m experiments.export --int8); "
                        "never the summary's best: its boxes are not torch's")
    p.add_argument("--device", choices=DEVICES, default="cpu",
                   help="where the networks run: cpu, or cuda on a GPU machine (EXPERT_DEVICE; default: cpu)")
    a = p.parse_args(argv)
    if "torch" not in a.backends:
        p.error("--backends: torch must be among them (the baseline of the summary line)")
    if a.device != "cpu":
        from detector.expert import check_device  # torch: the baseline needs it anyway

        try:
            check_device(a.device)
        except ValueError as e:
            p.error(f"--device: {e}")
    return a


if __name__ == "__main__":
    args = parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    main(args.weights_dir, args.frames, args.backends, args.int8, args.device)
