"""Replay a recording through the experts and fusion: where do new weights or gates decide otherwise?

    python -m experiments.replay_mcap FILE.mcap --model dual[:GATE] [--weights-far W] [--weights-near W]
                                      [--conf C] [--smoothing ma5|kalman|none] [--window N]

Reads the raw channels of a services.recorder file (each key's payloads as
they went over Zenoh), feeds every recorded Frame through the experts' and
fusion's pure cores (:class:`services.expert.node.ExpertCore`,
:class:`services.fusion.core.Fusion`; no Zenoh), the sim's reset Events in
between, and compares each new Target with the one recorded for that frame
(trial and seq): chosen expert, raw and smoothed box, confidence, D_k,
validity. Each frame that differs gets one line; the last line is
``frames=<n> differing=<n>`` (a frame without a recorded Target, or
recorded without a replayed one, differs).

Replayed with the weights, thresholds and gate of the recording, a
lock-step recording is reproduced exactly. A real-time one may differ where
an expert skipped a frame or fusion decided at its deadline: the replay
runs both experts on every frame and never waits.
"""
from __future__ import annotations

import argparse
import logging
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

from tqdm import tqdm

from common.argtypes import number
from common.keys import Keys
from common.messages import Frame, Message, MessageError, Target
from detector.backends import BACKENDS, DEVICES
from experiments.landing import replay
from services.fusion.core import MODES, SMOOTHINGS, Fusion, FusionConfig
from services.fusion.gates import GATES
from recording.channels import message_types
from recording.mcap_file import read_messages, recorded_namespace

log = logging.getLogger("replay_mcap")

COMPARED = ("valid", "expert", "raw_box", "box", "conf", "distances_px")  # the fields of a decision


def recorded(path: Path, keys: Keys) -> Iterator[tuple[str, Message]]:
    """(key, message) of the frames, sim events and Targets, in file (receipt) order; bad payloads skipped."""
    wanted = {key: message_types(keys)[key] for key in (keys.frame, keys.event, keys.target)}
    for _, channel, message in read_messages(path):
        cls = wanted.get(channel.topic)
        if cls is None:
            continue
        try:
            yield channel.topic, cls.decode(message.data, channel.topic)
        except MessageError as e:  # the recorder writes only what decodes: a file from elsewhere
            log.warning("skipped a message: %s", e)


def differences(new: Target | None, old: Target | None) -> list[str]:
    """What differs between the replayed and the recorded decision of one frame."""
    if new is None or old is None:
        return ["no replayed Target" if new is None else "no recorded Target"]
    return [f"{name} {getattr(old, name)} -> {getattr(new, name)}" for name in COMPARED
            if getattr(old, name) != getattr(new, name)]


@dataclass
class Replay:
    """The experts' and fusion's cores fed with recorded frames; ``step`` returns the frames now compared."""

    experts: dict
    fusion: Fusion
    new: dict = field(default_factory=dict)  # (trial, seq) -> replayed Target not yet compared
    old: dict = field(default_factory=dict)  # (trial, seq) -> recorded Target not yet compared
    frames: int = 0
    differing: int = 0

    def __post_init__(self) -> None:
        self.fusion.set_expected(self.experts)

    def step(self, key_kind: str, msg: Message) -> list[tuple[Target, list[str]]]:
        if key_kind == "event":
            self.fusion.on_event(msg)
            return []
        if key_kind == "target":
            self.old[(msg.trial, msg.seq)] = msg
        else:
            for target in self._decide(msg):
                self.new[(target.trial, target.seq)] = target
        return self._compare(set(self.new) & set(self.old))

    def _decide(self, frame: Frame) -> list[Target]:
        out = []
        for core in self.experts.values():
            if not core.admit(frame):
                continue
            try:
                det = core.update(frame)
            except MessageError as e:  # a JPEG that does not decode: the expert service drops it too
                log.warning("frame %d not detected on: %s", frame.seq, e)
                continue
            out += self.fusion.on_detections(det, now_s=frame.t)
        return out

    def _compare(self, ids) -> list[tuple[Target, list[str]]]:
        out = []
        for i in sorted(ids, key=lambda k: (k[0], k[1])):
            new, old = self.new.pop(i, None), self.old.pop(i, None)
            diffs = differences(new, old)
            self.frames += 1
            self.differing += bool(diffs)
            out.append((new or old, diffs))
        return out

    def finish(self) -> list[tuple[Target, list[str]]]:
        """Decide what is pending (the deadline passed: the recording is over) and compare the rest."""
        for target in self.fusion.poll(float("inf")):
            self.new[(target.trial, target.seq)] = target
        return self._compare(set(self.new) | set(self.old))


def parse_model(text: str) -> tuple[str, str]:
    mode, _, gate = text.partition(":")
    gate = gate or "paper"
    if mode not in MODES or gate not in GATES:
        raise argparse.ArgumentTypeError(f"--model: {text!r} is not MODE[:GATE] with MODE in {', '.join(MODES)} "
                                         f"and GATE in {', '.join(GATES)}")
    return mode, gate


def _mcap_file(text: str) -> Path:
    path = Path(text)
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"FILE: no such file {text!r}")
    return path


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m experiments.replay_mcap", description=__doc__.splitlines()[0])
    p.add_argument("file", type=_mcap_file, metavar="FILE", help="an MCAP file written by services.recorder")
    p.add_argument("--model", type=parse_model, default=("dual", "paper"), metavar="MODE[:GATE]",
                   help="fusion mode (dual, near, far) and gate (paper, confidence, tracked); default dual:paper")
    p.add_argument("--weights-far", default="weights/far.pt", help="far expert's weights (default %(default)s)")
    p.add_argument("--weights-near", default="weights/near.pt", help="near expert's weights (default %(default)s)")
    p.add_argument("--conf", type=number("--conf", float, 0.0, 1.0), default=0.5,
                   help="experts' confidence threshold 0..1 (default %(default)s, the services')")
    p.add_argument("--nms-iou", type=number("--nms-iou", float, 0.0, 1.0), default=0.5, help="NMS IoU 0..1")
    p.add_argument("--backend", choices=BACKENDS, default=replay.compose_backend(),
                   help="the experts' inference backend (default %(default)s: compose.yaml's, at its "
                        "EXPERT_PRECISION, which flew the recordings; another backend runs f32, whose boxes differ "
                        "from bf16's by up to a few tenths of a px)")
    p.add_argument("--device", choices=DEVICES, default="cpu",
                   help="where the experts run (default cpu; cuda is refused in one line on a machine without it)")
    p.add_argument("--smoothing", choices=SMOOTHINGS, default="ma5", help="fusion's smoothing (default ma5)")
    p.add_argument("--window", type=number("--window", int, 1), default=5, help="moving-average length, frames, >= 1")
    p.add_argument("--namespace", default=None, help="the recorded namespace (default: the file's first)")
    return p.parse_args(argv)


def load_experts(mode: str, a: argparse.Namespace) -> dict:
    """Each expert's core, loaded as its service loads it, with this replay's options."""
    weights = {"far": a.weights_far, "near": a.weights_near}
    return replay.load_experts(mode, weights, a.backend, a.conf, a.nms_iou, a.device)


def main(a: argparse.Namespace) -> int:
    mode, gate = a.model
    keys = Keys(a.namespace or recorded_namespace(a.file))
    kinds = {keys.frame: "frame", keys.event: "event", keys.target: "target"}
    replay = Replay(load_experts(mode, a), Fusion(FusionConfig(mode=mode, gate=gate, smoothing=a.smoothing,
                                                              window=a.window)))
    compared = []
    for key, msg in tqdm(recorded(a.file, keys), desc="replay", unit="msg", disable=None):
        compared += replay.step(kinds[key], msg)
    compared += replay.finish()
    for target, diffs in compared:
        if diffs:
            print(f"trial {target.trial!r} seq {target.seq} t={target.t:.2f} s: " + "; ".join(diffs))
    print(f"frames={replay.frames} differing={replay.differing}")
    return 0


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    sys.exit(main(parse_args()))
