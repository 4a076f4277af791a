"""The controller and the vehicle alone: perfect boxes, JSBSim in wind, no camera and no experts.

    python -m experiments.control [--trials N] [--seed S] [--winds 0,4,8,12] [--gust-ratio 0.25]
                                  [--set FIELD=VALUE ...] [--against FIELD=VALUE ...] [--out FILE]

Each trial flies the sim's dynamics (services.sim.core, its JSBSim F450 and
autopilot) from a start drawn as ``experiments.trials`` draws them (x0, y0
within 15 m of the pad, z0 70/80/90/110 m, any heading, a city of 0..9999 and
a random wind direction), and feeds the controller's core the pad's true box in
the frame (world.camera.pad_box: what the camera would see, clipped to the
frame), averaged over the last 5 frames as fusion's ma5 does. What is left is
the controller, the autopilot and the wind: a touchdown error here is the
control loop's share of the benchmark's error.

Two controller configurations fly the same trials: ``--set`` (default: the
code's defaults) and ``--against`` (a baseline; default ``final_hold_gain_per_s=0``,
the controller before the pad fix). Ends with the line
``winds=<list> mean_m=<per wind> against_mean_m=<per wind>``.
"""
from __future__ import annotations

import argparse
import collections
import json
import logging
import math
from pathlib import Path

import numpy as np
from tqdm import tqdm

from common import params
from common.argtypes import non_negative, non_negative_int, positive_int
from common.messages import ResetRequest, Target
from services.controller.core import Controller, ControllerConfig
from services.sim.core import SimConfig, SimCore
from world.camera import pad_box

log = logging.getLogger("control")

PAD_XY = (-80.0, 75.0)        # the trials' default pad, m
START_BOX_M = 15.0            # starts within this of the pad on each axis, m (experiments.trials' default box)
ALTITUDES_M = (70.0, 80.0, 90.0, 110.0)
TIME_LIMIT_S = 150.0          # sim s, as the benchmark's
WINDOW = 5                    # fusion's moving average, frames


def start(seed: int, trial: int, wind: float, gust: float) -> ResetRequest:
    """Trial ``trial`` of ``seed``: the same start, city and wind direction whatever the configuration."""
    rng = np.random.default_rng([seed, trial])
    return ResetRequest(trial=f"c{trial:03d}", x=PAD_XY[0] + rng.uniform(-START_BOX_M, START_BOX_M),
                        y=PAD_XY[1] + rng.uniform(-START_BOX_M, START_BOX_M), z=float(rng.choice(ALTITUDES_M)),
                        yaw=float(rng.uniform(-math.pi, math.pi)), scene_seed=int(rng.integers(0, 10000)),
                        helipad_x=PAD_XY[0], helipad_y=PAD_XY[1], wind_mps=wind,
                        wind_dir_deg=float(rng.uniform(0.0, 360.0)), gust_mps=gust, time_limit_s=TIME_LIMIT_S)


def fly(core: SimCore, req: ResetRequest, cfg: ControllerConfig) -> dict:
    """One landing with perfect boxes: {outcome, error_m, sim_time_s}."""
    core.reset(req)
    controller, window, cam = Controller(cfg), collections.deque(maxlen=WINDOW), core.cam
    while True:
        st = core.state()
        box = pad_box(core.renderer.scene.pad, (st.x, st.y, st.z, st.roll, st.pitch, st.yaw), cam)
        target = Target(seq=core.seq, t=core.t, trial=req.trial, width=cam.width, height=cam.height,
                        fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy)
        if box is None:
            window.clear()
        else:
            window.append(box)
            target.expert, target.valid, target.conf = "near", True, 1.0
            target.raw_box, target.box = [float(v) for v in box], np.mean(window, axis=0).tolist()
        cmd, _ = controller.update(target, st, core.t)
        events = core.advance(cmd)
        if events:
            return {"outcome": events[0].kind, "error_m": round(events[0].error_m, 4), "sim_time_s": core.t}


def _assignment(text: str) -> tuple[str, object]:
    """``FIELD=VALUE`` as (field, value), VALUE converted and range-checked as the controller's own option."""
    field, sep, raw = text.partition("=")
    declared = {o.dest: o for o in params.options(ControllerConfig, "CONTROLLER")}
    if not sep or field not in declared:
        raise argparse.ArgumentTypeError(f"{text!r}: expected FIELD=VALUE with FIELD a ControllerConfig field")
    try:
        return field, params.convert(declared[field], raw)
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"{text!r}: {e}") from None


def config(assignments: list[tuple[str, object]], option: str) -> ControllerConfig:
    """The controller's configuration with ``assignments``; one that its checks refuse exits naming ``option``."""
    try:
        return ControllerConfig(**dict(assignments))
    except ValueError as e:
        raise SystemExit(f"{option}: {e}") from None


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m experiments.control", description=__doc__.splitlines()[0])
    p.add_argument("--trials", type=positive_int("--trials"), default=10, help="trials per wind (default 10)")
    p.add_argument("--seed", type=non_negative_int("--seed"), default=0, help="draws the starts (default 0)")
    p.add_argument("--winds", default="0,4,8,12", help="steady winds, m/s, comma-separated (default 0,4,8,12)")
    p.add_argument("--gust-ratio", type=non_negative("--gust-ratio"), default=0.25,
                   help="turbulence intensity per m/s of wind (default 0.25: the benchmark's wind4/8/12)")
    p.add_argument("--set", type=_assignment, action="append", default=[], metavar="FIELD=VALUE",
                   help="the configuration measured (default: the code's defaults); repeatable")
    p.add_argument("--against", type=_assignment, action="append", default=None, metavar="FIELD=VALUE",
                   help="the baseline flown on the same trials (default final_hold_gain_per_s=0); repeatable")
    p.add_argument("--out", type=Path, default=None, help="write every trial and the summary here (JSON)")
    a = p.parse_args(argv)
    try:
        a.winds = [float(w) for w in a.winds.split(",")]
    except ValueError:
        p.error(f"--winds: {a.winds!r}: expected comma-separated numbers")
    if any(not (0.0 <= w <= 30.0) for w in a.winds):
        p.error(f"--winds: {a.winds}: each within 0..30 m/s")
    a.against = a.against if a.against is not None else [("final_hold_gain_per_s", 0.0)]
    return a


def main(a: argparse.Namespace) -> dict:
    cfgs = {"set": config(a.set, "--set"), "against": config(a.against, "--against")}
    core, rows = SimCore(SimConfig()), []
    with tqdm(total=len(a.winds) * a.trials * 2, desc="landings", unit="landing", disable=None) as bar:
        for wind in a.winds:
            for i in range(a.trials):
                req = start(a.seed, i, wind, a.gust_ratio * wind)
                for name, cfg in cfgs.items():
                    rows.append({"wind_mps": wind, "trial": req.trial, "config": name, **fly(core, req, cfg)})
                    bar.update()
    summary = {name: {str(w): _numbers([r for r in rows if r["config"] == name and r["wind_mps"] == w])
                      for w in a.winds} for name in cfgs}
    for w in a.winds:
        s, b = summary["set"][str(w)], summary["against"][str(w)]
        log.info("wind %4.1f m/s: mean %.2f m (median %.2f, max %.2f, %d/%d touchdowns) against %.2f m (median "
                 "%.2f, max %.2f)", w, s["mean_m"], s["median_m"], s["max_m"], s["touchdowns"], a.trials,
                 b["mean_m"], b["median_m"], b["max_m"])
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps({"set": a.set, "against": a.against, "seed": a.seed, "trials": a.trials,
                                     "gust_ratio": a.gust_ratio, "summary": summary, "rows": rows}, indent=1) + "\n")
    fmt = lambda name: ",".join(f"{summary[name][str(w)]['mean_m']:.2f}" for w in a.winds)  # noqa: E731
    print(f"winds={','.join(f'{w:g}' for w in a.winds)} mean_m={fmt('set')} against_mean_m={fmt('against')}")
    return summary


def _numbers(rows: list[dict]) -> dict:
    e = np.array([r["error_m"] for r in rows])
    return {"mean_m": float(e.mean()), "median_m": float(np.median(e)), "max_m": float(e.max()),
            "touchdowns": sum(r["outcome"] == "touchdown" for r in rows)}


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    for noisy in ("controller", "sim"):  # a line per state change and per trial: hundreds of landings
        logging.getLogger(noisy).setLevel(logging.WARNING)
    main(parse_args())
