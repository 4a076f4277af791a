"""A simulated landing watched over MAVLink: ``experiments.land --mavlink udpout:...`` runs the bridge of
compose.vehicle.yaml beside the lock-step stack; a pymavlink listener in the test receives a LANDING_TARGET
per fused target, stamped with sim time."""
from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink loads: the bridge speaks MAVLink 2

import subprocess  # noqa: E402
import sys  # noqa: E402
import threading  # noqa: E402

from pymavlink import mavutil  # noqa: E402

from common.launch import free_port  # noqa: E402
from world.scene import make_scene  # noqa: E402
from tests.conftest import ROOT  # noqa: E402

LAND_S = 400.0  # start-up of five services and a short lock-step landing on two busy cores, s
SCENE_SEED = 10  # pad on a 10.7 m roof: 12 m above it is a short descent (as tests/live/test_access.py)


def test_land_with_mavlink_sends_landing_targets_in_sim_time(tmp_path):
    port = free_port()
    listener = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1, source_component=1,
                                          dialect="common")
    got, stop = [], threading.Event()

    def receive():
        while not stop.is_set():
            m = listener.recv_match(type="LANDING_TARGET", blocking=True, timeout=0.2)
            if m is not None:
                got.append(m)

    rx = threading.Thread(target=receive, daemon=True)
    rx.start()
    pad = make_scene(SCENE_SEED).pad
    start = f"{pad.x + 2.0},{pad.y - 2.0},{pad.z + 12.0}"
    try:
        r = subprocess.run([sys.executable, "-m", "experiments.land", "--model", "dual", "--start", start,
                            "--scene-seed", str(SCENE_SEED), "--time-limit-s", "60", "--log", str(tmp_path / "land.log"),
                            "--mavlink", f"udpout:127.0.0.1:{port}"], cwd=ROOT, capture_output=True, text=True,
                           timeout=LAND_S)
    finally:
        stop.set()
        rx.join(2)
        listener.close()
    assert r.returncode == 0 and "touchdown_error_m=" in r.stdout, r.stdout[-2000:] + r.stderr[-2000:]
    assert len(got) > 20, f"{len(got)} LANDING_TARGET messages"
    stamps = [m.time_usec for m in got]
    assert stamps == sorted(stamps) and all(s % 100_000 == 0 for s in stamps)  # 10 Hz frames, sim time
    assert stamps[-1] <= 60_000_000
    last = got[-1]
    assert abs(last.angle_x) < 0.3 and abs(last.angle_y) < 0.3 and last.distance > 0  # the pad below, near the end
