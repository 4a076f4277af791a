"""Four vehicles on one router, in lock-step, fly exactly as each would alone.

One router (compose's, run by :class:`common.launch.Stack` with no services)
carries five stacks of real service processes: first one vehicle flies four
short trials one after another ("alone"), then four vehicles, each its own
namespace ``mv/v<i>`` with its own sim, experts, fusion and controller, fly
the same four trials at once. Lock-step makes a trial a function of its
request, so every number of each trial must be equal, not merely close.

A spy on ``mv/**`` checks that no message crosses namespaces: everything
published under ``mv/v<i>/`` belongs to vehicle i's trial.
"""
from __future__ import annotations

import threading
from collections import Counter
from concurrent.futures import ThreadPoolExecutor

import msgpack

from common.launch import Stack, free_port
from common.messages import ResetRequest
from common.session import harness_login, make_config, open_session
from experiments.landing.runner import LandingRunner, ModelConfig
from world.scene import make_scene
from tests.conftest import ROOT

COMPOSE = ROOT / "compose.yaml"
PAD = (-80.0, 75.0)
SCENE = 5
# x, y (m), height above the pad's roof (m), yaw (rad): low starts near the pad, so each landing is short
STARTS = [(-78.0, 73.0, 8.0, 0.3), (-82.0, 77.0, 9.0, -1.0), (-82.5, 72.5, 8.5, 2.0), (-77.5, 76.5, 9.5, -2.5)]
COMPARED = ("outcome", "success", "touchdown", "error_m", "touchdown_vz", "sim_time_s", "frames", "selections",
            "phases")


def request(i: int) -> ResetRequest:
    x, y, h, yaw = STARTS[i]
    roof = make_scene(SCENE, PAD).surface_height(*PAD)
    return ResetRequest(trial=f"mv-t{i}", x=x, y=y, z=roof + h, yaw=yaw, scene_seed=SCENE, helipad_x=PAD[0], helipad_y=PAD[1],
                        time_limit_s=60.0)


class Spy:
    """Counts every message under ``mv/**`` by (namespace, trial it names)."""

    def __init__(self, session):
        self.seen: Counter[tuple[str, str]] = Counter()
        self.lock = threading.Lock()
        self.sub = session.declare_subscriber("mv/**", self._on)

    def _on(self, sample) -> None:
        key = str(sample.key_expr)
        ns = "/".join(key.split("/")[:2])
        try:
            trial = msgpack.unpackb(sample.payload.to_bytes(), raw=False).get("trial", "?")
        except Exception:  # noqa: BLE001 - whatever it is, it is counted as foreign
            trial = "<undecodable>"
        with self.lock:
            self.seen[(ns, trial)] += 1


def fly_together(router_port: int, tmp_path) -> list:
    def make(i):
        return LandingRunner(ModelConfig("dual"), namespace=f"mv/v{i}", router_port=router_port,
                             log_path=tmp_path / "services.log")

    with ThreadPoolExecutor(4) as pool:
        runners = list(pool.map(make, range(4)))
    try:
        with ThreadPoolExecutor(4) as pool:
            return list(pool.map(lambda i: runners[i].fly(request(i), wall_timeout_s=600), range(4)))
    finally:
        for r in runners:
            r.close()


def test_four_vehicles_on_one_router_land_as_each_alone(tmp_path):
    with Stack(COMPOSE, port=free_port(), only=[], log_sink=tmp_path / "router.log") as router:
        with LandingRunner(ModelConfig("dual"), namespace="mv/alone", router_port=router.port,
                           log_path=tmp_path / "services.log") as runner:
            alone = [runner.fly(request(i), wall_timeout_s=600) for i in range(4)]
        spy_session = open_session(make_config("client", [router.endpoint], **harness_login()), max_wait_s=10)
        try:
            spy = Spy(spy_session)
            together = fly_together(router.port, tmp_path)
            spy.sub.undeclare()
        finally:
            spy_session.close()

    for i, (a, b) in enumerate(zip(alone, together)):
        print(f"\n  mv-t{i}: alone {a.outcome} {a.error_m:.3f} m in {a.wall_time_s:.0f} s wall; "
              f"together {b.outcome} {b.error_m:.3f} m in {b.wall_time_s:.0f} s wall")
        assert a.outcome == "touchdown", f"mv-t{i} alone did not land: {a.outcome} ({a.reason})"
        for field in COMPARED:
            assert getattr(a, field) == getattr(b, field), f"mv-t{i}: {field} differs with four vehicles at once"
        # t, x, y, z, agl of every state (the phase/expert labels are joined by arrival order, not compared)
        assert [row[:5] for row in a.track] == [row[:5] for row in b.track], f"mv-t{i}: the flight path differs"

    mine = {(f"mv/v{i}", f"mv-t{i}") for i in range(4)}
    crossed = {k: n for k, n in spy.seen.items() if k not in mine and k[0] != "mv/alone"}
    assert not crossed, f"messages outside their vehicle's namespace: {crossed}"
    for k in mine:
        assert spy.seen[k] > 4 * together[0].frames // 2, f"{k}: the spy saw too little ({spy.seen[k]})"
