"""Train the ``learned`` gate (services/fusion/learned.py) on recorded flights over validation cities.

    python -m experiments.train_gate --flights DIR [DIR ...] [--out weights/gate.json] [--l2 1.0] [--min-p 0.5]
        [--hidden H]

Each DIR is the output of ``python -m experiments.trials`` flown with
``--scene-seeds`` inside the validation scenes (200000..299999, never a
benchmark's city); its ``diagnosis/*.json`` hold, per frame, the pad's true
box and every expert's boxes with confidence, sigma and calibrated
confidence. Every box is a sample, labelled 1 when its centre lies inside
the true box. The previous pick in the features is, in training, the flown
gate's previous pick (mistakes included); the held-out check runs the gate
frame by frame on its own picks, as fusion does.

A quarter of the trials (every fourth, by name) are held out: on their frames
with the pad in view it reports how often the learned gate, the flown gate
(the paper's, as recorded) and the oracle (any box on the pad) picked a box on
the pad, and how often the learned and the flown gate picked a box where none
was on the pad. The model is then refitted on every trial and written with those numbers
and this command. Ends with one line ``learned_hit=<x> flown_hit=<y> oracle_hit=<z> false_picks=<w>``.
"""
from __future__ import annotations

import argparse
import json
import logging
import shlex
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from common.argtypes import non_negative, non_negative_int, unit_interval
from experiments.landing.diagnosis import on_box
from services.fusion.learned import GateModel, features, fit

log = logging.getLogger("train_gate")

FRAME = 448.0  # the camera frame side the flights were recorded with, px
HOLD_EVERY = 4  # every fourth trial is held out


def load_flights(dirs: list[Path]) -> list[dict]:
    """Every recorded trial's per-frame records, by trial name, in name order."""
    trials = []
    for d in dirs:
        files = sorted((d / "diagnosis").glob("*.json"))
        if not files:
            raise SystemExit(f"train_gate: --flights {d}: no diagnosis/*.json (fly it with python -m "
                             "experiments.trials first)")
        for f in files:
            diag = json.loads(f.read_text())
            trials.append({"name": f"{d.name}/{f.stem}", "experts": diag["experts"], "frames": diag["per_frame"]})
    return trials


def _boxes(trial: dict, rec: list) -> dict[str, list]:
    return dict(zip(trial["experts"], rec[4:]))


def samples(trials: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """Every box's features and label; the previous pick is the flown gate's (its raw box of the frame before)."""
    xs, ys = [], []
    for trial in trials:
        prev = None
        for rec in trial["frames"]:
            truth = rec[1]
            rows, x = features(_boxes(trial, rec), prev, FRAME, FRAME)
            xs.append(x)
            ys.extend(on_box(r, truth) for _, r in rows)
            prev = rec[3] or None
    return np.vstack(xs) if xs else np.zeros((0, 0)), np.asarray(ys, dtype=bool)


def evaluate(model: GateModel, trials: list[dict]) -> dict:
    """Frame by frame on its own picks: the shares of frames with the pad in view where each gate's box is on
    the pad, and each gate's picks of a box not on the pad when no box was."""
    n = learned = flown = oracle = false = flown_false = none_on_pad = 0
    for trial in trials:
        prev = None
        for rec in trial["frames"]:
            truth, chosen, boxes = rec[1], rec[3], _boxes(trial, rec)
            pick = model.pick(boxes, prev, FRAME, FRAME)
            prev = pick[1] if pick else None
            any_on = bool(truth) and any(on_box(b, truth) for bs in boxes.values() for b in bs)
            if truth:
                n += 1
                learned += bool(pick) and on_box(pick[1], truth)
                flown += on_box(chosen, truth)
                oracle += any_on
            if not any_on:
                none_on_pad += 1
                false += pick is not None
                flown_false += bool(chosen)
    share = (lambda k: round(k / n, 4) if n else None)
    return {"frames_pad_in_view": n, "learned_hit": share(learned), "flown_hit": share(flown),
            "oracle_hit": share(oracle), "frames_without_pad_box": none_on_pad,
            "false_picks": round(false / none_on_pad, 4) if none_on_pad else None,
            "flown_false_picks": round(flown_false / none_on_pad, 4) if none_on_pad else None}


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m experiments.train_gate", description=__doc__.splitlines()[0])
    p.add_argument("--flights", type=Path, nargs="+", required=True, help="experiments.trials output dirs")
    p.add_argument("--out", type=Path, default=Path("weights/gate.json"))
    p.add_argument("--l2", type=non_negative("--l2"), default=1.0, help="L2 penalty on the coefficients")
    p.add_argument("--min-p", type=unit_interval("--min-p"), default=0.5,
                   help="the gate picks no box below this probability of being the pad")
    p.add_argument("--hidden", type=non_negative_int("--hidden"), default=0, metavar="H",
                   help="tanh units of a hidden layer (0: a logistic regression)")
    return p.parse_args(argv)


def main(argv=None) -> dict:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    a = parse_args(argv)
    trials = load_flights(a.flights)
    held = [t for i, t in enumerate(trials) if i % HOLD_EVERY == HOLD_EVERY - 1]
    train = [t for t in trials if t not in held] or trials
    x, y = samples(train)
    if len(y) == 0 or y.all() or not y.any():
        raise SystemExit(f"train_gate: {len(y)} boxes, {int(y.sum())} on the pad: need both kinds to learn from")
    probe = fit(x, y, a.l2, a.hidden)
    metrics = evaluate(replace(probe, min_p=a.min_p), held or train)
    x_all, y_all = samples(trials)
    final = fit(x_all, y_all, a.l2, a.hidden)
    info = {"command": "python -m experiments.train_gate " + shlex.join(argv if argv is not None else sys.argv[1:]),
            "flights": [str(d) for d in a.flights], "trials": len(trials), "held_out_trials": len(held),
            "boxes": int(len(y_all)), "boxes_on_pad": int(y_all.sum()), "held_out": metrics}
    model = replace(final, min_p=a.min_p, info=info)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = a.out.with_name(a.out.name + ".tmp")
    tmp.write_text(model.to_json())
    tmp.replace(a.out)
    log.info("%s: %d trials, %d boxes (%d on the pad); held out: %s", a.out, len(trials), len(y_all),
             int(y_all.sum()), metrics)
    print(f"learned_hit={metrics['learned_hit']} flown_hit={metrics['flown_hit']} oracle_hit={metrics['oracle_hit']} "
          f"false_picks={metrics['false_picks']}")
    return info


if __name__ == "__main__":
    main()
