"""Speed of the simulator's physics: JSBSim's F450 plus the Python autopilot, in sim seconds per wall second.

    python -m bench.physics [--seconds S] [--repeats R]

One ``FGFDMExec.run()`` of the F450 costs about 6 us, the Python rate loop
and mixer about 3 us, the outer loops (every third step) about 5 us: a
real-time factor of about 340x at 300 Hz on one core. ``python -m bench.sim``
reports it next to the renderer's frames/s. The last line is ``sim_rtf=<n>``.
"""
from __future__ import annotations

import argparse
import logging
import statistics
import time

from common.argtypes import positive_float, positive_int
from services.sim.dynamics import Dynamics

log = logging.getLogger("bench.physics")


def bench_physics(seconds: float = 60.0, repeats: int = 3) -> float:
    """Median real-time factor (sim s per wall s) of physics + autopilot.

    Each repeat flies ``seconds`` of sim time in 0.1 s steps from 100 m: the
    first half hovering, the second half descending at 1 m/s with a slow yaw.
    """
    dyn = Dynamics()
    factors = []
    for _ in range(repeats):
        dyn.reset(0.0, 0.0, 100.0, 0.0, ground_height_fn=lambda x, y: 0.0)
        frames = int(round(seconds / 0.1))
        start = time.perf_counter()
        for i in range(frames):
            if i < frames // 2:
                dyn.step(0.0, 0.0, 0.0, 0.0, 0.1)
            else:
                dyn.step(0.5, 0.0, -1.0, 0.1, 0.1)
        factors.append(seconds / (time.perf_counter() - start))
    rtf = statistics.median(factors)
    log.info("physics %.0f Hz: real-time factor %.0fx (median of %d)",
             dyn.cfg.physics_hz, rtf, repeats)
    return rtf


def main(argv=None) -> float:
    """The command line: run the benchmark, print ``sim_rtf=<n>`` and return the factor."""
    p = argparse.ArgumentParser(prog="python -m bench.physics", description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=positive_float("--seconds"), default=60.0,
                   help="sim seconds per run (default %(default)s)")
    p.add_argument("--repeats", type=positive_int("--repeats"), default=3,
                   help="runs; the median counts (default %(default)s)")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    rtf = bench_physics(a.seconds, a.repeats)
    print(f"sim_rtf={rtf:.0f}")
    return rtf


if __name__ == "__main__":
    main()
