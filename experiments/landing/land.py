"""One landing, end to end, through the launcher (lock-step).

    python -m experiments.land --model dual|near|far --start X,Y,Z [--helipad X,Y] [--scene-seed S] [--wind MPS]
                               [--record FILE.mcap] [--mavlink ENDPOINT [--mavlink-autopilot px4|ardupilot]]

Starts the router and the model's services from compose.yaml, flies one
trial, prints the touchdown error and the controller's state timeline, and
ends with ``touchdown_error_m=<number>`` or ``failed=<reason>``; the exit
status is non-zero on failure. With ``--mavlink`` the MAVLink bridge of
compose.vehicle.yaml runs beside the stack and sends every fused target as a
LANDING_TARGET (sim time stamps) to ENDPOINT, where any MAVLink listener can
watch the whole path (docs/vehicle.md).
"""
from __future__ import annotations

import argparse
import contextlib
import logging
import math
import sys
import time
from pathlib import Path

from common.health import token_alive
from common.launch import Stack
from common.messages import WEATHERS, ResetRequest
from common.argtypes import check_start, finite, floats, join_negative_values, non_negative, positive_float
from experiments.landing.runner import MODELS, LandingRunner, ModelConfig
from services.mavlink_bridge.__main__ import endpoint as mavlink_endpoint
from services.mavlink_bridge.core import AUTOPILOTS
from services.fusion.core import SMOOTHINGS
from services.fusion.gates import GATES

log = logging.getLogger("land")

VEHICLE_COMPOSE = Path(__file__).resolve().parents[2] / "compose.vehicle.yaml"
BRIDGE_READY_S = 30.0  # the bridge's start-up: Python, pymavlink and a Zenoh session, s


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m experiments.land", description=__doc__.splitlines()[0])
    p.add_argument("--model", choices=MODELS, default="dual", help="fusion mode (default dual)")
    p.add_argument("--start", type=floats(3, "--start"), required=True, help="start X,Y,Z in the world frame, m")
    p.add_argument("--yaw-deg", type=finite("--yaw-deg"), default=0.0, help="start heading, deg from +x (east), CCW")
    p.add_argument("--helipad", type=floats(2, "--helipad"), default=[-80.0, 75.0], help="pad centre X,Y, m")
    p.add_argument("--scene-seed", type=int, default=0, help="city seed (default 0; 0..9999 are never used for training)")
    p.add_argument("--wind", type=non_negative("--wind"), default=0.0, help="steady wind, m/s")
    p.add_argument("--gust", type=non_negative("--gust"), default=0.0, help="turbulence intensity, m/s")
    p.add_argument("--weather", choices=WEATHERS, default="clear")
    p.add_argument("--gate", choices=GATES, default="paper")
    p.add_argument("--smoothing", choices=SMOOTHINGS, default="ma5")
    p.add_argument("--time-limit-s", type=positive_float("--time-limit-s"), default=300.0)
    p.add_argument("--record", type=Path, default=None, metavar="FILE",
                   help="record the landing with services.recorder into this MCAP file (opens in Foxglove)")
    p.add_argument("--log", type=Path, default=Path("runs/land.log"), help="service logs go here")
    p.add_argument("--mavlink", type=mavlink_endpoint, default=None,
                   help="also run the MAVLink bridge, sending LANDING_TARGET to this endpoint, e.g. udpout:127.0.0.1:14550")
    p.add_argument("--mavlink-autopilot", choices=AUTOPILOTS, default="px4",
                   help="whose LANDING_TARGET convention the bridge speaks (default px4)")
    a = p.parse_args(join_negative_values(sys.argv[1:] if argv is None else list(argv)))
    check_start(p, a)
    if a.record is not None and a.record.is_dir():
        p.error(f"--record: {str(a.record)!r} is a directory; give the MCAP file to write")
    return a


@contextlib.contextmanager
def _bridge(runner: LandingRunner, a: argparse.Namespace):
    """compose.vehicle.yaml's MAVLink bridge on the runner's router and namespace (nothing without --mavlink)."""
    if a.mavlink is None:
        yield None
        return
    env = {"MAVLINK_ENDPOINT": a.mavlink, "MAVLINK_AUTOPILOT": a.mavlink_autopilot, "MAVLINK_OFFBOARD": ""}
    with Stack(VEHICLE_COMPOSE, port=runner.stack.port, router=False, only=["mavlink_bridge"],
               namespace=runner.namespace, service_env={"mavlink_bridge": env}, log_sink=a.log) as stack:
        deadline = time.monotonic() + BRIDGE_READY_S
        while not token_alive(runner.session, runner.keys.alive("mavlink_bridge"), 1.0):
            if time.monotonic() > deadline:
                    raise SystemExit(f"land: the MAVLink bridge did not come up within {BRIDGE_READY_S:.0f} s (see {a.log})")
            time.sleep(0.2)
        log.info("MAVLink bridge up: LANDING_TARGET -> %s (%s)", a.mavlink, a.mavlink_autopilot)
        yield stack


def main(a: argparse.Namespace) -> int:
    a.log.parent.mkdir(parents=True, exist_ok=True)
    model = ModelConfig(a.model, a.model, a.gate, a.smoothing)
    req = ResetRequest(trial=f"land-{a.model}", x=a.start[0], y=a.start[1], z=a.start[2], yaw=math.radians(a.yaw_deg),
                       scene_seed=a.scene_seed, helipad_x=a.helipad[0], helipad_y=a.helipad[1], wind_mps=a.wind,
                       gust_mps=a.gust, weather=a.weather, time_limit_s=a.time_limit_s)
    with LandingRunner(model, log_path=a.log) as runner, _bridge(runner, a):
        r = runner.fly(req, record_mcap=a.record)
    for t, phase in r.phases:
        print(f"  t={t:7.2f} s  {phase}")
    print(f"{r.outcome}: {r.reason}; ended at {r.touchdown} after {r.sim_time_s} s sim, {r.wall_time_s} s wall, "
          f"{r.frames} frames; experts chosen {r.selections}")
    if r.success:
        print(f"touchdown_error_m={r.error_m:.3f}")
        return 0
    print(f"failed={r.outcome}")
    return 1


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    sys.exit(main(parse_args()))
