"""Per-frame latency of the near (512 px) and far (832 px) helipad experts on CPU.

Times ``Expert.detect`` on 448x448 synthetic camera frames: cv2 resize to the
network input, forward pass, decoding and NMS. Reports the median over
``--frames`` frames after a warm-up, with 1 and 2 torch threads, and ends with
the line ``near_ms=<n> far_ms=<n>`` (one-thread medians, ms).

Budget (one thread): near <= 30 ms, far <= 80 ms.

    python -m bench.detector [--weights-dir weights] [--frames N]
"""
from __future__ import annotations

import argparse
import logging
import os
import time

import cv2
import numpy as np
import torch

from detector.expert import EXPERT_INPUT_SIZE, FRAME_SIZE, Expert, default_config
from detector.model import count_parameters
from common.argtypes import positive_int

log = logging.getLogger("bench.detector")

WARMUP_FRAMES = 5
THREADS = (1, 2)
BUDGET_MS = {"near": 30.0, "far": 80.0}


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


def make_expert(name: str, weights_dir: str) -> tuple[Expert, str]:
    """The expert from ``<weights_dir>/<name>.pt``, or a random one of the default config; and its source."""
    path = os.path.join(weights_dir, f"{name}.pt")
    size = EXPERT_INPUT_SIZE[name]
    if os.path.isfile(path):
        return Expert(path, input_size=size, threads=None), path
    log.info("%s: %s not found, timing a randomly initialised default config", name, path)
    return Expert(input_size=size, cfg=default_config(name), threads=None), "random init"


def median_detect_ms(expert: Expert, frames: list[np.ndarray], n: int) -> float:
    """Median wall time of ``expert.detect`` in ms over ``n`` frames after a warm-up."""
    for i in range(WARMUP_FRAMES):
        expert.detect(frames[i % len(frames)])
    times = []
    for i in range(n):
        t0 = time.perf_counter()
        expert.detect(frames[i % len(frames)])
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def main(weights_dir: str = "weights", frames: int = 50) -> dict[str, dict[int, float]]:
    """Time both experts; returns ``{expert: {threads: median ms}}`` and prints the table."""
    images = synthetic_frames(16)
    results: dict[str, dict[int, float]] = {}
    rows = []
    for name in ("near", "far"):
        expert, source = make_expert(name, weights_dir)
        results[name] = {}
        for threads in THREADS:
            torch.set_num_threads(threads)
            results[name][threads] = median_detect_ms(expert, images, frames)
        params = count_parameters(expert.model)
        rows.append((name, expert.input_size, params, source, results[name]))
    torch.set_num_threads(1)
    _print_table(rows)
    print(f"near_ms={results['near'][1]:.1f} far_ms={results['far'][1]:.1f}")
    return results


def _print_table(rows) -> None:
    header = f"{'expert':<6} {'input':>5} {'params':>9} " + " ".join(f"{f'{t} thr ms':>9}" for t in THREADS)
    print(header + f" {'budget':>7}  weights")
    for name, size, params, source, ms in rows:
        cells = " ".join(f"{ms[t]:>9.1f}" for t in THREADS)
        ok = "ok" if ms[1] <= BUDGET_MS[name] else "OVER"
        print(f"{name:<6} {size:>5} {params:>9,} {cells} {BUDGET_MS[name]:>5.0f}{ok:>3}  {source}")


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m bench.detector", description=__doc__.split("\n\n")[0])
    p.add_argument("--weights-dir", default="weights", help="folder holding near.pt and far.pt (default: weights)")
    p.add_argument("--frames", type=positive_int("--frames"), default=50,
                   help="timed frames per expert and thread count (default: 50)")
    return p.parse_args(argv)


if __name__ == "__main__":
    args = parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    main(args.weights_dir, args.frames)
