"""Faults survived, on real stacks (router and services as separate processes).

Each test flies one landing through :class:`experiments.landing.runner.LandingRunner`
and, when the vehicle reaches a chosen height, SIGKILLs a process of the
stack with :meth:`common.launch.Stack.kill` (a crash); compose's restart
policy (``unless-stopped``) then brings it back, after ``hold_s`` where a
test wants a longer outage. The faults:

- the far expert, low (the near expert carries the landing) and high, above
  the near expert's range (in real time: the vehicle holds and reacquires
  once the far expert is back); the near expert, low (the far expert carries on where
  it sees the pad, else the vehicle holds until the near expert is back);
- the controller and then fusion in lock-step (the sim reports
  ``cmd_timeout`` Events, hovers, and the landing resumes);
- the controller and then fusion in real time (the sim's autopilot holds a
  hover 0.5 s after the last command);
- the router (every service reconnects by itself, without a restart).

Two stacks serve the whole module (lock-step, and real time with the short
fusion deadline a 10 Hz loop needs); a killed process is back before the
next test starts.
"""
from __future__ import annotations

import math
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import pytest

from common.keys import SERVICES
from common.messages import Detections, ResetRequest, VehicleState
from common.supervisor import wait_for_tcp
from experiments.landing.runner import LandingRunner, ModelConfig
from world.scene import make_scene

PAD = (-80.0, 75.0)
SCENE = 0
ROOF = make_scene(SCENE, PAD).surface_height(*PAD)  # the pad's roof, m
FLY_WALL_S = 300.0  # a trial that has not ended by then is a hang
REJOIN_S = 2.0  # a restarted expert's first detections after its liveliness token, s
RECONNECT_S = 5.0  # every service back on a restarted router within this, s


def request(trial: str, height: float, dx: float = 2.0, dy: float = -2.0, **kw) -> ResetRequest:
    """A start ``height`` m above the pad's roof, offset (dx, dy) m from it."""
    kw.setdefault("time_limit_s", 150.0)
    return ResetRequest(trial=trial, x=PAD[0] + dx, y=PAD[1] + dy, z=ROOF + height, yaw=0.4, scene_seed=SCENE,
                        helipad_x=PAD[0], helipad_y=PAD[1], **kw)


class Watch:
    """What the test sees of a trial while it flies: states, and one expert's detections."""

    def __init__(self, runner: LandingRunner, expert: str = "far"):
        self.states: list[tuple[float, VehicleState]] = []
        self.detections: list[float] = []  # wall times of the expert's Detections
        self.lock = threading.Lock()
        self.subs = [runner.session.declare_subscriber(runner.keys.state, self._on_state),
                     runner.session.declare_subscriber(runner.keys.detections(expert), self._on_det)]

    def _on_state(self, sample) -> None:
        st = VehicleState.decode(sample.payload.to_bytes())
        with self.lock:
            self.states.append((time.monotonic(), st))

    def _on_det(self, sample) -> None:
        Detections.decode(sample.payload.to_bytes())
        with self.lock:
            self.detections.append(time.monotonic())

    def latest(self) -> VehicleState | None:
        with self.lock:
            return self.states[-1][1] if self.states else None

    def wait_agl_below(self, agl: float, timeout_s: float = FLY_WALL_S) -> VehicleState:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            st = self.latest()
            if st is not None and st.t > 0.5 and st.agl < agl:
                return st
            time.sleep(0.02)
        raise AssertionError(f"the vehicle never came below {agl} m AGL")

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


def alive(runner: LandingRunner, service: str) -> bool:
    return any(r.ok is not None for r in runner.session.liveliness().get(runner.keys.alive(service), timeout=1.0))


def wait_alive(runner: LandingRunner, services, timeout_s: float) -> float:
    """Seconds until every one of ``services`` holds its liveliness token."""
    t0 = time.monotonic()
    missing = set(services)
    while missing:
        missing = {s for s in missing if not alive(runner, s)}
        if missing and time.monotonic() - t0 > timeout_s:
            raise AssertionError(f"not back within {timeout_s} s: {sorted(missing)}")
        if missing:
            time.sleep(0.05)
    return time.monotonic() - t0


def kill_and_wait_back(runner: LandingRunner, name: str, timeout_s: float, hold_s: float = 0.0) -> float:
    """SIGKILL ``name`` and wait until its restarted process (a new pid) holds its token: seconds after the kill.
    Waiting for the token alone can return at once: on a busy host the dead process's token outlives it briefly."""
    old = runner.stack.pids()[name]
    t0 = time.monotonic()
    runner.stack.kill(name, hold_s=hold_s)
    while runner.stack.pids()[name] in (old, None) or not alive(runner, name):
        if time.monotonic() - t0 > timeout_s:
            raise AssertionError(f"{name} not back within {timeout_s} s of its kill")
        time.sleep(0.05)
    return time.monotonic() - t0


def fly_with(runner: LandingRunner, req: ResetRequest, fault) -> tuple:
    """Fly ``req``; ``fault(watch)`` runs beside the flight (it waits for its moment)."""
    watch = Watch(runner)
    try:
        with ThreadPoolExecutor(2) as pool:
            flight = pool.submit(runner.fly, req, FLY_WALL_S)
            info = pool.submit(fault, watch).result()
            result = flight.result()
        return result, info, watch
    finally:
        watch.close()


def assert_landed(r, bound_m: float) -> None:
    print(f"\n  {r.trial}: {r.outcome} {r.error_m:.2f} m ({r.reason}); {r.sim_time_s} s sim, {r.wall_time_s} s wall; "
          f"phases {[p for _, p in r.phases]}; chosen {r.selections}")
    assert r.outcome == "touchdown", f"{r.trial}: {r.outcome} ({r.reason}); events {r.events}"
    assert r.error_m < bound_m, f"{r.trial}: touched down {r.error_m:.2f} m from the pad"


@pytest.fixture(scope="module")
def lockstep(tmp_path_factory):
    log = tmp_path_factory.mktemp("faults") / "services.log"
    with LandingRunner(ModelConfig("dual"), namespace="faults/lockstep", log_path=log,
                       extra_env={"SIM_CMD_TIMEOUT_S": "3"}) as runner:
        yield runner


@pytest.fixture(scope="module")
def realtime(tmp_path_factory):
    log = tmp_path_factory.mktemp("faults-rt") / "services.log"
    with LandingRunner(ModelConfig("dual"), namespace="faults/realtime", log_path=log,
                       extra_env={"FUSION_DEADLINE_S": "0.08"}) as runner:
        yield runner


def test_far_expert_killed_low_near_expert_lands_and_far_rejoins(lockstep):
    def fault(watch):
        watch.wait_agl_below(18.0)
        t_kill = time.monotonic()
        back_s = kill_and_wait_back(lockstep, "far_expert", 120.0)  # its start-up: 10 s idle, far more on a busy host
        t_token = time.monotonic()
        while not [t for t in list(watch.detections) if t > t_token] and time.monotonic() - t_token < 10:
            time.sleep(0.02)
        first = min([t for t in watch.detections if t > t_token], default=math.inf)
        return back_s, first - t_token, t_kill

    r, (back_s, rejoin_s, _), _ = fly_with(lockstep, request("fault-far-low", 26.0), fault)
    print(f"\n  far expert: token back {back_s:.1f} s after the kill (restart backoff + torch start-up), "
          f"first detections {rejoin_s:.2f} s after its token")
    assert_landed(r, 1.0)
    assert rejoin_s < REJOIN_S, f"the restarted far expert answered {rejoin_s:.2f} s after its token"


def test_far_expert_killed_high_vehicle_holds_then_reacquires(realtime):
    """From the paper's 110 m start (out of the near expert's reach) the far
    expert dies at t = 1 s for 4 s of wall time plus its start-up: the vehicle
    must hold, then go on down once the far expert is back. Flown in real
    time, so that the outage lasts as long in flight as on the wall clock: in
    lock-step, without the far expert, the sim flies as fast as the near
    expert answers (8x real time on a fast host), and the controller's 20 s
    of LOST ran out before the far expert's restart had (a host-dependent
    test). The trial is cut at 30 s of flight: enough to see it descend again."""
    def fault(watch):
        while (st := watch.latest()) is None or st.t < 1.0:
            time.sleep(0.02)
        kill_and_wait_back(realtime, "far_expert", 120.0, hold_s=4.0)
        with watch.lock:
            t_back = watch.states[-1][1].t
        return st, t_back

    req = request("fault-far-high", 84.0, time_limit_s=30.0, mode="realtime")
    r, (killed, t_back), watch = fly_with(realtime, req, fault)
    outage = [s for _, s in watch.states if killed.t <= s.t <= t_back]
    after = [s for _, s in watch.states if s.t > t_back]
    drop = killed.z - min(s.z for s in outage)
    descent = min(s.z for s in outage) - min(s.z for s in after)
    print(f"\n  far expert down at {killed.z - ROOF:.0f} m above the pad for {t_back - killed.t:.1f} s of flight: "
          f"lost {drop:.1f} m meanwhile, then descended {descent:.1f} m; phases {[p for _, p in r.phases]}")
    assert drop < 3.0, f"the vehicle descended {drop:.1f} m blind while the far expert was down"
    assert "lost" in [p for _, p in r.phases], "the controller never reported the target lost"
    assert descent > 5.0, f"no descent after the far expert came back ({descent:.1f} m)"


def test_near_expert_killed_low_landing_survives(lockstep):
    """Below the far expert's good range it may see nothing: the vehicle then
    holds until the near expert is back, and lands."""
    def fault(watch):
        watch.wait_agl_below(14.0)
        lockstep.stack.kill("near_expert")

    r, _, _ = fly_with(lockstep, request("fault-near-low", 20.0, dx=-2.5, dy=1.5), fault)
    assert_landed(r, 1.5)
    wait_alive(lockstep, ["near_expert"], 30.0)


def test_controller_then_fusion_killed_lockstep_sim_reports_and_landing_resumes(lockstep):
    def fault(watch):
        watch.wait_agl_below(16.0)
        kill_and_wait_back(lockstep, "controller", 30.0, hold_s=4.0)
        watch.wait_agl_below(9.0)
        kill_and_wait_back(lockstep, "fusion", 30.0, hold_s=4.0)

    r, _, _ = fly_with(lockstep, request("fault-ctl-lock", 20.0, dx=1.5, dy=2.0), fault)
    timeouts = [e for e in r.events if e["kind"] == "cmd_timeout"]
    print(f"\n  cmd_timeout events: {len(timeouts)} ({timeouts[0]['reason'] if timeouts else '-'})")
    assert len(timeouts) >= 2, f"expected cmd_timeout Events for both outages, got {r.events}"
    assert_landed(r, 1.0)


def _hover_check(watch, t_kill_wall: float, t_back_wall: float) -> tuple[float, float]:
    """Largest |vz| and horizontal speed from 1.5 s after a kill until the service is back."""
    with watch.lock:
        held = [s for t, s in watch.states if t_kill_wall + 1.5 < t < t_back_wall]
    assert len(held) >= 5, f"too few states during the outage ({len(held)})"
    return max(abs(s.vz) for s in held), max(math.hypot(s.vx, s.vy) for s in held)


def test_controller_then_fusion_killed_realtime_sim_hovers_and_landing_resumes(realtime):
    def fault(watch):
        out = []
        for name, agl in (("controller", 14.0), ("fusion", 9.0)):
            watch.wait_agl_below(agl)
            t_kill = time.monotonic()
            kill_and_wait_back(realtime, name, 30.0, hold_s=3.5)
            out.append((name, *_hover_check(watch, t_kill, time.monotonic())))
        return out

    r, held, _ = fly_with(realtime, request("fault-rt", 18.0, mode="realtime"), fault)
    for name, vz, vh in held:
        print(f"\n  {name} down in real time: |vz| <= {vz:.2f} m/s, horizontal <= {vh:.2f} m/s while it was down")
        assert vz < 0.3 and vh < 0.5, f"{name} down: the vehicle did not hover (|vz| {vz:.2f}, {vh:.2f} m/s)"
    assert_landed(r, 1.0)


def test_router_restart_mid_trial_services_reconnect_without_restarting(lockstep):
    def fault(watch):
        watch.wait_agl_below(14.0)
        pids = {s: lockstep.stack.pids()[s] for s in SERVICES}
        lockstep.stack.kill(lockstep.stack.router)
        t_kill = time.monotonic()
        wait_for_tcp(lockstep.stack.port, None, 30.0, what="the router", period_s=0.02)
        t_up = time.monotonic()
        wait_alive(lockstep, SERVICES, 30.0)
        return pids, t_up - t_kill, time.monotonic() - t_up

    r, (pids, down_s, reconnect_s), _ = fly_with(lockstep, request("fault-router", 20.0, dx=-1.0, dy=-2.5), fault)
    print(f"\n  router down {down_s:.1f} s (restart policy); every service's token back {reconnect_s:.1f} s after it")
    assert reconnect_s < RECONNECT_S, f"services took {reconnect_s:.1f} s to reconnect"
    assert {s: lockstep.stack.pids()[s] for s in SERVICES} == pids, "a service was restarted instead of reconnecting"
    assert r.outcome in ("touchdown", "crash", "timeout", "abort"), f"the trial hung: {r.outcome}"
    assert_landed(r, 1.5)
