"""experiments.landing.replay_mcap on a recording made here (no processes, stand-in detectors).

A recording of what fusion decided with the paper's gate, written by the
recorder's core, replays to ``differing=0`` with that gate and reports the
frames where the confidence gate picks the other expert. The end-to-end
case (real services, real weights) is in test_recorder_landing.
"""
from __future__ import annotations

import time

import numpy as np
import pytest

from common.keys import Keys
from common.messages import Event, Frame
from experiments.landing.replay_mcap import Replay, differences, load_experts, parse_args, recorded
from services.expert.node import ExpertCore
from services.fusion.core import Fusion, FusionConfig
from services.recorder.core import RecorderCore
from recording.mcap_file import McapSink

KEYS = Keys("replay/test")
N = 12


class Scripted:
    """A detector whose boxes depend on the frame's first pixel (the frame's seq)."""

    input_size = 64

    def __init__(self, expert: str):
        self.expert = expert

    def detect(self, img, with_sigma=False, window=None):
        k = int(img[0, 0, 0])
        if self.expert == "far":  # off centre but confident
            return np.array([[20.0 + k, 20.0, 8.0, 8.0, 0.95]])
        return np.array([[32.0, 30.0 + k % 3, 10.0, 10.0, 0.6]]) if k % 4 else np.zeros((0, 5))


def experts() -> dict[str, ExpertCore]:
    return {e: ExpertCore(e, Scripted(e)) for e in ("far", "near")}


def frame(k: int) -> Frame:
    img = np.full((64, 64, 3), k, np.uint8)
    return Frame.from_image(img, seq=k, t=k / 10, trial="r", fx=32.0, fy=32.0, cx=32.0, cy=32.0)


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """An MCAP of N frames and the Targets the paper's gate decided on them."""
    path = tmp_path_factory.mktemp("replay") / "scripted.mcap"
    core, sink = RecorderCore(KEYS), McapSink(path)
    cores, fusion = experts(), Fusion(FusionConfig(width=64, height=64))
    messages = [(KEYS.event, Event(kind="reset", trial="r", source="sim"))]
    for k in range(N):
        f = frame(k)
        messages.append((KEYS.frame, f))
        for c in cores.values():
            messages += [(KEYS.target, t) for t in fusion.on_detections(c.update(f), now_s=f.t)]
    for key, msg in messages:
        for w in core.record(key, msg.encode(), time.time_ns()):
            sink.write(w)
    sink.close()
    return path


def replay(path, gate: str) -> tuple[Replay, dict[int, list[str]]]:
    r = Replay(experts(), Fusion(FusionConfig(gate=gate, width=64, height=64)))
    kinds = {KEYS.frame: "frame", KEYS.event: "event", KEYS.target: "target"}
    compared = [c for key, msg in recorded(path, KEYS) for c in r.step(kinds[key], msg)] + r.finish()
    diffs = {t.seq: d for t, d in compared}
    assert len(diffs) == len(compared) == r.frames
    return r, diffs


def test_the_same_gate_reproduces_every_recorded_target(recording):
    r, _ = replay(recording, "paper")
    assert (r.frames, r.differing) == (N, 0)


def test_another_gate_is_reported_where_it_decides_otherwise(recording):
    r, diffs = replay(recording, "confidence")  # always the confident far box; the paper's gate takes near when it can
    switched = {k for k, d in diffs.items() if any(x.startswith("expert near -> far") for x in d)}
    assert switched == {k for k in range(N) if k % 4}
    assert r.frames == N and r.differing == N - 1  # from seq 1 on the smoothed box differs too (the window)


def test_a_missing_decision_differs():
    assert differences(None, object()) == ["no replayed Target"]


@pytest.mark.parametrize("argv,phrase", [(["--model", "both"], "--model"), (["--model", "dual:best"], "--model"),
                                         (["--conf", "2"], "--conf"), (["--window", "0"], "--window")])
def test_bad_values_are_one_line_errors(recording, capsys, argv, phrase):
    with pytest.raises(SystemExit) as e:
        parse_args([str(recording), *argv])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert e.value.code == 2 and phrase in err, err


def test_a_missing_file_is_named(capsys):
    with pytest.raises(SystemExit):
        parse_args(["/nonexistent.mcap"])
    assert "no such file" in capsys.readouterr().err


def test_the_default_options_load_the_shipped_experts_as_their_services_do(recording):
    # every option services.expert.node.load_detector reads must come from replay's parser (CI once failed on one)
    cores = load_experts("near", parse_args([str(recording), "--model", "near"]))
    assert list(cores) == ["near"] and cores["near"].detector.input_size == 512
