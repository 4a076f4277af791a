"""Speed of the simulator: camera frames per second and the physics real-time factor.

Renders 448x448 frames on one core (``cv2.setNumThreads(1)``, one BLAS
thread) along a realistic descent: from 120 m down to 1 m above the pad,
spiralling in from 18 m off the pad with a small wobbling tilt (up to 3 deg)
and a slow yaw, in the trial's weather (camera noise included). Reports the
median frames/s over ``--repeats`` runs, a table of render time per altitude
band, and the physics + autopilot real-time factor
(:func:`bench.physics.bench_physics`).

Both are measured by the wall clock and by this process's CPU time. On an
idle core they agree; on a shared machine the wall clock counts the time
other processes hold the core, and the CPU-time figure is the cost of the
work itself. ``--clock`` picks the one the last line reports:

    renderer_fps=<n> sim_rtf=<n>

Targets: renderer >= 300 frames/s, physics >= 100x real time.

    python -m bench.sim [--frames N] [--repeats R] [--seed S] [--weather W] [--clock wall|cpu]
"""
from __future__ import annotations

import os

# One core: the few BLAS calls of a frame must not spread over threads
# (set before numpy is imported, here or by the sim modules).
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import logging  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from common.messages import WEATHERS  # noqa: E402
from common.argtypes import non_negative_int, positive_float, positive_int  # noqa: E402
from bench.physics import bench_physics  # noqa: E402
from world.camera import WEATHER_PRESETS, CameraModel, Renderer  # noqa: E402
from world.scene import make_scene  # noqa: E402

log = logging.getLogger("bench.sim")

TARGET_FPS = 300.0  # renderer frames/s on one core (issue 14)
TARGET_RTF = 100.0  # physics + autopilot sim seconds per wall second
TOP_M, BOTTOM_M = 120.0, 1.0  # descent heights above the pad, m
START_OFFSET_M = 18.0  # horizontal distance from the pad at the top, m
TILT_DEG = 3.0  # amplitude of the roll/pitch wobble, deg
WARMUP_FRAMES = 10
CLOCKS = ("wall", "cpu")
BANDS_M = (120.0, 80.0, 40.0, 15.0, 5.0, 1.0)  # altitude bands of the table, m above the pad


def descent_poses(pad, n: int) -> np.ndarray:
    """``n`` poses (x, y, z, roll, pitch, yaw) from TOP_M to BOTTOM_M above ``pad``.

    Heights fall linearly (a constant descent rate); the horizontal offset
    shrinks with height while turning about the pad; roll and pitch wobble.
    """
    s = np.linspace(0.0, 1.0, n)
    h = TOP_M + (BOTTOM_M - TOP_M) * s
    r = START_OFFSET_M * (h - BOTTOM_M) / (TOP_M - BOTTOM_M)
    a = 0.6 + 2.5 * s
    tilt = np.radians(TILT_DEG)
    return np.stack([pad.x + r * np.cos(a), pad.y + r * np.sin(a), pad.z + h,
                     tilt * np.sin(17.0 * s), tilt * np.cos(11.0 * s), 0.3 + 1.2 * s], 1)


def time_renders(renderer: Renderer, poses: np.ndarray, weather_name: str, seed: int) -> dict[str, np.ndarray]:
    """Wall and CPU time (s) of each render along ``poses``: ``{"wall": ..., "cpu": ...}``."""
    weather = WEATHER_PRESETS[weather_name]
    rng = np.random.default_rng(seed)
    wall, cpu = np.empty(len(poses)), np.empty(len(poses))
    for i, pose in enumerate(poses):
        t0, c0 = time.perf_counter(), time.thread_time()
        renderer.render(pose, weather, rng)
        wall[i], cpu[i] = time.perf_counter() - t0, time.thread_time() - c0
    return {"wall": wall, "cpu": cpu}


def band_table(heights: np.ndarray, times: np.ndarray) -> list[tuple[str, int, float, float]]:
    """(band, frames, median ms, 95th percentile ms) per altitude band."""
    rows = []
    for hi, lo in zip(BANDS_M, BANDS_M[1:]):
        sel = (heights <= hi) & (heights >= lo)
        if sel.any():
            ms = times[sel] * 1e3
            rows.append((f"{lo:>4.0f}-{hi:<4.0f}", int(sel.sum()), float(np.median(ms)), float(np.percentile(ms, 95))))
    return rows


def main(frames: int = 300, repeats: int = 5, seed: int = 0, weather: str = "clear",
         physics_s: float = 60.0, physics_repeats: int = 3, clock: str = "wall") -> tuple[float, float]:
    """Run both benchmarks, print the report; returns (renderer_fps, sim_rtf) by ``clock``."""
    cv2.setNumThreads(1)
    scene = make_scene(seed)
    renderer = Renderer(scene, CameraModel(448, 448, 90.0), noise_seed=seed)
    poses = descent_poses(scene.pad, frames)
    time_renders(renderer, poses[:: max(1, frames // WARMUP_FRAMES)], weather, seed)  # warm-up
    runs = [time_renders(renderer, poses, weather, seed + k) for k in range(repeats)]
    fps = {c: [frames / r[c].sum() for r in runs] for c in CLOCKS}
    # Each pose's median over the runs, by the chosen clock.
    per_frame = np.median(np.stack([r[clock] for r in runs]), axis=0)

    print(f"renderer: scene {seed} ({len(scene.polys)} polygons, pad {scene.pad.style}), 448x448, "
          f"weather {weather}, cv2 threads {cv2.getNumThreads()}")
    print(f"  descent {TOP_M:.0f} -> {BOTTOM_M:.0f} m above the pad, {frames} frames x {repeats} runs")
    for c in CLOCKS:
        print(f"  {c:>4} clock: " + ", ".join(f"{f:.0f}" for f in fps[c])
              + f" frames/s; median {statistics.median(fps[c]):.0f}")
    print(f"  {'height m':<9} {'frames':>6} {'median ms':>9} {'p95 ms':>7}   ({clock} clock)")
    for band, n, med, p95 in band_table(poses[:, 2] - scene.pad.z, per_frame):
        print(f"  {band:<9} {n:>6} {med:>9.2f} {p95:>7.2f}")

    c0 = time.process_time()
    rtf = {"wall": bench_physics(seconds=physics_s, repeats=physics_repeats)}
    rtf["cpu"] = physics_s * physics_repeats / (time.process_time() - c0)  # includes loading JSBSim: a bound
    print(f"physics: JSBSim F450 + autopilot, {physics_s:.0f} s x {physics_repeats} runs: real-time factor "
          f"{rtf['wall']:.0f}x (wall clock, median), {rtf['cpu']:.0f}x (CPU time, all runs)")
    result = statistics.median(fps[clock]), rtf[clock]
    for name, value, target, unit in (("renderer", result[0], TARGET_FPS, " frames/s"),
                                      ("physics", result[1], TARGET_RTF, "x")):
        print(f"  {name} ({clock} clock): {value:.0f}{unit}, target >= {target:.0f}{unit}: "
              f"{'ok' if value >= target else 'BELOW'}")
    if statistics.median(fps["wall"]) < 0.8 * statistics.median(fps["cpu"]):
        print("  note: the wall clock is much slower than the CPU time: other processes share this core")
    print(f"renderer_fps={result[0]:.0f} sim_rtf={result[1]:.0f}")
    return result


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m bench.sim", description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=positive_int("--frames"), default=300, help="frames per descent run (default %(default)s)")
    p.add_argument("--repeats", type=positive_int("--repeats"), default=5, help="descent runs; the median counts (default %(default)s)")
    p.add_argument("--seed", type=non_negative_int("--seed"), default=0, help="scene seed (default %(default)s)")
    p.add_argument("--weather", choices=WEATHERS, default="clear", help="weather preset (default %(default)s)")
    p.add_argument("--physics-s", type=positive_float("--physics-s"), default=60.0,
                   help="sim seconds per physics run (default %(default)s)")
    p.add_argument("--physics-repeats", type=positive_int("--physics-repeats"), default=3, help="physics runs (default %(default)s)")
    p.add_argument("--clock", choices=CLOCKS, default="wall",
                   help="clock of the last line: wall (an idle core) or cpu (a shared machine) (default %(default)s)")
    return p.parse_args(argv)


if __name__ == "__main__":
    a = parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    main(a.frames, a.repeats, a.seed, a.weather, a.physics_s, a.physics_repeats, a.clock)
