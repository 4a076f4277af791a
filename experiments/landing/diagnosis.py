"""Why a landing went wrong: each frame's ground truth (the sim's :class:`common.messages.Truth`)
against the experts' boxes and the gate's choice.

Each frame with a Truth gets one verdict letter:

| letter | verdict | meaning |
|---|---|---|
| ``o`` | out_of_view | the pad is not in the frame |
| ``h`` | hit | the gate's box lies on the pad (its centre inside the pad's box) |
| ``w`` | wrong_pick | an expert had a box on the pad, the gate chose another one (or none) |
| ``m`` | miss | no expert had a box on the pad |

``on_twin`` counts the frames whose chosen box lies on the twin pad.

Against the oracle (of every box of every expert, the one nearest the true pad
centre: the upper bound of any gate), on the frames with the pad in view and a
box from some expert: ``gate.agreement`` is the share where the gate chose the
oracle box's expert, ``gate.regret_px`` the mean of the chosen box's centre
error minus the oracle box's (px, >= 0; frames where the gate chose a box).
``per_frame`` keeps what a learned gate trains on: ``[seq, truth box, chosen
expert, chosen raw box, the boxes of each of ``experts``]`` (``[u, v, w, h]``; an
expert's boxes ``[u, v, w, h, conf, sigma_px, conf_cal]`` (:func:`box_rows`), its first ``BOXES_KEPT`` by
confidence).

A failed
trial's cause (:func:`cause`) is read from those counts:

1. the pad never in view: ``start``;
2. a touchdown on the twin pad, or a tracking that failed (hits under
   ``TRACKED_SHARE`` of the frames with the pad in view): ``gate`` when the
   wrong picks outnumber the misses, else ``detector``;
3. otherwise the pad was tracked and the vehicle still failed: ``latency``
   when the trial had camera latency or ran in real time, else ``controller``
   (the controller or its authority against the wind).
"""
from __future__ import annotations

import math
from typing import Mapping, Sequence

VERDICTS = {"o": "out_of_view", "h": "hit", "w": "wrong_pick", "m": "miss"}
CAUSES = {"start": "the pad never in view", "detector": "detector miss", "gate": "gate picked the wrong box",
          "controller": "controller or wind authority", "latency": "latency (tracked, but too late)"}
BOXES_KEPT = 5  # boxes per expert and frame kept in per_frame, highest confidence first
TRACKED_SHARE = 0.8  # hits among the frames with the pad in view above which the vision side is not to blame


def box_rows(det) -> list[list[float]]:
    """A Detections' boxes as ``[u, v, w, h, conf, sigma_px, conf_cal]`` (sigma 0 and conf_cal -1 where the
    expert sent none): what a learned gate sees of each box."""
    n = len(det.boxes)
    sig, cal = det.sigma_px or [0.0] * n, det.conf_cal or [-1.0] * n
    return [[*b, s, p] for b, s, p in zip(det.boxes, sig, cal)]


def on_box(box: Sequence[float], truth: Sequence[float]) -> bool:
    """Whether ``box``'s centre lies inside the ``truth`` box (both ``[u, v, w, h]``, px)."""
    if len(box) < 4 or len(truth) < 4:
        return False
    return abs(box[0] - truth[0]) <= truth[2] / 2 and abs(box[1] - truth[1]) <= truth[3] / 2


def verdict(pad_box: Sequence[float], boxes: Mapping[str, Sequence[Sequence[float]]], chosen: Sequence[float]) -> str:
    """One frame's letter (module docstring): ``boxes`` per expert, ``chosen`` the gate's raw box (or empty)."""
    if not pad_box:
        return "o"
    if on_box(chosen, pad_box):
        return "h"
    return "w" if any(on_box(b, pad_box) for bs in boxes.values() for b in bs) else "m"


def centre_error(box: Sequence[float], truth: Sequence[float]) -> float:
    """Distance between the centres of ``box`` and ``truth``, px."""
    return math.hypot(box[0] - truth[0], box[1] - truth[1])


def oracle(pad_box: Sequence[float], boxes: Mapping[str, Sequence[Sequence[float]]]) -> tuple[str, list] | None:
    """Of every expert's boxes, (expert, box) of the one nearest the pad's centre (None: no box, or the pad
    out of view). Ties go to the expert first in name order."""
    every = [(centre_error(b, pad_box), e, list(b)) for e in sorted(boxes) for b in boxes[e]] if pad_box else []
    if not every:
        return None
    _, e, b = min(every, key=lambda x: x[0])
    return e, b


def gate_metrics(per_frame: Sequence[Sequence], experts: Sequence[str]) -> dict:
    """``{"frames", "agreement", "regret_px"}`` of the ``per_frame`` records (module docstring)."""
    agree, regrets, n = 0, [], 0
    for _, truth, chosen, chosen_box, *boxes in per_frame:
        pick = oracle(truth, dict(zip(experts, boxes)))
        if pick is None:
            continue
        n += 1
        agree += chosen == pick[0]
        if chosen_box:
            regrets.append(centre_error(chosen_box, truth) - centre_error(pick[1], truth))
    return {"frames": n, "agreement": round(agree / n, 4) if n else None,
            "regret_px": round(sum(regrets) / len(regrets), 3) if regrets else None}


def summarize(letters: str, on_twin: int, per_frame: Sequence[Sequence] = (), experts: Sequence[str] = ()) -> dict:
    """A trial's diagnosis: the frames' letters, their counts and the gate against the oracle."""
    counts = {name: letters.count(letter) for letter, name in VERDICTS.items()}
    return {"frames": letters, **counts, "on_twin": on_twin, "gate": gate_metrics(per_frame, experts),
            "experts": list(experts), "per_frame": [list(r) for r in per_frame]}


def cause(outcome: str, diag: Mapping, latency: bool = False) -> str:
    """The key in :data:`CAUSES` of a failed trial (rules in the module docstring)."""
    seen = diag.get("hit", 0) + diag.get("wrong_pick", 0) + diag.get("miss", 0)
    if seen == 0:
        return "start"
    if outcome == "decoy_landing" or diag.get("hit", 0) < TRACKED_SHARE * seen:
        return "gate" if diag.get("wrong_pick", 0) > diag.get("miss", 0) else "detector"
    return "latency" if latency else "controller"
