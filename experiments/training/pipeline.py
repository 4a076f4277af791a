"""The experts from nothing: every step from an empty ``data/`` and ``ckpt/`` to ``weights/*.pt``, their exported
files, calibration, evaluation and the model card, as one resumable pipeline.

    python -m experiments.pipeline [--out DIR] [--quick] [--only STEP[,STEP]] [--list] [--status] [--force STEP]
                                   [--parallel N] [--pack FILE | --unpack FILE]

The steps are the chain of commands of docs/model_card_preamble.md (datasets,
base training, fine-tuning on hard negatives, two rounds of mining, the far
expert's small-pad round), then ``experiments.calibrate`` (its calibrated
copies are the weights), ``experiments.export``, ``experiments.eval_detector``
and ``experiments.model_card``. Everything is written under ``--out`` (default
``.``: the repository's ``data/``, ``ckpt/``, ``weights/`` and ``docs/results/``;
give another folder to reproduce the shipped files beside them).

A step is skipped when it is up to date: its stamp (``OUT/.pipeline/<step>.json``)
holds the hash of its command, of the content of every input it reads and
of the code it runs (the tool's module, ``detector/`` and ``world/``), and its
outputs exist. Anything else runs it again, after removing what it had
half written. A kill at any time loses only the step in flight (a training
step continues from its own ``.ckpt`` file). One progress line per step.
A stamp records its outputs' hashes: a dataset or a training's weights may be
absent (a run moved by ``--pack`` / ``--unpack``,
:mod:`experiments.training.pipeline_state`) and its step stays up to date; a
run re-makes it when a step that will run reads it, and fails if it comes out
otherwise than recorded.
``--parallel N`` runs independent steps side by side on N cores
(:mod:`experiments.training.pipeline_parallel`). ``--quick`` runs the same
graph at tiny sizes (a smoke test, minutes; the weights are not meant to work).
"""
from __future__ import annotations

import argparse
import contextlib
import fcntl
import hashlib
import importlib
import importlib.util
import json
import logging
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from common.argtypes import positive_int
from experiments.training import pipeline_parallel
from experiments.training.pipeline_parallel import STAMPS

log = logging.getLogger("pipeline")

ROOT = Path(__file__).resolve().parents[2]
CODE_DIRS = ("detector", "world")  # code every step depends on, beside its own tool's module


@dataclass(frozen=True)
class Sizes:
    """How big each kind of step is: the shipped run (``FULL``) or a smoke run (``QUICK``)."""

    train: int = 3000    # frames of each expert's training set
    val: int = 300       # validation frames
    hard: int = 1500     # hard-negative frames per set
    pool: int = 4000     # frames of a pool to mine
    high: int = 1500     # the far expert's frames with the pad high up
    weather: int = 1500  # each expert's night and rain frames (round 2: docs/results/weather)
    glare: int = 750     # its glare frames, and its frames with the pad partly covered
    base_epochs: int = 20
    tune_epochs: tuple[int, ...] = (3, 2, 2, 1, 2)  # far: hn, hn2, hn3, loc, final (near takes hn, hn2, final)
    weather_epochs: tuple[int, int] = (1, 1)        # each weather round's epochs: near takes w1, w2, w3 (one each)
    val_n: tuple[int, int, int] = (150, 200, 100)   # validation frames used: far base, near base, fine-tunes
    calib: tuple[int, int] = (1000, 600)            # calibration fit and held-out frames
    eval: tuple[int, int] = (60, 100)               # test frames per band, pad-free test frames
    crop: tuple[int, int] = (384, 512)              # the fine-tunes' training crop, far and near, px of the input


FULL = Sizes()
QUICK = Sizes(train=16, val=4, hard=4, pool=8, high=4, weather=4, glare=4, base_epochs=1, tune_epochs=(1, 1, 1, 1, 1),
              val_n=(2, 2, 2), calib=(8, 4), eval=(1, 2), crop=(160, 160))


@dataclass(frozen=True)
class Step:
    """One command: ``python -m experiments.<tool> <args>``, reading ``inputs`` and writing ``outputs``."""

    name: str
    tool: str
    args: tuple[str, ...]
    inputs: tuple[str, ...] = ()
    outputs: tuple[str, ...] = ()
    resume_from: str | None = None  # a checkpoint the tool continues from (``--resume``) after a kill

    def argv(self, out: Path) -> list[str]:
        return [a.replace("@", str(out) + "/") for a in self.args]


@dataclass
class Graph:
    """The steps in order (each reads only what an earlier step or the repository holds)."""

    steps: list[Step] = field(default_factory=list)

    def add(self, name, tool, args, inputs=(), outputs=(), resume_from=None) -> None:
        self.steps.append(Step(name, tool, tuple(str(a) for a in args), tuple(inputs), tuple(outputs), resume_from))


H = ("--negative-fraction", "1", "--decoy-share", "0.9")  # hard negatives: pad-free frames aimed at decoy roofs


def _data(g: Graph, name: str, regime: str, n: int, *extra) -> None:
    g.add(name, "make_dataset", ["--regime", regime, "--n", n, "--out", f"@data/{name}", *extra],
          outputs=[f"@data/{name}"])


def _train(g: Graph, name: str, expert: str, data: list[str], epochs: int, rest: list, init: str | None = None,
           out: str | None = None) -> None:
    out = out or f"@ckpt/{name}.pt"
    init_args = ["--init", init] if init else []
    g.add(name, "train_expert", ["--expert", expert, "--data", *[f"@data/{d}" for d in data], "--val",
                                 f"@data/{expert}_val", *rest, "--epochs", epochs, *init_args, "--out", out],
          inputs=[*[f"@data/{d}" for d in dict.fromkeys(data)], f"@data/{expert}_val", *([init] if init else [])],
          outputs=[out], resume_from=f"{out}.ckpt")


def _mine(g: Graph, name: str, weights: str, pool: str) -> None:
    g.add(name, "mine_negatives", ["--weights", weights, "--pool", f"@data/{pool}", "--out", f"@data/{name}",
                                   "--min-score", "0.1"], inputs=[weights, f"@data/{pool}"], outputs=[f"@data/{name}"])


def _far_weather(g: Graph, z: Sizes) -> None:
    """The far expert's weather round (docs/results/weather, rounds 2 and 2b): night, rain, glare and partly
    covered pads, one gentle epoch; its own false positives mined from the pad-free pool; one more epoch with
    them replayed (the shipped far.pt). The near expert's round failed its decoy criterion and is not here."""
    _data(g, "far_weather", "far", z.weather, "--first-scene-seed", 125000, "--weathers", "night,rain")
    _data(g, "far_glare", "far", z.glare, "--first-scene-seed", 127000, "--weathers", "glare")
    _data(g, "far_occluded", "far", z.glare, "--first-scene-seed", 128000, "--occlusion", "0.05,0.4")
    w = ["--val-n", z.val_n[2], "--lr", 0.001, "--warmup-iters", 50, "--threads", 2, "--crop", z.crop[0]]
    weather = ["far_weather", "far_weather", "far_glare", "far_occluded"]
    first, second = z.weather_epochs
    _train(g, "far_w2", "far", ["far_train", "far_hard", "far_high", *weather], first, w, "@ckpt/far_final.pt")
    _mine(g, "far_w2_mined", "@ckpt/far_w2.pt", "far_pool")
    _train(g, "far_w3", "far", ["far_train", "far_hard", "far_high", "far_w2_mined", "far_w2_mined", *weather], second,
           w, "@ckpt/far_w2.pt", "@ckpt/far.pt")


def _near_weather(g: Graph, z: Sizes) -> None:
    """The near expert's weather round (docs/results/weather, rounds 2 and 2b; judged in closed loop): one
    weather epoch, both pools mined with it, an epoch with those replayed, both pools mined again, a last epoch
    with the second mining replayed twice (the shipped near.pt)."""
    _data(g, "near_weather", "near", z.weather, "--first-scene-seed", 173000, "--weathers", "night,rain")
    _data(g, "near_glare", "near", z.glare, "--first-scene-seed", 175000, "--weathers", "glare")
    _data(g, "near_occluded", "near", z.glare, "--first-scene-seed", 176000, "--occlusion", "0.05,0.4")
    w = ["--val-n", z.val_n[2], "--lr", 0.001, "--warmup-iters", 50, "--threads", 2, "--crop", z.crop[1]]
    weather = ["near_weather", "near_glare", "near_occluded"]
    base = ["near_train", "near_hard"]
    first, second = z.weather_epochs
    _train(g, "near_w1", "near", [*base, "near_weather", *weather], first, w, "@ckpt/near_final.pt")
    _mine(g, "near_w1_mined_a", "@ckpt/near_w1.pt", "near_pool")
    _mine(g, "near_w1_mined_b", "@ckpt/near_w1.pt", "near_pool2")
    m1 = ["near_w1_mined_a", "near_w1_mined_b"]
    _train(g, "near_w2", "near", [*base, *m1, *m1, *weather], first, w, "@ckpt/near_w1.pt")
    _mine(g, "near_w2_mined_a", "@ckpt/near_w2.pt", "near_pool")
    _mine(g, "near_w2_mined_b", "@ckpt/near_w2.pt", "near_pool2")
    m2 = ["near_w2_mined_a", "near_w2_mined_b"]
    _train(g, "near_w3", "near", [*base, *m1, *m2, *m2, *weather], second, w, "@ckpt/near_w2.pt", "@ckpt/near.pt")


def graph(z: Sizes) -> Graph:
    """The pipeline's steps at sizes ``z`` (paths under the output folder begin with ``@``)."""
    g = Graph()
    for e in ("far", "near"):
        _data(g, f"{e}_train", e, z.train, "--split", "train")
        _data(g, f"{e}_val", e, z.val, "--split", "val")
    _data(g, "far_hard", "far", z.hard, *H, "--first-scene-seed", 120000, "--altitude-m", "10,130")
    _data(g, "far_hard_low", "far", z.hard, *H, "--first-scene-seed", 121000, "--altitude-m", "3,40")
    _data(g, "far_pool", "far", z.pool, *H, "--first-scene-seed", 122000, "--altitude-m", "3,130")
    _data(g, "near_hard", "near", z.hard, *H, "--first-scene-seed", 170000)
    _data(g, "near_pool", "near", z.pool, *H, "--first-scene-seed", 171000)
    _data(g, "near_pool2", "near", z.pool, *H, "--first-scene-seed", 172000)
    _data(g, "far_high", "far", z.high, "--first-scene-seed", 123000, "--altitude-m", "90,135")
    _data(g, "far_high2", "far", z.high, "--first-scene-seed", 124000, "--altitude-m", "95,135")
    far_n, near_n, tune_n = z.val_n
    _train(g, "far_base", "far", ["far_train"], z.base_epochs, ["--val-n", far_n, "--val-every", 2, "--threads", 1])
    _train(g, "near_base", "near", ["near_train"], z.base_epochs,
           ["--val-n", near_n, "--val-every", 2, "--threads", 1])
    f = ["--val-n", tune_n, "--lr", 0.002, "--warmup-iters", 50, "--threads", 1]
    f2 = ["--val-n", tune_n, "--lr", 0.002, "--warmup-iters", 50, "--threads", 2]
    hn, hn2, hn3, loc, final = z.tune_epochs
    _train(g, "far_hn", "far", ["far_train", "far_hard"], hn, [*f, "--crop", z.crop[0]], "@ckpt/far_base.pt")
    _train(g, "far_hn2", "far", ["far_train", "far_hard", "far_hard_low"], hn2, [*f, "--crop", z.crop[0]],
           "@ckpt/far_hn.pt")
    _mine(g, "far_mined", "@ckpt/far_hn2.pt", "far_pool")
    _train(g, "far_hn3", "far", ["far_train", "far_hard", "far_hard_low", "far_mined", "far_mined"], hn3,
           [*f, "--crop", z.crop[0]], "@ckpt/far_hn2.pt")
    _train(g, "far_loc", "far", ["far_train", "far_hard", "far_high", "far_high"], loc,
           ["--val-n", tune_n, "--lr", 0.001, "--warmup-iters", 50, "--threads", 2, "--crop", z.crop[0]],
           "@ckpt/far_hn3.pt")
    _mine(g, "far_mined2", "@ckpt/far_loc.pt", "far_pool")
    _train(g, "far_final", "far", ["far_train", "far_hard", "far_hard_low", "far_mined2", "far_mined2", "far_high",
                                   "far_high2"], final, [*f2, "--crop", z.crop[0]], "@ckpt/far_loc.pt")
    _far_weather(g, z)
    _train(g, "near_hn", "near", ["near_train", "near_hard"], hn, [*f, "--crop", z.crop[1]], "@ckpt/near_base.pt")
    _mine(g, "near_mined", "@ckpt/near_hn.pt", "near_pool")
    _train(g, "near_hn2", "near", ["near_train", "near_hard", "near_mined", "near_mined"], hn2,
           [*f2, "--crop", z.crop[1]], "@ckpt/near_hn.pt")
    _mine(g, "near_mined_a", "@ckpt/near_hn2.pt", "near_pool")
    _mine(g, "near_mined_b", "@ckpt/near_hn2.pt", "near_pool2")
    m = ["near_mined_a", "near_mined_b"]
    _train(g, "near_final", "near", ["near_train", "near_hard", *m, *m], final, [*f2, "--crop", z.crop[1]],
           "@ckpt/near_hn2.pt")
    _near_weather(g, z)
    fit, held = z.calib
    g.add("calibrate", "calibrate", ["--weights-dir", "@ckpt", "--backend", "torch", "--write-to", "@weights",
                                     "--n-fit", fit, "--n-held", held, "--out", "@docs/results/calibration"],
          inputs=["@ckpt/far.pt", "@ckpt/near.pt"],
          outputs=["@weights/far.pt", "@weights/near.pt", "@docs/results/calibration"])
    n_band, n_neg = z.eval
    for e in ("far", "near"):
        g.add(f"export_{e}", "export", ["--expert", e, "--weights", f"@weights/{e}.pt", "--out", f"@weights/{e}.onnx"],
              inputs=[f"@weights/{e}.pt"], outputs=[f"@weights/{e}.onnx"])
        g.add(f"eval_{e}", "eval_detector", ["--expert", e, "--weights", f"@weights/{e}.pt", "--out",
                                             f"@docs/results/detectors/{e}", "--n-per-band", n_band, "--n-negative",
                                             n_neg], inputs=[f"@weights/{e}.pt"],
              outputs=[f"@docs/results/detectors/{e}"])
    g.add("model_card", "model_card", ["--weights-dir", "@weights", "--metrics-dir", "@docs/results/detectors",
                                       "--calibration-dir", "@docs/results/calibration"],
          inputs=["@weights/far.pt", "@weights/near.pt", "@weights/far.onnx", "@weights/near.onnx",
                  "@docs/results/detectors", "@docs/results/calibration", "docs/model_card_preamble.md"],
          outputs=["@weights/MODEL_CARD.md"])
    return g


# -- hashing and stamps -----------------------------------------------------------------------


class Hasher:
    """Content hashes of files and folders, each computed once per run (a dataset is read by many steps). A path
    that is absent has the hash its producer's stamp recorded (``recorded``), if any: the outputs of a run moved
    to another machine without its datasets (:mod:`experiments.training.pipeline_state`)."""

    def __init__(self, recorded: dict[Path, str] | None = None):
        self.cache: dict[Path, str] = {}
        self.recorded = {p.resolve(): h for p, h in (recorded or {}).items()}

    def of(self, path: Path) -> str:
        path = path.resolve()
        if path not in self.cache:
            found = self._compute(path)
            if found == "missing" and path in self.recorded:
                return self.recorded[path]  # not cached: the path may be re-made in this run
            self.cache[path] = found
        return self.cache[path]

    def _compute(self, path: Path) -> str:
        h = hashlib.sha256()
        if path.is_file():
            h.update(path.read_bytes())
        elif path.is_dir():
            for f in sorted(p for p in path.rglob("*") if p.is_file() and not p.name.endswith((".tmp", ".ckpt"))):
                h.update(str(f.relative_to(path)).encode() + b"\0" + hashlib.sha256(f.read_bytes()).digest())
        else:
            return "missing"
        return h.hexdigest()

    def forget(self, path: Path) -> None:
        self.cache.pop(path.resolve(), None)


def _resolve(path: str, out: Path) -> Path:
    return out / path[1:] if path.startswith("@") else ROOT / path


def step_key(step: Step, out: Path, hasher: Hasher) -> str:
    """What a step's result depends on: its command, the content of its inputs and of its code."""
    module = importlib.util.find_spec(f"experiments.training.{step.tool}").origin
    parts = {"tool": step.tool, "args": list(step.args),
             "inputs": {i: hasher.of(_resolve(i, out)) for i in step.inputs},
             "code": {str(p): hasher.of(ROOT / p) for p in (Path(module).relative_to(ROOT), *CODE_DIRS)}}
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()


def _stamp(out: Path, step: Step) -> Path:
    return out / STAMPS / f"{step.name}.json"


def _started(out: Path, step: Step) -> Path:
    """Written as a step starts (its key), removed as it ends: a run that finds it resumes the step."""
    return out / STAMPS / f"{step.name}.started"


def read_stamp(out: Path, step: Step) -> dict | None:
    """A finished step's stamp: its key, when and how long, and (since stamps record them) its outputs' hashes."""
    try:
        stamp = json.loads(_stamp(out, step).read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return stamp if isinstance(stamp, dict) else None


INTERMEDIATE = ("@data/", "@ckpt/")  # outputs a run may lack while nothing to run reads them (re-made when one does)


def absent(step: Step, out: Path) -> list[str]:
    """The outputs of a step that are not here."""
    return [o for o in step.outputs if not _resolve(o, out).exists()]


def up_to_date(step: Step, out: Path, key: str) -> bool:
    """Its stamp has this key and each output is here, or is an intermediate one (a dataset, a training's
    weights) absent with its hash recorded in the stamp."""
    stamp = read_stamp(out, step)
    if stamp is None or stamp.get("key") != key:
        return False
    return all(o.startswith(INTERMEDIATE) and o in (stamp.get("outputs") or {}) for o in absent(step, out))


def recorded_outputs(out: Path, steps) -> dict[Path, str]:
    """{output path: the hash its step's stamp recorded} for every stamped step."""
    found = {}
    for step in steps:
        for o, h in ((read_stamp(out, step) or {}).get("outputs") or {}).items():
            found[_resolve(o, out)] = h
    return found


def write_stamp(out: Path, step: Step, key: str, seconds: float, hasher: Hasher) -> dict:
    """Stamp a finished step, with its outputs' hashes (what its consumers' keys read, also once they are gone)."""
    outputs = {}
    for o in step.outputs:
        hasher.forget(_resolve(o, out))
        outputs[o] = hasher.of(_resolve(o, out))
    stamp = {"key": key, "seconds": round(seconds, 1), "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
             "outputs": outputs}
    _stamp(out, step).write_text(json.dumps(stamp) + "\n")
    return stamp


# -- running ---------------------------------------------------------------------------------------


def state(step: Step, out: Path) -> str:
    """A step's state from its files alone (whether its inputs changed since is --list's and a run's business)."""
    if _started(out, step).is_file():
        output = pipeline_parallel.child_log(out, step.name)  # a parallel run's; a run in order writes none
        where = f"; last output: {pipeline_parallel.last_line(output)[:100]}" if output.is_file() else ""
        return f"started, not finished (a run goes on from here){where}"
    done, gone = read_stamp(out, step), absent(step, out)
    try:
        kept = {o for o in done.get("outputs") or {} if o.startswith(INTERMEDIATE)}
        where = ("; outputs not here (re-made when a step that reads them runs)" if gone and set(gone) <= kept else
                 "; outputs gone (it runs again)" if gone else "")
        return f"finished {done['finished']} in {done['seconds'] / 60:.1f} min{where}"
    except (AttributeError, KeyError, TypeError):  # no stamp, or not one
        return "not run"


@contextlib.contextmanager
def step_lock(out: Path, step: Step):
    """Held while a step runs: a second pipeline on the same folder (or a step left running by a killed parallel
    run) would otherwise write the same files and checkpoint at once."""
    path = out / STAMPS / f"{step.name}.lock"
    with path.open("a") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RuntimeError(f"step {step.name} is running in another process (it holds {path}): wait for it or "
                               "stop it, then run again") from None
        yield  # the lock goes with the file's closing, also when the process dies


def run_step(step: Step, out: Path, key: str) -> None:
    """Run one step in this process (its tool's ``main(argv)``), after clearing what it had half written. A
    training step killed under the same key continues from its checkpoint; under another key it starts over."""
    with step_lock(out, step):
        _run_step(step, out, key)


def _run_step(step: Step, out: Path, key: str) -> None:
    started = _started(out, step)
    ckpt = _resolve(step.resume_from, out) if step.resume_from else None
    resume = ckpt is not None and ckpt.is_file() and started.is_file() and started.read_text() == key
    if not resume:
        for path in [_resolve(o, out) for o in step.outputs] + ([ckpt] if ckpt else []):
            if path.is_dir():
                shutil.rmtree(path)
            elif path.exists():
                path.unlink()
    for o in step.outputs:
        _resolve(o, out).parent.mkdir(parents=True, exist_ok=True)
    started.write_text(key)
    argv = step.argv(out) + (["--resume"] if resume else [])
    if resume:
        log.info("%s: continuing from %s", step.name, ckpt)
    result = importlib.import_module(f"experiments.training.{step.tool}").main(argv)
    if step.tool == "export" and result not in (0, None):
        raise RuntimeError(f"step {step.name}: export exited {result}")
    started.unlink()


def plan_remakes(steps, out: Path, hasher: Hasher, only: set[str] | None, force: set[str]) -> set[str]:
    """The finished steps whose outputs are absent (recorded only) and read by a step that will run: they run
    again to re-make them. A step will run if it is not up to date, forced, or after a step that will run."""
    deps = pipeline_parallel.dependencies(steps)
    stale: set[str] = set()
    for step in steps:
        if step.name in force or deps[step.name] & stale or not up_to_date(step, out, step_key(step, out, hasher)):
            stale.add(step.name)
    named, remake = {s.name: s for s in steps}, set()
    for step in reversed(steps):  # a consumer before its producers: a re-made step's own absent inputs too
        if step.name in remake or (step.name in stale and (only is None or step.name in only)):
            remake |= {d for d in deps[step.name] if d not in stale and absent(named[d], out)}
    return remake


def run(graph_: Graph, out: Path, only: set[str] | None = None, force: set[str] = frozenset(), parallel: int = 1,
        quick: bool = False, remake: set[str] | None = None) -> dict:
    """Run every step not up to date, in order in this process (``parallel`` 1) or side by side in child
    processes on ``parallel`` cores (``quick``: the children's graph sizes); returns {step: "ran" | "up to date"}.
    ``remake``: the finished steps to run again for their absent outputs (``None``: planned here,
    :func:`plan_remakes`); their new outputs must hash as their stamps recorded."""
    out.mkdir(parents=True, exist_ok=True)
    (out / STAMPS).mkdir(exist_ok=True)
    hasher, done = Hasher(recorded_outputs(out, graph_.steps)), {}
    if remake is None:
        remake = plan_remakes(graph_.steps, out, Hasher(hasher.recorded), only, force) if hasher.recorded else set()
        if remake:
            log.info("re-making the absent outputs of %d finished steps that steps to run read: %s", len(remake),
                     ", ".join(s.name for s in graph_.steps if s.name in remake))
    steps = [s for s in graph_.steps if only is None or s.name in only or s.name in remake]
    if parallel > 1:
        def fresh(step: Step) -> bool:  # asked once the step's inputs are final
            return step.name not in remake and up_to_date(step, out, step_key(step, out, hasher))
        return pipeline_parallel.run(steps, out, parallel, quick, fresh, force, remake)
    for i, step in enumerate(steps, 1):
        key = step_key(step, out, hasher)
        if step.name not in force | remake and up_to_date(step, out, key):
            log.info("[%d/%d] %s: up to date", i, len(steps), step.name)
            done[step.name] = "up to date"
            continue
        log.info("[%d/%d] %s: python -m experiments.%s %s", i, len(steps), step.name, step.tool,
                 " ".join(step.argv(out)))
        was, t0 = read_stamp(out, step), time.monotonic()
        run_step(step, out, key)
        stamp = write_stamp(out, step, key, time.monotonic() - t0, hasher)
        if step.name in remake:
            _check_remade(step, was, stamp)
        log.info("[%d/%d] %s: done in %.1f min", i, len(steps), step.name, (time.monotonic() - t0) / 60)
        done[step.name] = "ran"
    return done


def _check_remade(step: Step, was: dict | None, now: dict) -> None:
    """A re-made step must make what it made before (same code, same inputs): else the steps after it that were
    up to date are not, and the state's absent files cannot be trusted. Its new stamp is written: a run again
    plans with the new outputs."""
    before = (was or {}).get("outputs") or {}
    differ = [o for o, h in now["outputs"].items() if o in before and before[o] != h]
    if differ:
        raise RuntimeError(f"step {step.name} re-made {', '.join(differ)} with other content than its stamp "
                           "recorded (another machine renders otherwise, or the state came from another folder): "
                           "run again, and the steps that read it run again too")


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m experiments.pipeline", description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=ROOT, help="folder that receives data/, ckpt/, weights/, docs/results/")
    p.add_argument("--quick", action="store_true", help="the same graph at tiny sizes (a smoke test)")
    p.add_argument("--only", default=None, metavar="STEP[,STEP]", help="run only these steps (names: --list)")
    p.add_argument("--force", default=None, metavar="STEP[,STEP]", help="run these steps even if up to date")
    p.add_argument("--list", action="store_true", help="print the steps and their commands, run nothing")
    p.add_argument("--status", action="store_true",
                   help="print each step's state under --out from its stamp (finished when, in how many minutes; "
                        "started; not run), run nothing and hash nothing")
    p.add_argument("--parallel", type=positive_int("--parallel"), default=1, metavar="N",
                   help="cores to fill with steps side by side (each step in its own process; 1: in order, "
                        "in this process)")
    p.add_argument("--remake", default=None, metavar="STEP[,STEP]",
                   help="run these finished steps again to re-make their absent outputs, checked against their "
                        "stamps, and plan nothing else (how a parallel run starts its children; '' re-makes none). "
                        "Left out, the run plans it: the absent outputs a step to run reads are re-made")
    p.add_argument("--pack", type=Path, default=None, metavar="FILE",
                   help="write the run under --out into FILE (a tar: stamps, checkpoints, weights and results, no "
                        "datasets) to go on with elsewhere, run nothing (the pipeline must be stopped)")
    p.add_argument("--unpack", type=Path, default=None, metavar="FILE",
                   help="put a --pack FILE's run back under --out (the folder it was packed from, holding no run), "
                        "run nothing; then the same command as before goes on, re-making the datasets it needs")
    a = p.parse_args(argv)
    names = {s.name for s in graph(QUICK).steps}
    for opt in ("only", "force", "remake"):
        if getattr(a, opt) is None:
            continue
        wanted = {n.strip() for n in getattr(a, opt).split(",") if n.strip()}
        if wanted - names:
            p.error(f"--{opt}: unknown steps {sorted(wanted - names)} (see --list)")
        setattr(a, opt, wanted if wanted or opt == "remake" else None)
    a.force = a.force or set()
    if a.pack and a.unpack:
        p.error("--pack and --unpack: one at a time")
    return a


def main(argv=None) -> dict:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    a = parse_args(argv)
    g = graph(QUICK if a.quick else FULL)
    if a.list:
        for i, s in enumerate(g.steps, 1):
            print(f"{i:2d}. {s.name}: python -m experiments.{s.tool} {' '.join(s.argv(a.out))}")
        return {}
    out = a.out.resolve()
    if a.status:
        for i, s in enumerate(g.steps, 1):
            print(f"{i:2d}. {s.name}: {state(s, out)}")
        return {}
    if a.pack or a.unpack:
        from experiments.training import pipeline_state

        return pipeline_state.pack(g, out, a.pack) if a.pack else pipeline_state.unpack(a.unpack, out)
    return run(g, out, a.only, a.force, a.parallel, a.quick, a.remake)


if __name__ == "__main__":
    sys.exit(0 if main() is not None else 1)
