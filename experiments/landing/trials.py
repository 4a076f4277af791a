"""The paper's experiment: randomised landings, every model from the same starts.

    python -m experiments.trials --models dual,near,far --trials 10 --seed 0 --out runs/paper

Each trial's start is drawn once from ``--seed`` (x0 ~ U(--x0), y0 ~ U(--y0),
z0 from --z0 with every altitude present when there are enough trials, a
random heading) and flown by every model through the real stack (router and
service processes from compose.yaml, lock-step), so errors are paired.

``--parallel N`` flies N trials at once: N vehicles, each its own stack of
services in its own namespace (``{--namespace}/{model}/w{i}``), all on one
router. In lock-step a trial's result does not depend on N (the seed fixes
everything; wall time does not enter the loop).

Models are a comma-separated list of ``dual``, ``near``, ``far`` or named
configurations ``NAME=MODE[:GATE[:SMOOTHING]]`` (e.g.
``dual-tracked=dual:tracked:kalman``); ``--gate``/``--smoothing`` are the
defaults of models that do not name theirs.

Output under ``--out``: ``trials.jsonl`` (one line per finished trial and
model, appended and flushed at once: a crash loses at most the trial in
flight; ``--resume`` skips what is there, and refuses a run whose
``run.json`` names other settings, experts' weights or thresholds), ``tracks/``,
``diagnosis/`` (each frame's verdict against the sim's truth: :mod:`experiments.landing.diagnosis`), ``results.json``,
``report.md``, ``figures/`` and, with ``--record``, ``recordings/`` (one MCAP
per trial and model). Failures enter the statistics as large
errors (see :mod:`experiments.analysis.stats`).
"""
from __future__ import annotations

import argparse
import contextlib
import functools
import hashlib
import json
import logging
import math
import queue
import sys
import threading
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from common.launch import Stack, compose_env, free_port, load_compose
from common.keys import EXPERTS
from common.messages import MODES as CLOCKS, WEATHERS, PadPrior, ResetRequest
from detector.backends import cpu_precision
from experiments.analysis import stats
from common.argtypes import (altitudes, floats, int_range, interval, join_negative_values, namespace, non_negative,
                             non_negative_int, number, positive_int, unit_interval)
from experiments.training.make_dataset import SPLIT_SEEDS, TRIAL_SEEDS_END
from experiments.landing.runner import MODELS, LandingRunner, ModelConfig, result_dict
from services.fusion.core import SCHEDULE_RULES, SCHEDULES, SMOOTHINGS
from services.fusion.gates import GATES
from world.scene import HELD_OUT_STYLES, PAD_STYLES, SceneConfig

log = logging.getLogger("trials")

COMPOSE = Path(__file__).resolve().parents[2] / "compose.yaml"
# The paper's protocol, as these trials draw it by default: pad, start box, start altitudes; m.
PAPER_PROTOCOL = {"helipad": (-80.0, 75.0), "x0": (-95.0, -65.0), "y0": (60.0, 90.0), "z0": (70.0, 80.0, 90.0, 110.0)}
PAPER_Z0 = ",".join(f"{z:g}" for z in PAPER_PROTOCOL["z0"])  # the paper's altitudes as a --z0 default
ROOFS_NOTE = "buildings are {0:g}-{1:g} m tall: stay well over {1:g} m".format(*SceneConfig.height_m)  # --z0 help
WORKER_SCAN_S = 2.0  # how often the network is searched for new trial workers (--workers auto), s
CITY_STREAM = 1  # the random stream (beside --seed) that draws each trial's city with --scene-seeds
OCCLUSION_STREAM = 2  # ... and each trial's covered share of the pad with --occlusion A,B
PRIOR_STREAM = 3  # ... and each trial's error of the pad's prior with --pad-prior-sigma-m
OCCLUSION_DEFAULT = "0.1,0.3"  # --occlusion without a value: each trial covers U(0.1, 0.3) of the pad


def parse_models(text: str, gate: str, smoothing: str) -> list[ModelConfig]:
    """``dual,near,far`` or ``NAME=MODE[:GATE[:SMOOTHING]]`` items -> configs."""
    out = []
    for item in [s.strip() for s in text.split(",") if s.strip()]:
        name, _, spec = item.partition("=")
        parts = (spec or name).split(":")
        mode = parts[0]
        g = parts[1] if len(parts) > 1 else gate
        sm = parts[2] if len(parts) > 2 else smoothing
        if mode not in MODELS:
            raise argparse.ArgumentTypeError(f"--models: unknown model {mode!r} in {item!r}; expected one of {MODELS}")
        if g not in GATES or sm not in SMOOTHINGS or len(parts) > 3:
            raise argparse.ArgumentTypeError(f"--models: bad configuration {item!r} (gates {GATES}, smoothings {SMOOTHINGS})")
        out.append(ModelConfig(name, mode, g, sm))
    names = [m.name for m in out]
    if not out or len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(f"--models: need one or more distinct names, got {text!r}")
    return out


def slug(model_name: str) -> str:
    """A model's name as a namespace chunk and file name (``dual:tracked`` -> ``dual-tracked``)."""
    return model_name.replace(":", "-").replace("=", "-")


def city_range(text: str) -> list[int]:
    """``--scene-seeds A,B``: within the trial cities 0..9999, or within the validation scenes (flights a
    learned gate trains on: never a benchmark's city); training and test scenes are refused."""
    lo, hi = SPLIT_SEEDS["val"], SPLIT_SEEDS["test"] - 1
    try:
        return int_range("--scene-seeds", 0, TRIAL_SEEDS_END - 1)(text)
    except argparse.ArgumentTypeError as trial_error:
        try:
            return int_range("--scene-seeds", lo, hi)(text)
        except argparse.ArgumentTypeError:
            raise argparse.ArgumentTypeError(f"{trial_error} (or, for validation flights, {lo} <= A <= B <= {hi}; "
                                             "training and test scenes are never flown)") from None


def draw_starts(n: int, seed: int, x0, y0, z0s, scene_seeds=None, occlusion=None, prior_sigma_m=0.0) -> list[dict]:
    """The trials' starts: drawn once, shared by every model. With ``scene_seeds`` (A, B) each trial
    also draws its city from A..B, with ``occlusion`` (A, B) its covered share of the pad from U(A, B),
    each from a stream of its own: the other draws stay those of ``seed``."""
    rng = np.random.default_rng(seed)
    zs = list(z0s) * (n // len(z0s)) + list(rng.choice(z0s, n % len(z0s), replace=False))
    rng.shuffle(zs)
    starts = [{"trial": f"t{i:03d}", "index": i, "x": float(rng.uniform(*x0)), "y": float(rng.uniform(*y0)),
               "z": float(zs[i]), "yaw": float(rng.uniform(-math.pi, math.pi)),
               "wind_dir_deg": float(rng.uniform(0, 360))} for i in range(n)]
    if scene_seeds is not None:
        cities = np.random.default_rng([seed, CITY_STREAM]).integers(scene_seeds[0], scene_seeds[1] + 1, n)
        for s, city in zip(starts, cities):
            s["scene_seed"] = int(city)
    if occlusion is not None:
        shares = np.random.default_rng([seed, OCCLUSION_STREAM]).uniform(occlusion[0], occlusion[1], n)
        for s, share in zip(starts, shares):
            s["occlusion"] = round(float(share), 4)
    if prior_sigma_m > 0:
        errors = np.random.default_rng([seed, PRIOR_STREAM]).normal(0.0, prior_sigma_m, (n, 2))
        for s, (dx, dy) in zip(starts, errors):
            s["prior_error_m"] = [round(float(dx), 3), round(float(dy), 3)]
    return starts


def pad_prior(a, start: dict) -> PadPrior | None:
    """The trial's prior of the pad (for the prior gate): the pad's true position plus the drawn error."""
    if not a.pad_prior_sigma_m:
        return None
    dx, dy = start["prior_error_m"]
    roof = _pad_roof_m(start.get("scene_seed", a.scene_seed), tuple(a.helipad))
    return PadPrior(trial=start["trial"], x=a.helipad[0] + dx, y=a.helipad[1] + dy, z=roof, sigma_m=a.pad_prior_sigma_m)


@functools.lru_cache(maxsize=64)
def _pad_roof_m(scene_seed: int, helipad: tuple) -> float:
    """The pad's roof height in its city, m (a surveyed pad's height is known well)."""
    from world.scene import make_scene

    return float(make_scene(scene_seed, helipad).pad.z)


def request(a, start: dict) -> ResetRequest:
    return ResetRequest(trial=start["trial"], x=start["x"], y=start["y"], z=start["z"], yaw=start["yaw"],
                        scene_seed=start.get("scene_seed", a.scene_seed), helipad_x=a.helipad[0], helipad_y=a.helipad[1], wind_mps=a.wind,
                        wind_dir_deg=start["wind_dir_deg"], gust_mps=a.gust, weather=a.weather,
                        time_limit_s=a.time_limit_s, mode=a.clock, camera_hz=a.camera_hz, pad_style=a.pad_style,
                        twin_pad=a.twin_pad, occlusion=start.get("occlusion", 0.0), frame_drop=a.frame_drop,
                        camera_latency_ms=a.camera_latency_ms)


def done_keys(path: Path) -> set[tuple[str, str]]:
    return {(r["trial"], r["model"]) for r in stats.load_rows(path)} if path.exists() else set()


class _Dispatch:
    """The trials of one model still to fly, shared by the local vehicles and the remote workers: a trial
    taken by a worker that dies goes back; a row is written once, when its trial ends."""

    def __init__(self, a, model: ModelConfig, starts: list[dict], out: Path, bar: tqdm):
        self.a, self.model, self.out, self.bar = a, model, out, bar
        done = done_keys(out / "trials.jsonl")
        self.todo: queue.Queue = queue.Queue()
        for s in starts:
            if (s["trial"], model.name) not in done:
                self.todo.put(s)
        self.outstanding = self.todo.qsize()
        self.lock = threading.Lock()
        self.failed = threading.Event()  # one vehicle's error stops the others after their trial in flight
        self.errors: list[BaseException] = []

    def take(self) -> dict | None:
        """The next trial, or None once every trial has its row (or the run failed)."""
        while not self.failed.is_set():
            with self.lock:
                if self.outstanding == 0:
                    return None
            try:
                return self.todo.get(timeout=0.2)
            except queue.Empty:
                continue  # trials in flight elsewhere may still come back
        return None

    def give_back(self, s: dict) -> None:
        self.todo.put(s)

    def record(self, s: dict, row: dict, who: str) -> None:
        with self.lock:
            with open(self.out / "trials.jsonl", "a") as f:
                f.write(json.dumps(row) + "\n")
                f.flush()
            self.outstanding -= 1
            self.bar.update(1)
            tqdm.write(f"{self.model.name:>8} {s['trial']} z0={s['z']:.0f} ({who}): {row['outcome']:9s} "
                       f"error {row['error_m']:6.2f} m in {row['sim_time_s']:5.1f} s sim / "
                       f"{row['wall_time_s']:5.1f} s wall; chosen {row['selections']}")

    def guard(self, fn, *args) -> None:
        try:
            fn(*args)
        except BaseException as e:  # noqa: BLE001 - re-raised in the main thread
            self.errors.append(e)
            self.failed.set()


def _local_vehicle(d: _Dispatch, w: int, router_port: int) -> None:
    a, model = d.a, d.model
    with LandingRunner(model, namespace=f"{a.namespace}/{slug(model.name)}/w{w}", log_path=d.out / "services.log",
                       router_port=router_port, extra_env=schedule_env(a),
                       service_env=schedule_service_env(a)) as runner:
        while (s := d.take()) is not None:
            d.record(s, fly_one(a, runner, model, s, d.out), f"w{w}")


def _remote_worker(d: _Dispatch, session, ns: str) -> None:
    from experiments.landing import worker as remote

    while (s := d.take()) is not None:
        answer = remote.ask(session, ns, remote.spec(d.a.argv, d.model, s), d.failed)
        if answer is None:  # gone: another worker (or a local vehicle) flies it
            d.give_back(s)
            return
        save_trial(d.out, d.model, s, answer["track"], answer["diagnosis"])
        d.record(s, answer["row"], ns)


def _watch_workers(d: _Dispatch, session, threads: list, busy: set) -> None:
    """Start a dispatcher for every worker on the network, now and whenever one appears."""
    from experiments.landing import worker as remote

    while not d.failed.is_set():
        with d.lock:
            if d.outstanding == 0:
                return
        for ns in remote.discover(session):
            if ns not in busy:
                busy.add(ns)
                log.info("trials: worker %s joins", ns)
                t = threading.Thread(target=lambda n=ns: (d.guard(_remote_worker, d, session, n), busy.discard(n)),
                                     name=f"trials-{ns}", daemon=True)
                threads.append(t)
                t.start()
        time.sleep(WORKER_SCAN_S)


def run_model(a, model: ModelConfig, starts: list[dict], out: Path, bar: tqdm, router_port: int,
              session=None) -> None:
    """Fly every start not yet in trials.jsonl for ``model``: ``a.parallel`` local vehicles (one stack
    each, namespace ``{ns}/{model}/w{i}``, on one router) and, with ``session``, every remote worker on
    the network take the starts in turn."""
    d = _Dispatch(a, model, starts, out, bar)
    if d.outstanding == 0:
        return
    threads = [threading.Thread(target=d.guard, args=(_local_vehicle, d, w, router_port), name=f"trials-w{w}",
                                daemon=True) for w in range(min(a.parallel, d.outstanding))]
    for t in threads:
        t.start()
    if session is not None:
        _watch_workers(d, session, threads, set())
    for t in list(threads):
        t.join()
    if d.errors:
        raise d.errors[0]
    if d.outstanding:
        raise SystemExit(f"trials: {d.outstanding} trials of {model.name} left with no vehicle or worker to fly "
                         "them (--parallel 0 and every worker gone?); --resume flies them")


FAR_WINDOW_INPUT = 416  # px: the far expert's window network with --schedule-window (224 of a 448 px frame)


def schedule_options(a) -> dict:
    """Fusion's schedule options that differ from its defaults (``--schedule``, and with gated its rule,
    ``--schedule-ambiguous-both`` and ``--schedule-window``): the paper's schedule has none."""
    if a.schedule == "both":
        return {}
    given = {"schedule": a.schedule, "schedule_rule": a.schedule_rule if a.schedule_rule != "expert" else None,
             "schedule_ambiguous_both": a.schedule_ambiguous_both,
             "schedule_window": a.schedule_window}
    return {k: v for k, v in given.items() if v not in (None, False)}


def schedule_env(a) -> dict[str, str]:
    """:func:`schedule_options` as fusion's environment, for every model."""
    return {f"FUSION_{k.upper()}": "true" if v is True else str(v) for k, v in schedule_options(a).items()}


def schedule_service_env(a) -> dict[str, dict[str, str]]:
    """The per-service environment of the schedule options: with ``--schedule-window`` the far expert's
    window input (the near expert reads whole frames: its network is the cheap one)."""
    if not schedule_options(a).get("schedule_window"):
        return {}
    return {"far_expert": {"EXPERT_WINDOW_INPUT": str(FAR_WINDOW_INPUT)}}


def fly_trial(a, runner: LandingRunner, model: ModelConfig, s: dict, out: Path | None = None) -> tuple:
    """One trial flown by ``runner``: ``(row, track, diagnosis)`` (``out``: where a video's frames and a
    recording go; a remote worker has none)."""
    video = out is not None and a.video is not None and s["index"] == a.video
    frames_dir = out / "frames" / model.name / s["trial"] if video else None
    mcap = out / "recordings" / f"{s['trial']}_{slug(model.name)}.mcap" if out is not None and a.record else None
    r = runner.fly(request(a, s), record_frames=frames_dir, record_mcap=mcap, prior=pad_prior(a, s))
    row = result_dict(r, with_track=False)
    row.update(index=s["index"], z0=s["z"], scene_seed=s.get("scene_seed", a.scene_seed), helipad=list(a.helipad),
               track_file=str(track_path(model, s)), **({"occlusion": s["occlusion"]} if "occlusion" in s else {}),
               **({"prior_error_m": s["prior_error_m"]} if "prior_error_m" in s else {}),
               gate_agreement=r.diagnosis["gate"]["agreement"], gate_regret_px=r.diagnosis["gate"]["regret_px"],
               stat_error_m=stats.stat_error({**row, "error_m": r.error_m}))
    return row, r.track, r.diagnosis


def track_path(model: ModelConfig, s: dict) -> Path:
    return Path("tracks") / f"{slug(model.name)}_{s['trial']}.json"


def save_trial(out: Path, model: ModelConfig, s: dict, track, diagnosis) -> None:
    """A trial's track and diagnosis beside trials.jsonl (its row goes in by the caller, last)."""
    (out / track_path(model, s)).write_text(json.dumps(track))
    (out / "diagnosis").mkdir(exist_ok=True)
    (out / "diagnosis" / f"{slug(model.name)}_{s['trial']}.json").write_text(json.dumps(diagnosis))


def fly_one(a, runner: LandingRunner, model: ModelConfig, s: dict, out: Path) -> dict:
    """One trial flown by ``runner``: its trials.jsonl row (its track and diagnosis written beside)."""
    row, track, diagnosis = fly_trial(a, runner, model, s, out)
    save_trial(out, model, s, track, diagnosis)
    return row


def config_of(a, models) -> dict:
    return {"models": {m.name: {"mode": m.mode, "gate": m.gate, "smoothing": m.smoothing} for m in models},
            "trials": a.trials, "seed": a.seed, "helipad": a.helipad, "scene_seed": a.scene_seed, "x0": a.x0,
            **({"scene_seeds": a.scene_seeds} if a.scene_seeds is not None else {}),
            "y0": a.y0, "z0": a.z0, "wind_mps": a.wind, "gust_mps": a.gust, "weather": a.weather,
            "gate": a.gate, "smoothing": a.smoothing, "time_limit_s": a.time_limit_s,
            "failure_penalty_m": stats.FAILURE_PENALTY_M, "camera_hz": a.camera_hz, "mode": a.clock,
            "parallel": a.parallel, **world_options(a)}


def world_options(a) -> dict:
    """The benchmark's world options that differ from the plain world (none: the paper's run.json as it was)."""
    given = {"pad_style": a.pad_style, "twin_pad": a.twin_pad, "occlusion": a.occlusion, "frame_drop": a.frame_drop,
             "camera_latency_ms": a.camera_latency_ms, "pad_prior_sigma_m": a.pad_prior_sigma_m,
             **schedule_options(a)}
    return {k: v for k, v in given.items() if v not in ("", False, None, 0.0)}


def run_record(a, models, compose: Path = COMPOSE) -> dict:
    """What a run's trials depend on: its settings, and each expert's weights
    file (sha256) and thresholds as compose.yaml gives them. ``--parallel`` is
    left out: in lock-step it changes no result."""
    config = {k: v for k, v in config_of(a, models).items() if k != "parallel"}
    services = load_compose(compose)["services"]
    experts = {}
    for name in (f"{e}_expert" for e in EXPERTS):
        env = compose_env(services[name])
        path = compose.parent / env.get("EXPERT_WEIGHTS", "")
        experts[name] = {"weights": env.get("EXPERT_WEIGHTS"), "conf": env.get("EXPERT_CONF"),
                         "nms_iou": env.get("EXPERT_NMS_IOU"), "sha256": _sha256(path)}
        if env.get("EXPERT_BACKEND", "torch") != "torch":  # what runs then is the exported file beside the weights
            experts[name].update(backend=env["EXPERT_BACKEND"], exported_sha256=_sha256(path.with_suffix(".onnx")))
        if env.get("EXPERT_PRECISION", "f32") != "f32":  # absent at f32: run.json of runs before it still resume
            # what this CPU runs (bf16 asked runs f32 without bf16 instructions): a resume on another kind of CPU
            # is refused rather than mixing two numerics in one run
            experts[name]["precision"] = cpu_precision(env["EXPERT_PRECISION"])
    return json.loads(json.dumps({"config": config, "experts": experts}))  # as run.json reads back


def _sha256(path: Path) -> str | None:
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else None


def check_run_record(out: Path, record: dict) -> None:
    """Write ``out/run.json``, or, resuming, refuse a run flown with other settings or weights:
    its finished trials would be mixed with trials of another experiment."""
    path, flown = out / "run.json", (out / "trials.jsonl").exists()
    if not (path.exists() and flown):  # no trial finished yet: nothing to mix with
        if flown:
            log.warning("%s: no run.json (a run from before it was written): settings and weights not checked", out)
        path.write_text(json.dumps(record, indent=1) + "\n")
        return
    old = json.loads(path.read_text())
    changed = [k for k in sorted(set(old.get("config", {})) | set(record["config"]))
               if old.get("config", {}).get(k) != record["config"].get(k)]
    changed += [f"{name} {k}" for name in sorted(record["experts"])
                for k in ("weights", "sha256", "conf", "nms_iou", "backend", "exported_sha256", "precision")
                if old.get("experts", {}).get(name, {}).get(k) != record["experts"][name].get(k)]
    if changed:
        raise SystemExit(f"--resume: {out} was flown with other settings ({', '.join(changed)} changed; see "
                         f"{path}); choose another --out, or delete {out} to fly it again")


def finish(a, models, out: Path, wall_s: float) -> dict:
    """results.json, figures and report.md from what trials.jsonl holds."""
    from experiments.analysis.report import build

    rows = stats.load_rows(out / "trials.jsonl")
    names = [m.name for m in models]
    results = stats.summarize(rows, names, seed=a.seed)
    prev = json.loads((out / "results.json").read_text()) if (a.resume and (out / "results.json").exists()) else {}
    results["wall_time_s"] = round(wall_s + prev.get("wall_time_s", 0.0), 1)
    results["config"] = config_of(a, models)
    (out / "results.json").write_text(json.dumps(results, indent=2, default=float))
    build(out, rows, names, config=results["config"], wall_time_s=results["wall_time_s"], seed=a.seed)
    return results


def print_table(results: dict) -> None:
    print(f"{'model':>12} {'mean':>7} {'std':>7} {'median':>7} {'max':>7} {'success':>8}")
    for name, m in results["models"].items():
        print(f"{name:>12} {m['mean_error_m']:7.2f} {m['std_error_m']:7.2f} {m['median_error_m']:7.2f} "
              f"{m['max_error_m']:7.2f} {m['success_rate']:8.0%}")
    for pair, p in results["wilcoxon"].items():
        print(f"  wilcoxon {pair}: p = {p if p is None else round(p, 4)}")
    print(f"  wall time {results['wall_time_s']:.0f} s")


def parse_occlusion(text: str | None) -> list[float] | None:
    """``--occlusion``'s value: a share or a range A,B, within 0..0.5 -> [lo, hi] (None: no occlusion)."""
    if text is None:
        return None
    parts = text.split(",")
    values = floats(len(parts), "--occlusion")(text) if len(parts) in (1, 2) else None
    if values is None or not all(0.0 <= v <= 0.5 for v in values) or values[0] > values[-1]:
        raise argparse.ArgumentTypeError(f"--occlusion: expected a share or a range A,B within 0..0.5, got {text!r}")
    return [values[0], values[-1]]


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m experiments.trials", description=__doc__.splitlines()[0])
    p.add_argument("--models", default="dual,near,far", help="comma-separated models or NAME=MODE[:GATE[:SMOOTHING]]")
    p.add_argument("--trials", type=positive_int("--trials"), default=10)
    p.add_argument("--seed", type=non_negative_int("--seed"), default=0, help="draws the starts (and the bootstrap)")
    p.add_argument("--out", type=Path, default=Path("runs/paper"))
    p.add_argument("--resume", action="store_true", help="skip trials already in OUT/trials.jsonl")
    p.add_argument("--helipad", type=floats(2, "--helipad"), default=[-80.0, 75.0], help="pad centre X,Y, m")
    p.add_argument("--scene-seed", type=int, default=0, help="city seed (0..9999: never seen in training)")
    p.add_argument("--scene-seeds", type=city_range, default=None,
                   metavar="A,B", help="each trial draws its own city from seeds A..B (within 0..9999; the same "
                                       "city for every model; or within the validation scenes 200000..299999, to "
                                       "record flights a learned gate trains on); overrides --scene-seed")
    p.add_argument("--x0", type=interval("--x0"), default=[-95.0, -65.0], help="start x range A,B, m")
    p.add_argument("--y0", type=interval("--y0"), default=[60.0, 90.0], help="start y range A,B, m")
    p.add_argument("--z0", type=altitudes("--z0"), default="70,80,90,110", help="start altitudes, comma-separated, m")
    p.add_argument("--wind", type=non_negative("--wind"), default=0.0, help="steady wind, m/s (random direction)")
    p.add_argument("--gust", type=non_negative("--gust"), default=0.0, help="turbulence intensity, m/s")
    p.add_argument("--weather", choices=WEATHERS, default="clear")
    p.add_argument("--pad-style", choices=PAD_STYLES + HELD_OUT_STYLES, default="",
                   help=f"force the pad's style (default: each city's own); {', '.join(HELD_OUT_STYLES)} are never "
                        "in any training set")
    p.add_argument("--twin-pad", action="store_true",
                   help="a second genuine pad (same style and size) 30-70 m from the target; touching down on it is "
                        "the outcome decoy_landing")
    p.add_argument("--occlusion", nargs="?", const=OCCLUSION_DEFAULT, default=None, metavar="SHARE|A,B",
                   help="cover part of the pad (a vehicle or crate): a share of its area, or each trial draws one "
                        f"from U(A,B); without a value {OCCLUSION_DEFAULT}; within 0..0.5")
    p.add_argument("--frame-drop", type=unit_interval("--frame-drop"), default=0.0, metavar="P",
                   help="the camera loses each frame with probability P")
    p.add_argument("--camera-latency-ms", type=number("--camera-latency-ms", float, 0.0, 2000.0), default=0.0,
                   metavar="L", help="frames reach the experts L ms late (real time); lock-step renders the pose "
                                     "of L ms earlier")
    p.add_argument("--pad-prior-sigma-m", type=number("--pad-prior-sigma-m", float, 0.0, 100.0), default=0.0,
                   metavar="S", help="the mission's prior of the pad (for the prior gate): its true position plus an "
                                     "error drawn per trial and axis from N(0, S), m; 0 = no prior sent")
    p.add_argument("--schedule", choices=SCHEDULES, default="both",
                   help="fusion's expert schedule for every model: both (every expert on every frame, the paper) or "
                        "gated (only the expert in use while the pad is deep in its regime; rows count each "
                        "expert's CPU seconds)")
    p.add_argument("--schedule-rule", choices=SCHEDULE_RULES, default="expert",
                   help="with --schedule gated, fusion's rule: expert (one expert alone only while it is in use and "
                        "deep in its regime) or size (by the chosen box's size alone, whichever expert drew it)")
    p.add_argument("--schedule-ambiguous-both", action="store_true",
                   help="with --schedule gated: both experts after a frame on which an expert reported more than one "
                        "box (a second pad or a decoy in view)")
    p.add_argument("--schedule-window", action="store_true",
                   help=f"with --schedule gated: the far expert reads only a window of the next frame around the "
                        f"chosen box (its network at {FAR_WINDOW_INPUT} px instead of 832; the whole frame every "
                        f"100th frame and after a frame without a box)")
    p.add_argument("--clock", choices=CLOCKS, default="lockstep",
                   help="lockstep: the sim waits for each frame's command (results do not depend on the host); "
                        "realtime: wall-clock rate, latency enters the results")
    p.add_argument("--camera-hz", type=number("--camera-hz", float, 0.5, 100.0), default=10.0, metavar="H",
                   help="camera rate, Hz")
    p.add_argument("--gate", choices=GATES, default="paper", help="default gate of the models")
    p.add_argument("--smoothing", choices=SMOOTHINGS, default="ma5", help="default smoothing of the models")
    p.add_argument("--time-limit-s", type=non_negative("--time-limit-s"), default=300.0)
    p.add_argument("--video", type=int, default=None, metavar="TRIAL", help="record trial number TRIAL and write an MP4")
    p.add_argument("--record", action="store_true",
                   help="record every trial with services.recorder: OUT/recordings/<trial>_<model>.mcap "
                        "(opens in Foxglove; python -m experiments.replay_mcap replays it)")
    p.add_argument("--namespace", type=namespace("--namespace"), default="trials", help="namespace prefix of the stacks")
    p.add_argument("--parallel", type=non_negative_int("--parallel"), default=1, metavar="N",
                   help="vehicles flying at once on one router, each its own namespace and stack "
                        "(lock-step: results do not depend on N; 0 only with --workers)")
    p.add_argument("--workers", choices=("auto",), default=None,
                   help="auto: also spread the trials over every experiments.worker on the network of --connect "
                        "(found by their liveliness tokens, joining as they appear)")
    p.add_argument("--connect", default=None, metavar="ENDPOINT",
                   help="the network's router, for --workers (e.g. tcp/HOST:7447)")
    raw = join_negative_values(sys.argv[1:] if argv is None else list(argv))
    a = p.parse_args(raw)
    a.argv = list(raw)  # what a remote worker rebuilds these options from
    try:
        a.models_cfg = parse_models(a.models, a.gate, a.smoothing)
        a.occlusion = parse_occlusion(a.occlusion)
    except argparse.ArgumentTypeError as e:
        p.error(str(e))
    if not 0 <= a.scene_seed < TRIAL_SEEDS_END:
        p.error(f"--scene-seed: {a.scene_seed} outside 0..{TRIAL_SEEDS_END - 1} (higher seeds are training scenes)")
    if a.video is not None and not 0 <= a.video < a.trials:
        p.error(f"--video: trial {a.video} outside 0..{a.trials - 1}")
    if a.time_limit_s <= 0:
        p.error("--time-limit-s: must be positive")
    if a.workers and not a.connect:
        p.error("--workers: give the network's router with --connect ENDPOINT")
    if a.parallel == 0 and not a.workers:
        p.error("--parallel: 0 vehicles here needs --workers (someone must fly the trials)")
    if a.workers and (a.video is not None or a.record):
        p.error("--workers: --video and --record keep files on the host that flies, which a worker is not")
    return a


@contextlib.contextmanager
def _network(a):
    """A session to the network of ``--connect`` when trials go to remote workers, else None."""
    if not a.workers:
        yield None
        return
    from common.session import harness_login, make_config, open_session

    session = open_session(make_config("client", connect=[a.connect], **harness_login()), max_wait_s=30)
    try:
        yield session
    finally:
        session.close()


def main(a) -> dict:
    out = a.out
    if (out / "trials.jsonl").exists() and not a.resume:
        raise SystemExit(f"--out: {out / 'trials.jsonl'} exists; pass --resume to continue it or choose another --out")
    (out / "tracks").mkdir(parents=True, exist_ok=True)
    check_run_record(out, run_record(a, a.models_cfg))
    starts = draw_starts(a.trials, a.seed, a.x0, a.y0, a.z0, a.scene_seeds, a.occlusion, a.pad_prior_sigma_m)
    (out / "starts.json").write_text(json.dumps(starts, indent=1))
    t0 = time.monotonic()
    total = len(starts) * len(a.models_cfg)
    with tqdm(total=total, initial=len(done_keys(out / "trials.jsonl")), desc="trials", unit="trial") as bar, \
            Stack(COMPOSE, port=free_port(), only=[], log_sink=out / "router.log") as router, \
            _network(a) as session:
        for model in a.models_cfg:
            run_model(a, model, starts, out, bar, router.port, session)
    results = finish(a, a.models_cfg, out, time.monotonic() - t0)
    print_table(results)
    print(f"report: {out / 'report.md'}")
    return results


if __name__ == "__main__":
    from common.signals import interrupt_on_signals

    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    interrupt_on_signals()  # also when started with & (SIGINT ignored) and for SIGTERM: the stacks stop
    try:
        main(parse_args())
    except KeyboardInterrupt:
        raise SystemExit("interrupted: pass --resume to continue (finished trials are kept)") from None
