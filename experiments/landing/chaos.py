"""Chaos: dual landings while a random service is killed at a random moment of each.

    python -m experiments.chaos --trials N --seed S [--out DIR] [--services LIST] [--kill-at-s A,B] [--z0 LIST]
                                [--resume]

Each trial draws (from ``--seed``) a start of the paper's protocol (its start
box, and its altitudes unless ``--z0`` gives others), a city
from 0..9999, one service of ``--services`` (default every service but the
sim: far_expert, near_expert, fusion, controller) and a moment of its flight,
``--kill-at-s`` seconds of sim time after the trial's reset; when the sim's
clock (its VehicleState of that trial) reaches it, the service is SIGKILLed,
as a crash would kill it, and the stack's supervisor restarts it per
compose.yaml's policy (``unless-stopped``). One long-lived stack flies every
trial (lock-step; the sim hovers through a missing command and says so in a
``cmd_timeout`` Event). The moment is one of the flight, not of the wall
clock: lock-step flies as fast as the host computes, and a wall-clock moment
fell after the landing on a fast host (18 of 30 trials in session 26). A
trial that ends before its moment is reached says so (``done`` false in its
row's ``kill``).

A trial ``landed`` (touchdown), ``failed_safe`` (it ended with a terminal
Event that names why: timeout, abort, crash, decoy landing) or is a ``hang``
(no terminal Event within the wall limit). Every trial's row (its kill, its
outcome) is appended to ``OUT/trials.jsonl`` as it ends; ``lost_rows`` counts
trials flown whose row is not there. ``--resume`` skips trials already in it.
Ends with one line ``landed=<n> failed_safe=<n> hangs=<n> lost_rows=<n>``.
"""
from __future__ import annotations

import argparse
import json
import logging
import threading
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from common.argtypes import altitudes, interval, non_negative_int, positive_int
from common.messages import MessageError, ResetRequest, VehicleState
from experiments.analysis import stats
from experiments.landing.runner import LandingRunner, ModelConfig, result_dict
from experiments.landing.trials import PAPER_PROTOCOL as PAPER, PAPER_Z0, ROOFS_NOTE, draw_starts

log = logging.getLogger("chaos")

VICTIMS = ("far_expert", "near_expert", "fusion", "controller")  # the sim is the world: never killed
KILL_STREAM = 7  # the random stream (beside --seed) that draws each trial's victim and moment
WALL_LIMIT_S = 600.0  # a trial without a terminal Event by then is a hang, s


def plan(n: int, seed: int, victims: tuple[str, ...], at_s: tuple[float, float],
         z0s: tuple[float, ...] = PAPER["z0"]) -> list[dict]:
    """Each trial's start (the paper's protocol at altitudes ``z0s``, m; a city of its own) and its kill: service
    and moment, s of sim time after the reset."""
    starts = draw_starts(n, seed, PAPER["x0"], PAPER["y0"], z0s, scene_seeds=[0, 9999])
    rng = np.random.default_rng([seed, KILL_STREAM])
    for s in starts:
        s["kill"] = {"service": str(victims[int(rng.integers(len(victims)))]),
                     "at_s": round(float(rng.uniform(*at_s)), 2)}
    return starts


def fly(runner: LandingRunner, start: dict, time_limit_s: float) -> dict:
    """One trial with its kill; its row."""
    req = ResetRequest(trial=start["trial"], x=start["x"], y=start["y"], z=start["z"], yaw=start["yaw"],
                       scene_seed=start["scene_seed"], helipad_x=PAPER["helipad"][0], helipad_y=PAPER["helipad"][1],
                       time_limit_s=time_limit_s)
    kill, killed, ended = start["kill"], {}, threading.Event()
    clock = SimClock(runner, start["trial"])

    def strike() -> None:
        if clock.wait_until(kill["at_s"], ended):
            runner.stack.kill(kill["service"])
            killed["wall_s"] = round(clock.wall_s(), 2)
            log.info("%s: killed %s at %.1f s of flight (%.1f s wall after the reset)", start["trial"],
                     kill["service"], kill["at_s"], killed["wall_s"])

    striker = threading.Thread(target=strike, name="chaos-strike", daemon=True)
    striker.start()
    try:
        res = runner.fly(req, wall_timeout_s=WALL_LIMIT_S)
    finally:
        ended.set()
        striker.join()
        clock.close()
    row = result_dict(res, with_track=False)
    row.update(kill={**kill, "done": bool(killed), **killed}, scene_seed=start["scene_seed"], z0=start["z"],
               verdict=verdict(row["outcome"]))
    return row


class SimClock:
    """The sim time of one trial's latest VehicleState, s (-1 until its first)."""

    def __init__(self, runner: LandingRunner, trial: str):
        self.trial, self.t, self.t0_wall = trial, -1.0, time.monotonic()
        self.cond = threading.Condition()
        self.sub = runner.session.declare_subscriber(runner.keys.state, self._on_state)

    def _on_state(self, sample) -> None:
        try:
            st = VehicleState.decode(sample.payload.to_bytes(), str(sample.key_expr))
        except MessageError as e:  # not the sim's: it cannot move the clock
            log.warning("chaos: dropped a bad state: %s", e)
            return
        if st.trial == self.trial:  # the previous trial's last states say nothing of this one's clock
            with self.cond:
                self.t = st.t
                self.cond.notify_all()

    def wait_until(self, t_s: float, ended: threading.Event) -> bool:
        """True once the trial's clock reaches ``t_s``; False if ``ended`` is set first."""
        with self.cond:
            while self.t < t_s:
                if ended.is_set():
                    return False
                self.cond.wait(0.05)
        return not ended.is_set()

    def wall_s(self) -> float:
        return time.monotonic() - self.t0_wall

    def close(self) -> None:
        self.sub.undeclare()


def verdict(outcome: str) -> str:
    """landed, failed_safe (a terminal Event that names why) or hang."""
    return "landed" if outcome == "touchdown" else "hang" if outcome == "hang" else "failed_safe"


def summary(rows: list[dict], flown: int) -> dict:
    verdicts = [r["verdict"] for r in rows]
    return {"landed": verdicts.count("landed"), "failed_safe": verdicts.count("failed_safe"),
            "hangs": verdicts.count("hang"), "lost_rows": max(flown - len(rows), 0)}


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m experiments.chaos", description=__doc__.splitlines()[0])
    p.add_argument("--trials", type=positive_int("--trials"), required=True)
    p.add_argument("--seed", type=non_negative_int("--seed"), required=True)
    p.add_argument("--out", type=Path, default=Path("runs/chaos"))
    p.add_argument("--services", default=",".join(VICTIMS), help="services to kill, comma-separated (not the sim)")
    p.add_argument("--kill-at-s", type=interval("--kill-at-s"), default=[2.0, 30.0], metavar="A,B",
                   help="the kill comes A..B s of sim time after each trial's reset (default 2,30: a dual landing "
                        "of the paper's protocol takes 31-55 s)")
    p.add_argument("--time-limit-s", type=positive_int("--time-limit-s"), default=150, help="sim time per trial")
    p.add_argument("--z0", type=altitudes("--z0"), default=PAPER_Z0, metavar="LIST",
                   help=f"start altitudes, comma-separated, m (default the paper's %(default)s; {ROOFS_NOTE})")
    p.add_argument("--resume", action="store_true", help="skip trials already in OUT/trials.jsonl")
    a = p.parse_args(argv)
    a.victims = tuple(s.strip() for s in a.services.split(",") if s.strip())
    bad = [s for s in a.victims if s not in VICTIMS]
    if bad or not a.victims:
        p.error(f"--services: {bad or a.services!r} not among {', '.join(VICTIMS)} (the sim is never killed)")
    return a


def main(argv=None) -> dict:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    a = parse_args(argv)
    path = a.out / "trials.jsonl"
    done = {r["trial"] for r in stats.rows_to_resume(path, a.resume)}
    todo = [s for s in plan(a.trials, a.seed, a.victims, tuple(a.kill_at_s), a.z0) if s["trial"] not in done]
    flown = len(done)
    with LandingRunner(ModelConfig("dual"), namespace="chaos", log_path=a.out / "services.log") as runner:
        for s in tqdm(todo, desc="chaos", unit="trial"):
            row = fly(runner, s, a.time_limit_s)
            flown += 1
            with open(path, "a") as f:
                f.write(json.dumps(row) + "\n")
                f.flush()
            what = (f"killed {s['kill']['service']} at {s['kill']['at_s']:.1f} s" if row["kill"]["done"] else
                    f"{s['kill']['service']} not killed (the trial ended before {s['kill']['at_s']:.1f} s)")
            tqdm.write(f"{s['trial']}: {what} -> {row['outcome']} ({row['reason']}), error {row['error_m']:.2f} m")
    rows = stats.load_rows(path)
    counts = summary(rows, flown)
    (a.out / "summary.json").write_text(json.dumps({**counts, "trials": a.trials, "seed": a.seed,
                                                    "services": list(a.victims)}, indent=1) + "\n")
    print(" ".join(f"{k}={v}" for k, v in counts.items()))
    return counts


if __name__ == "__main__":
    main()
