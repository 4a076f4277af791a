"""Fuzz every subscription of every service: real processes on a real router.

Each service runs once for the module (the experts load torch), each test in
its own namespace. A test feeds every subscription of its service
``N_FUZZ`` messages through a BLOCK publisher (so all are delivered): about
a quarter random bytes of random length, the rest valid encodings of that
key's message type mutated (bytes flipped, truncated, fields removed or of
the wrong type, NaN/inf, huge ints, extreme floats, extra fields, nested
garbage, other seqs and trials, and faults of the type: wrong frame sizes and
corrupt JPEGs, bad box rows, unknown kinds). Payloads are generated before
publishing, from one seeded numpy Generator. Then it checks that

- the process is alive, logged no traceback, and everything it published
  meanwhile still decodes (no NaN or inf leaked into a Target or a command);
- valid traffic is still answered correctly (a Frame -> Detections of its
  seq; Detections -> a Target with the right box; a Target -> the command of
  its seq, and only once; a reset -> ok, a command -> the next state);
- the drop counts of the service's exit summary (logged at SIGTERM) equal
  what the payloads should give: each key's count of payloads that do not
  decode or are impossible (an expert keeps only the newest frame, so there
  frames processed + overwritten unseen + dropped + skipped = frames sent).

The sim's reset queryable gets ``N_BAD_RESETS`` bad queries (each is a round
trip), every one refused with a reply. Regressions of what the fuzzer found
(pure, no processes) are at the end.
"""
from __future__ import annotations

import math
import os
import re
import subprocess
import sys
import time
import typing
from dataclasses import dataclass, fields

import msgpack
import numpy as np
import pytest
import zenoh

from common.keys import Keys
from common.messages import (EVENT_KINDS, Detections, Event, Frame, Message, MessageError, ResetReply, ResetRequest,
                             PadPrior, Schedule, Target, Truth, VehicleState, VelocityCommand)
from services.controller.core import Controller
from services.fusion.__main__ import impossible_box
from services.sim.__main__ import impossible_command
from services.sim.core import MAX_WIND_MPS, check_wind
from tests import conftest
from tests.conftest import ROOT, spawn, stop_process

N_FUZZ = 100_000  # messages per subscription
N_BAD_RESETS = 2_000  # bad queries to the sim's reset queryable
N_PACED_FRAMES = 3_000  # faulty frames sent again to the experts, paced so that most are looked at
PACE_S = 0.001  # between paced frames, s
SEED = 20240611
READY_S = 120.0  # start-up of a service (the experts: torch and weights) on two busy cores
ANSWER_S = 60.0  # a service works through its backlog of fuzz, then answers
QUIET_S = 1.0  # how long "no second answer" is watched for
SIM_SEED = 10  # the sim's scene (circle_h pad on a 10.7 m roof, as in test_sim_service)
FRAME_KINDS = ("rgb8", "jpeg")
TRIAL = "fuzz"  # trial of the valid messages that are mutated
TRIALS = (TRIAL, TRIAL, TRIAL, "fuzz-2", "", "ü" * 40)  # what a mutated trial becomes (mostly the same)

NS = {name: f"fuzz/{name}" for name in ("sim", "experts", "fusion", "controller")}
KEYS = {name: Keys(ns) for name, ns in NS.items()}
BLOCK = zenoh.CongestionControl.BLOCK
CATCH_UP_EVERY = 10_000  # messages between waits for a fuzzed service to drain its backlog (see flood)


# -- payloads -------------------------------------------------------------------------

WRONG = (None, True, False, 0, -1, 1.5, "", "text", b"\x00\xff", [], [1, "a", None], {}, {"k": [None]},
         2**64 - 1, -2**63)
NON_FINITE = (math.nan, math.inf, -math.inf)
EXTREME = (1e308, -1e308, 1.7976931348623157e308, 5e-324, -5e-324, 1e-300, 1e300, 0.0, -0.0, 2.0**63, -1e5)
HUGE_INTS = (2**63, 2**64 - 1, 2**63 - 1, -2**63, 2**53 + 1, -1)
VERSIONS = (0, 2, -1, 99, "1", 1.0, None, True, 2**40)


def _hints(cls) -> dict[str, typing.Any]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in fields(cls)}


class Draws:
    """Numbers from one seeded Generator, drawn in bulk (per-call draws would dominate the time)."""

    def __init__(self, rng: np.random.Generator, n: int = 1 << 20):
        self.rng = rng
        self._n = n
        self._it = iter(())
        self.blob = rng.bytes(1 << 23)  # random payloads are slices of this

    def u(self) -> float:
        try:
            return next(self._it)
        except StopIteration:
            self._it = iter(self.rng.random(self._n).tolist())
            return next(self._it)

    def i(self, n: int) -> int:
        return int(self.u() * n)

    def pick(self, seq):
        return seq[self.i(len(seq))]

    def bytes(self, n: int) -> bytes:
        at = self.i(len(self.blob) - n)
        return self.blob[at:at + n]


class Mutator:
    """Valid messages of one type and the ways to break them."""

    def __init__(self, cls: type[Message], bases: list[Message], special=None, random_share: float = 0.25):
        self.cls = cls
        self.hints = _hints(cls)
        self.bases = [msgpack.unpackb(m.encode(), raw=False) for m in bases]
        self.special = special  # (d, draws) -> None, faults of this type
        self.random_share = random_share
        self.ops = [self._drop, self._wrong_type, self._non_finite, self._extreme, self._huge_int, self._extra,
                    self._nested, self._version, self._seq_trial, self._seq_trial, self._not_a_map]
        if special is not None:
            self.ops += [self._special] * 4

    # each op changes the map d in place (or returns a replacement)
    def _field(self, d, r: Draws, *types):
        names = [k for k in d if not types or self.hints.get(k) in types]
        return r.pick(names) if names else None

    def _drop(self, d, r):
        if d:
            del d[r.pick(list(d))]

    def _wrong_type(self, d, r):
        d[r.pick(list(d) or ["v"])] = r.pick(WRONG)

    def _numbers_field(self, d, r, values):
        name = self._field(d, r, float, list[float], list[list[float]], dict[str, float])
        if name is None:
            return
        value = d[name]
        if isinstance(value, list) and value and isinstance(value[0], list):
            rows = [list(row) for row in value]
            row = rows[r.i(len(rows))]
            if row:
                row[r.i(len(row))] = r.pick(values)
            d[name] = rows
        elif isinstance(value, list):
            d[name] = [r.pick(values) for _ in value] or [r.pick(values)]
        elif isinstance(value, dict):
            d[name] = {k: r.pick(values) for k in value} or {"far": r.pick(values)}
        else:
            d[name] = r.pick(values)

    def _non_finite(self, d, r):
        self._numbers_field(d, r, NON_FINITE)

    def _extreme(self, d, r):  # valid numbers, hostile to arithmetic
        for _ in range(1 + r.i(3)):
            self._numbers_field(d, r, EXTREME)

    def _huge_int(self, d, r):
        d[self._field(d, r, int) or "seq"] = r.pick(HUGE_INTS)

    def _extra(self, d, r):
        for _ in range(1 + r.i(5)):
            d[r.pick(("x" * r.i(50), "extra", "ν", "seq2"))] = r.pick(WRONG)

    def _nested(self, d, r):
        value = r.pick(WRONG)
        for _ in range(1 + r.i(60)):
            value = [value] if r.u() < 0.5 else {"n": value}
        d[r.pick(list(d) or ["v"])] = value

    def _version(self, d, r):
        d["v"] = r.pick(VERSIONS)

    def _seq_trial(self, d, r):  # mostly valid: exercises stale, duplicate and new-trial handling
        d["seq"] = r.pick((0, 1, 2, 3, d.get("seq", 0), 10 ** r.i(19), -1 - r.i(5)))
        d["trial"] = r.pick(TRIALS)

    def _not_a_map(self, d, r):
        return r.pick(([1, 2, 3], list(d.values()), 7, "map", None, b"\x80"))

    def _special(self, d, r):
        self.special(d, r)

    def payload(self, r: Draws) -> bytes:
        if r.u() < self.random_share:
            n = min(int(2 ** (r.u() * 13)), 1 << 16) - 1  # 0 .. 8 KiB, log-uniform
            head = bytes([r.pick((0x80, 0x81, 0x85, 0x8F, 0xDE, 0xDF, 0x93, 0xC4, 0xD9, 0xFF))]) if r.u() < 0.3 else b""
            return head + r.bytes(n)
        d = dict(r.pick(self.bases))
        for _ in range(1 + r.i(3)):
            replaced = r.pick(self.ops)(d, r)
            if replaced is not None:
                d = replaced
                break
        try:
            p = msgpack.packb(d, use_bin_type=True)
        except (OverflowError, ValueError, TypeError):
            return r.bytes(1 + r.i(64))
        x = r.u()
        if x < 0.10:  # flip bytes
            b = bytearray(p)
            for _ in range(1 + r.i(8)):
                b[r.i(len(b))] ^= 1 + r.i(255)
            return bytes(b)
        if x < 0.16:
            return p[:r.i(len(p))]
        if x < 0.19:
            return p + r.bytes(1 + r.i(32))
        return p

    def payloads(self, n: int, r: Draws) -> list[bytes]:
        return [self.payload(r) for _ in range(n)]


def decodes(cls: type[Message], payload: bytes) -> Message | None:
    try:
        return cls.decode(payload, "fuzz")
    except MessageError:
        return None


def decode_error(cls: type[Message], payload: bytes) -> str | None:
    try:
        cls.decode(payload, "fuzz")
    except MessageError as e:
        return e.reason
    return None


# -- valid messages per type and their faults ---------------------------------------------

def _img(h: int, w: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def frame_bases() -> list[Frame]:
    out = []
    for i, (h, w) in enumerate(((8, 8), (16, 16), (32, 32), (24, 40), (48, 64))):
        for enc in FRAME_KINDS:
            out.append(Frame.from_image(_img(h, w, i), encoding=enc, seq=i, t=0.1 * i, trial=TRIAL))
    return out


_FULL_FRAME = Frame.from_image(_img(448, 448, 99), seq=7, trial=TRIAL)


def frame_faults(d, r: Draws) -> None:
    k = r.i(9)
    data = d.get("data") if isinstance(d.get("data"), bytes) else b""
    if k == 0:  # wrong size
        width = d.get("width") if type(d.get("width")) is int else 8
        d[r.pick(("width", "height"))] = r.pick((0, -1, 1, 4097, 65535, width + 1))
    elif k == 1:
        d["data"] = data[:r.i(len(data) + 1)] if r.u() < 0.5 else data + r.bytes(1 + r.i(300))
    elif k == 2:
        d["encoding"] = r.pick(("png", "RGB8", "", "jpeg", "rgb8", "bgr8"))
    elif k in (3, 4) and d.get("encoding") == "jpeg":  # corrupt JPEG
        b = bytearray(data)
        for _ in range(1 + r.i(20)):
            if b:
                b[r.i(len(b))] ^= 1 + r.i(255)
        d["data"] = bytes(b)
    elif k == 5 and d.get("encoding") == "jpeg":  # truncated JPEG, or only its header
        d["data"] = data[:r.i(len(data))]
    elif k == 6 and d.get("encoding") == "jpeg":  # a header claiming another size (up to a decompression bomb)
        b = bytearray(data)
        at = b.find(b"\xff\xc0")
        if at >= 0:
            b[at + 5:at + 9] = int(1 + r.i(65535)).to_bytes(2, "big") + int(1 + r.i(65535)).to_bytes(2, "big")
        d["data"] = bytes(b)
    elif k == 7:
        d[r.pick(("fx", "fy"))] = r.pick((0.0, -224.0, 1e-320))
    elif r.u() < 0.005:  # now and then a full-size frame, also with a wrong stated size
        d.update(msgpack.unpackb(_FULL_FRAME.encode(), raw=False))
        if r.u() < 0.5:
            d["height"] = 447


def detections_bases(expert: str) -> list[Detections]:
    return [Detections(seq=s, t=0.1 * s, trial=TRIAL, expert=expert, inference_ms=20.0, input_size=512,
                       boxes=[[224.0 + 3 * s, 200.0, 40.0, 38.0, 0.9], [50.0, 60.0, 10.0, 10.0, 0.3]][: s % 3])
            for s in range(6)]


def detections_faults(d, r: Draws) -> None:
    k = r.i(7)
    row = [224.0, 224.0, 40.0, 40.0, 0.9]
    if k == 0:
        d["boxes"] = [row[:r.i(7)] + [1.0] * (r.i(7) > 5)]
    elif k == 1:
        d["boxes"] = [row] * (301 if r.u() < 0.5 else 300)
    elif k == 2:
        d["boxes"] = [[224.0, 224.0, r.pick((-1.0, 40.0)), 40.0, r.pick((1.5, -0.1, 0.5))]]
    elif k == 3:
        d["expert"] = r.pick(("far", "near", "mid", "", "FAR"))
    elif k == 4:
        d["boxes"] = [r.pick((1, "row", None, {"u": 1}, [None] * 5))]
    else:  # valid, impossible geometry
        d["boxes"] = [[r.pick(EXTREME) if r.u() < 0.5 else x for x in row[:4]] + [1.0]]


def target_bases() -> list[Target]:
    box = [224.0, 230.0, 60.0, 60.0]
    return [Target(seq=s, t=0.1 * s, trial=TRIAL, expert="far", raw_box=box, box=box, conf=0.8, valid=True,
                   distances_px={"far": 6.0})
            for s in range(4)] + [Target(seq=4, t=0.4, trial=TRIAL)]


def target_faults(d, r: Draws) -> None:
    k = r.i(5)
    if k == 0:
        d["box"] = [224.0] * r.pick((0, 1, 3, 5))
    elif k == 1:
        d["valid"], d["box"] = True, []
    elif k == 2:
        d[r.pick(("width", "height"))] = r.pick((0, -448, 2**63 - 1))
    elif k == 3:
        d["distances_px"] = r.pick(({1: 2.0}, {"far": "x"}, {"far": math.nan}, [1.0]))
    else:
        d["box"] = [r.pick(EXTREME) if r.u() < 0.5 else x for x in (224.0, 224.0, 40.0, 40.0)]
        d["valid"] = True


def event_bases() -> list[Event]:
    return [Event(kind=k, seq=s, trial=TRIAL, source="sim") for s, k in enumerate(EVENT_KINDS)]


def event_faults(d, r: Draws) -> None:
    d["kind"] = r.pick(("reset", "landed", "", "RESET", "touchdown"))


def state_bases() -> list[VehicleState]:
    return [VehicleState(seq=s, t=0.1 * s, trial=TRIAL, x=-80.0, y=75.0, z=30.0 - s, agl=20.0 - s,
                         on_ground=s == 4) for s in range(5)]


def state_faults(d, r: Draws) -> None:
    d[r.pick(("roll", "pitch", "agl", "on_ground"))] = r.pick((1e308, -1e308, 0, 1, "yes"))


def truth_bases() -> list[Truth]:
    return [Truth(seq=s, t=0.1 * s, trial=TRIAL, pad_box=[224.0, 224.0, 40.0 + s, 40.0 + s],
                  twin_box=[] if s % 2 else [100.0, 80.0, 20.0, 20.0]) for s in range(4)]


def truth_faults(d, r: Draws) -> None:
    d[r.pick(("pad_box", "twin_box"))] = r.pick(([1.0, 2.0], [1e308, 0, 0, 0, 0], "box", [None] * 4))


def prior_bases() -> list[PadPrior]:
    return [PadPrior(trial=TRIAL, x=-80.0 + s, y=75.0, z=20.0, sigma_m=5.0) for s in range(3)]


def prior_faults(d, r: Draws) -> None:
    d[r.pick(("x", "z", "sigma_m"))] = r.pick((1e308, -1.0, 0.0, float("nan"), "here"))


def schedule_bases() -> list[Schedule]:
    return [Schedule(seq=s, t=0.1 * s, trial=TRIAL, run=[["far"], ["near"], ["far", "near"]][s % 3],
                     window=[224.0 + s, 200.0] if s % 2 else []) for s in range(3)]


def schedule_faults(d, r: Draws) -> None:
    field = r.pick(("run", "probe_every", "window"))
    if field == "window":
        d["window"] = r.pick(([1.0], [float("nan"), 2.0], [1e9, 0.0], "centre", [1.0, 2.0, 3.0]))
    else:
        d[field] = r.pick((["mid"], ["far", "far"], 0, -5, "far", [1], 10**9))


def command_bases() -> list[VelocityCommand]:
    return [VelocityCommand(seq=s, t=0.1 * s, trial=TRIAL, vx=0.5, vy=-0.3, vz=-1.0, phase="descend")
            for s in range(6)]


def command_faults(d, r: Draws) -> None:
    d[r.pick(("vx", "vy", "vz", "yaw_rate"))] = r.pick((1e308, -1e308, 1e5, 101.0, 12.0, -8.0))


def reset_bases() -> list[ResetRequest]:
    return [ResetRequest(trial="fuzz-reset", scene_seed=SIM_SEED, z=40.0)]


def reset_faults(d, r: Draws) -> None:
    name, value = r.pick((("mode", "warp"), ("weather", "fog"), ("z", -1.0), ("z", 0.0), ("camera_hz", 0.1),
                          ("camera_hz", 1e308), ("time_limit_s", 0.0), ("wind_mps", -1.0), ("gust_mps", -0.5),
                          ("x", 1e308), ("yaw", 1e6), ("scene_seed", -1), ("scene_seed", 2**40), ("trial", "")))
    d[name] = value


# Decodable resets that must still be refused (the sim core or the shell says why).
HOSTILE_RESETS = [ResetRequest(**({"trial": "fuzz-reset", "scene_seed": SIM_SEED} | kw)) for kw in (
    {"wind_mps": 1e308}, {"gust_mps": 1e308}, {"wind_mps": MAX_WIND_MPS + 1}, {"x": 1e308}, {"helipad_x": -1e6},
    {"z": 5.0, "x": -80.0, "y": 75.0}, {"scene_seed": 2**33}, {"trial": ""})]


# -- the services -------------------------------------------------------------------------


@dataclass
class Service:
    name: str
    proc: typing.Any
    log_path: typing.Any

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def alive(self) -> None:
        assert self.proc.poll() is None, f"{self.name} exited with {self.proc.returncode}:\n{self.log()[-4000:]}"

    def stop(self) -> str:
        """SIGTERM it and return its log, which now ends with the exit summary."""
        self.alive()
        stop_process(self.proc, grace_s=30.0)
        text = self.log()
        assert "Traceback" not in text, text[-4000:]
        return text


ARGV = {
    "sim": ["-m", "services.sim", "--cmd-timeout-s", "0.2"],
    "far_expert": ["-m", "services.far_expert"],
    "near_expert": ["-m", "services.near_expert"],
    "fusion": ["-m", "services.fusion"],
    "controller": ["-m", "services.controller"],
}
NAMESPACE_OF = {"sim": NS["sim"], "far_expert": NS["experts"], "near_expert": NS["experts"], "fusion": NS["fusion"],
                "controller": NS["controller"]}


@pytest.fixture(scope="module")
def services(router, client, tmp_path_factory):
    """Every service, started at once so that their start-ups overlap; each test waits for its own."""
    d = tmp_path_factory.mktemp("fuzz")
    # Fusion pairs both experts' detections only while their tokens are alive: stand in for them.
    tokens = [client.liveliness().declare_token(KEYS["fusion"].alive(f"{e}_expert")) for e in ("far", "near")]
    out = {}
    try:
        for name, argv in ARGV.items():
            out[name] = Service(name, spawn([*argv, "--connect", router, "--namespace", NAMESPACE_OF[name]],
                                            d / f"{name}.log"), d / f"{name}.log")
        yield out
    finally:
        for svc in out.values():
            stop_process(svc.proc)
        for t in tokens:
            t.undeclare()


def wait_alive(client, svc: Service) -> None:
    conftest.wait_alive(client, Keys(NAMESPACE_OF[svc.name]).alive(svc.name), READY_S, svc.proc, svc.log_path)


def publishers(client, keys: list[str], svc: Service) -> list:
    """BLOCK publishers, once the service's subscribers are known (a token can come before them)."""
    pubs = [client.declare_publisher(k, congestion_control=BLOCK) for k in keys]
    deadline = time.monotonic() + READY_S
    while not all(p.matching_status.matching for p in pubs):
        svc.alive()
        assert time.monotonic() < deadline, f"{svc.name}: no subscriber on {keys}"
        time.sleep(0.05)
    return pubs


def flood(pubs: list, payloads: list[list[bytes]], catch_up: Service | None = None) -> float:
    """Publish payloads[i][j] on pubs[i], interleaved; returns the messages per second, pauses included.

    With ``catch_up``, pause every CATCH_UP_EVERY messages until that service has
    drained its backlog: its subscriber callbacks do all their work inline, so
    an unbounded flood can hold the router's queue to it full for longer than
    Zenoh's ``wait_before_close`` (5 s), and the router then closes that
    session, losing the queued messages (seen once on a busy machine).
    """
    t0, puts = time.monotonic(), [p.put for p in pubs]
    rows = max(1, CATCH_UP_EVERY // len(pubs))
    for start in range(0, len(payloads[0]), rows):
        for row in zip(*(ps[start:start + rows] for ps in payloads)):
            for put, payload in zip(puts, row):
                put(payload)
        if catch_up is not None:
            wait_idle(catch_up, window_s=0.2, busy_s=0.02)
    return len(pubs) * len(payloads[0]) / (time.monotonic() - t0)


class Outputs:
    """Everything a service publishes on ``key`` while it is fuzzed must still decode (no NaN, no inf)."""

    def __init__(self, client, key: str, cls: type[Message]):
        self.key, self.cls, self.n, self.bad = key, cls, 0, []
        self._sub = client.declare_subscriber(key, self._on)

    def _on(self, sample) -> None:
        self.n += 1
        why = decode_error(self.cls, sample.payload.to_bytes())
        if why is not None:
            self.bad.append(why)

    def check(self) -> int:
        self._sub.undeclare()
        assert not self.bad, f"{len(self.bad)} of {self.n} messages on {self.key} do not decode: {self.bad[:5]}"
        return self.n


def cpu_s(pid: int) -> float:
    """CPU time (user + system) the process has used, s."""
    with open(f"/proc/{pid}/stat") as f:
        stat = f.read().rsplit(")", 1)[1].split()
    return (int(stat[11]) + int(stat[12])) / os.sysconf("SC_CLK_TCK")


def wait_idle(svc: Service, window_s: float = 0.5, busy_s: float = 0.05, timeout_s: float = ANSWER_S) -> None:
    """Wait until ``svc`` has worked through its backlog (two windows of almost no CPU).

    Each subscriber's callbacks run in a thread of their own (zenoh-python's
    default), so the backlogs of a service's keys drain independently: valid
    traffic sent on one key before the fuzz on the others is done could be
    overtaken by it (a fuzzed reset Event after a valid Target, say).
    """
    deadline, quiet = time.monotonic() + timeout_s, 0
    while quiet < 2:
        svc.alive()
        assert time.monotonic() < deadline, f"{svc.name} still busy after {timeout_s} s"
        before = cpu_s(svc.proc.pid)
        time.sleep(window_s)
        quiet = quiet + 1 if cpu_s(svc.proc.pid) - before < busy_s else 0


def collect(sub, decode, until, svc: Service, timeout_s: float = ANSWER_S) -> list:
    """Decoded samples of ``sub`` until ``until(all so far)`` holds (or the time is up)."""
    got, deadline = [], time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        while (s := sub.try_recv()) is not None:
            got.append(decode(s.payload.to_bytes()))
        if until(got):
            return got
        svc.alive()
        time.sleep(0.01)
    return got


def summary(text: str, phrase: str) -> str:
    lines = [ln for ln in text.splitlines() if phrase in ln]
    assert lines, f"no summary line with {phrase!r}:\n{text[-3000:]}"
    return lines[-1]


def by_key(line: str, key: str) -> int:
    m = re.search(re.escape(key) + r"=(\d+)", line)
    return int(m.group(1)) if m else 0


def count(line: str, pattern: str) -> int:
    m = re.search(pattern, line)
    assert m, f"{pattern!r} not in {line!r}"
    return int(m.group(1))


def _report(name: str, **numbers) -> None:
    print(f"\n{name}: " + " ".join(f"{k}={v}" for k, v in numbers.items()))


# -- the tests ----------------------------------------------------------------------------


def test_controller_survives_fuzz_and_still_answers(services, client):
    svc, keys = services["controller"], KEYS["controller"]
    r = Draws(np.random.default_rng([SEED, 1]))
    loads = {keys.target: (Target, Mutator(Target, target_bases(), target_faults).payloads(N_FUZZ, r)),
             keys.state: (VehicleState, Mutator(VehicleState, state_bases(), state_faults).payloads(N_FUZZ, r)),
             keys.event: (Event, Mutator(Event, event_bases(), event_faults).payloads(N_FUZZ, r))}
    expected = {k: sum(decodes(cls, p) is None for p in ps) for k, (cls, ps) in loads.items()}
    wait_alive(client, svc)
    pubs = publishers(client, list(loads), svc)
    outputs = [Outputs(client, keys.cmd, VelocityCommand), Outputs(client, keys.controller_event, Event)]
    rate = flood(pubs, [ps for _, ps in loads.values()], catch_up=svc)
    wait_idle(svc)
    published = [o.check() for o in outputs]
    cmds = client.declare_subscriber(keys.cmd)

    box = [200.0, 210.0, 50.0, 50.0]
    good = [Target(seq=s, t=0.1 * s, trial="after-fuzz", expert="near", raw_box=box, box=box, conf=0.9, valid=True)
            for s in range(2)]
    decode = lambda b: VelocityCommand.decode(b, keys.cmd)  # noqa: E731
    pubs[0].put(good[0].encode())
    got = collect(cmds, decode, lambda g: any(c.trial == "after-fuzz" for c in g), svc)
    mine = [c for c in got if c.trial == "after-fuzz"]
    assert [c.seq for c in mine] == [0], f"no command for a valid Target after the fuzz:\n{svc.log()[-3000:]}"
    assert all(math.isfinite(x) for x in (mine[0].vx, mine[0].vy, mine[0].vz)) and mine[0].phase == "acquire"
    pubs[0].put(good[0].encode())  # a duplicate: no second command for frame 0
    pubs[0].put(good[1].encode())
    got = collect(cmds, decode, lambda g: any(c.trial == "after-fuzz" and c.seq == 1 for c in g), svc)
    got += collect(cmds, decode, lambda g: False, svc, QUIET_S)
    assert [c.seq for c in got if c.trial == "after-fuzz"] == [1]

    line = summary(svc.stop(), "controller stopping")
    dropped = {k: by_key(line, k) for k in loads}
    duplicates = count(line, r"duplicate=(\d+)")
    _report("controller", msgs_per_s=round(rate), dropped=dropped, expected=expected, duplicate=duplicates,
            commands_and_events_during_fuzz=published)
    assert dropped == expected and all(n > N_FUZZ // 4 for n in dropped.values())
    assert count(line, r"dropped_bad=(\d+)") == sum(expected.values())
    assert duplicates >= 1  # the one sent above, at least


def test_fusion_survives_fuzz_and_still_answers(services, client):
    svc, keys = services["fusion"], KEYS["fusion"]
    r = Draws(np.random.default_rng([SEED, 2]))
    loads = {keys.detections(e): Mutator(Detections, detections_bases(e), detections_faults).payloads(N_FUZZ, r)
             for e in ("far", "near")}
    loads[keys.event] = Mutator(Event, event_bases(), event_faults).payloads(N_FUZZ, r)

    def bad(key, p) -> bool:
        if key == keys.event:
            return decodes(Event, p) is None
        det = decodes(Detections, p)
        return det is None or det.expert != key.split("/")[-2] or impossible_box(det, 448, 448) is not None
    expected = {k: sum(bad(k, p) for p in ps) for k, ps in loads.items()}
    wait_alive(client, svc)
    pubs = publishers(client, list(loads), svc)
    outputs = Outputs(client, keys.target, Target)
    rate = flood(pubs, list(loads.values()), catch_up=svc)
    wait_idle(svc)
    published = outputs.check()
    targets = client.declare_subscriber(keys.target)

    far_box = [230.0, 220.0, 30.0, 32.0]
    pubs[0].put(Detections(seq=0, t=0.0, trial="after-fuzz", expert="far", boxes=[far_box + [0.8]]).encode())
    pubs[1].put(Detections(seq=0, t=0.0, trial="after-fuzz", expert="near", boxes=[]).encode())
    got = collect(targets, lambda b: Target.decode(b, keys.target), lambda g: any(t.trial == "after-fuzz" for t in g),
                  svc)
    mine = [t for t in got if t.trial == "after-fuzz"]
    assert mine, f"no Target for valid Detections after the fuzz:\n{svc.log()[-3000:]}"
    t = mine[0]
    assert (t.seq, t.valid, t.expert, t.raw_box, t.box) == (0, True, "far", far_box, far_box)

    line = summary(svc.stop(), "fusion stopping")
    dropped = {k: by_key(line, k) for k in loads}
    stale, duplicate = count(line, r"stale=(\d+)"), count(line, r"duplicate=(\d+)")
    _report("fusion", msgs_per_s=round(rate), dropped=dropped, expected=expected, stale=stale, duplicate=duplicate,
            targets_during_fuzz=published)
    assert dropped == expected and all(n > N_FUZZ // 4 for n in dropped.values())
    assert stale > 0 and duplicate > 0


def test_experts_survive_fuzz_and_still_answer(services, client):
    far, near, keys = services["far_expert"], services["near_expert"], KEYS["experts"]
    r = Draws(np.random.default_rng([SEED, 3]))
    payloads = Mutator(Frame, frame_bases(), frame_faults).payloads(N_FUZZ, r)
    # At full speed nearly every frame is overwritten unseen; the faults of the decode path are
    # sent again, paced so that the workers take most of them: corrupt JPEGs and wrong sizes.
    clean = {f.data for f in frame_bases()}
    corrupt = [p for p in payloads if (f := decodes(Frame, p)) is not None and f.encoding == "jpeg"
               and f.data not in clean]
    sizes = [p for p in payloads if "Frame.data: " in (decode_error(Frame, p) or "")]
    paced = corrupt[:N_PACED_FRAMES // 2] + sizes[:N_PACED_FRAMES // 2]
    assert len(paced) == N_PACED_FRAMES
    bomb = Frame.from_image(_img(32, 32, 5), encoding="jpeg", seq=0, trial="bomb")
    data = bytearray(bomb.data)
    at = data.find(b"\xff\xc0")
    data[at + 5:at + 9] = (30000).to_bytes(2, "big") * 2  # claims 30000x30000: 2.7 GB to decode
    bomb.data, bomb.width, bomb.height = bytes(data), 448, 448
    for svc in (far, near):
        wait_alive(client, svc)
    (pub,) = publishers(client, [keys.frame], far)
    outputs = [Outputs(client, keys.detections(e), Detections) for e in ("far", "near")]
    rate = flood([pub], [payloads])
    for p in paced:
        pub.put(p)
        time.sleep(PACE_S)
    for svc in (far, near):
        wait_idle(svc)
    for o in outputs:
        o.check()
    subs = {e: client.declare_subscriber(keys.detections(e)) for e in ("far", "near")}

    def answered(seq: int, trial: str, timeout_s: float = ANSWER_S) -> dict[str, Detections]:
        out = {}
        for e, svc in (("far", far), ("near", near)):
            got = collect(subs[e], lambda b: Detections.decode(b, keys.detections(e)),
                          lambda g: any(d.trial == trial and d.seq == seq for d in g), svc, timeout_s)
            match = [d for d in got if d.trial == trial and d.seq == seq]
            assert match, f"{e} expert: no Detections for seq {seq} of {trial!r}:\n{svc.log()[-3000:]}"
            out[e] = match[0]
        return out

    good = lambda seq: Frame.from_image(_img(448, 448, seq), seq=seq, t=0.1 * seq, trial="after-fuzz").encode()  # noqa: E731
    pub.put(good(0))
    dets = answered(0, "after-fuzz")
    assert {d.expert for d in dets.values()} == {"far", "near"}
    # The decompression bomb is refused at once (it took 30 s and 5 GB per expert), the next frame answered.
    pub.put(bomb.encode())
    time.sleep(0.5)  # the idle workers take it from their slots
    t0 = time.monotonic()
    pub.put(good(1))
    answered(1, "after-fuzz", timeout_s=15.0)
    bomb_wait_s = time.monotonic() - t0
    pub.put(good(1))  # a duplicate frame: skipped
    time.sleep(QUIET_S)
    for e in ("far", "near"):
        assert [d.seq for d in collect(subs[e], lambda b: Detections.decode(b, "x"), lambda g: False, far, 0.2)] == []

    sent = N_FUZZ + N_PACED_FRAMES + 4
    for svc in (far, near):
        line = summary(svc.stop(), "expert stopped")
        processed = count(line, r"(\d+) frames processed")
        overwritten = count(line, r"(\d+) overwritten unseen")
        dropped = count(line, r"(\d+) bad dropped")
        skipped = sum(int(n) for n in re.findall(r"(?:duplicate|out_of_order)=(\d+)", line))
        _report(svc.name, msgs_per_s=round(rate), sent=sent, processed=processed, overwritten=overwritten,
                dropped=dropped, skipped=skipped, bomb_then_frame_s=round(bomb_wait_s, 2))
        assert processed + overwritten + dropped + skipped == sent, line
        # The paced faults reached the decoder: most of them on a quiet host, 982 of 3,000 once beside a
        # benchmark and another test file (a worker busy on one frame lets the next ones overwrite it).
        assert dropped > N_PACED_FRAMES // 10 and skipped >= 1 and processed >= 2


def test_sim_survives_fuzz_and_still_steps(services, client):
    svc, keys = services["sim"], KEYS["sim"]
    r = Draws(np.random.default_rng([SEED, 4]))
    cmd_payloads = Mutator(VelocityCommand, command_bases(), command_faults).payloads(N_FUZZ, r)

    def bad_cmd(p) -> bool:
        cmd = decodes(VelocityCommand, p)
        return cmd is None or impossible_command(cmd) is not None
    expected_cmd = sum(bad_cmd(p) for p in cmd_payloads)
    resets = Mutator(ResetRequest, reset_bases(), reset_faults, random_share=0.1)
    bad_resets = [p for p in resets.payloads(3 * N_BAD_RESETS, r) if decodes(ResetRequest, p) is None][:N_BAD_RESETS]
    bad_resets += [req.encode() for req in HOSTILE_RESETS]
    assert len(bad_resets) == N_BAD_RESETS + len(HOSTILE_RESETS)
    wait_alive(client, svc)
    (pub,) = publishers(client, [keys.cmd], svc)

    def reset(payload: bytes) -> list[ResetReply]:
        replies = client.get(keys.reset, payload=payload, timeout=ANSWER_S)
        return [ResetReply.decode(x.ok.payload.to_bytes(), keys.reset) for x in replies if x.ok is not None]

    # Bad resets while idle (the idle loop serves them fastest), a batch of queries in flight at a time.
    refused, t0 = 0, time.monotonic()
    for i in range(0, len(bad_resets), 50):
        pending = [client.get(keys.reset, payload=p, timeout=ANSWER_S) for p in bad_resets[i:i + 50]]
        for handler in pending:
            replies = [ResetReply.decode(x.ok.payload.to_bytes(), keys.reset) for x in handler if x.ok is not None]
            assert len(replies) == 1 and not replies[0].ok and replies[0].error
            refused += 1
    reset_rate = len(bad_resets) / (time.monotonic() - t0)
    for name in ("wind_mps", "gust_mps"):  # the shell's new check, named in the reply
        (reply,) = reset(HOSTILE_RESETS[0 if name == "wind_mps" else 1].encode())
        assert not reply.ok and f"ResetRequest.{name}" in reply.error
    refused += 2
    # A trial in flight while the commands are fuzzed: lock-step waits, stale ones are counted.
    outputs = [Outputs(client, keys.state, VehicleState), Outputs(client, keys.event, Event)]
    assert reset(ResetRequest(trial=TRIAL, scene_seed=SIM_SEED, z=40.0).encode())[0].ok
    rate = flood([pub], [cmd_payloads])
    time.sleep(1.0)  # a few more steps of the fuzzed trial
    published = [o.check() for o in outputs]

    # The sim serves one thread: commands still queued are of the old trial, and a reset drains them.
    subs = {k: client.declare_subscriber(getattr(keys, k)) for k in ("frame", "state")}
    assert reset(ResetRequest(trial="after-fuzz", scene_seed=SIM_SEED, z=40.0).encode())[0].ok
    frames = collect(subs["frame"], lambda b: Frame.decode(b, keys.frame),
                     lambda g: any(f.trial == "after-fuzz" for f in g), svc)
    assert [f.seq for f in frames if f.trial == "after-fuzz"][:1] == [0]
    pub.put(VelocityCommand(seq=0, t=0.0, trial="after-fuzz", vz=-1.0).encode())
    states = collect(subs["state"], lambda b: VehicleState.decode(b, keys.state),
                     lambda g: any(s.trial == "after-fuzz" and s.seq == 1 for s in g), svc)
    (st,) = [s for s in states if s.trial == "after-fuzz" and s.seq == 1]
    assert st.t == pytest.approx(0.1) and all(math.isfinite(v) for v in (st.x, st.y, st.z))

    line = summary(svc.stop(), "sim stopped")
    dropped_cmd, dropped_reset = by_key(line, keys.cmd), by_key(line, keys.reset)
    stale = count(line, r"(\d+) stale commands ignored")
    _report("sim", msgs_per_s=round(rate), resets_per_s=round(reset_rate), dropped_cmd=dropped_cmd,
            expected_cmd=expected_cmd, refused_resets=dropped_reset, stale=stale,
            states_and_events_during_fuzz=published)
    assert dropped_cmd == expected_cmd > N_FUZZ // 4
    assert dropped_reset == refused
    assert stale > 0


# -- regressions of what the fuzzer found (pure, no processes) ----------------------------


def test_fusion_drops_detections_with_impossible_boxes():
    ok = Detections(expert="far", boxes=[[224.0, 224.0, 40.0, 40.0, 0.9], [-500.0, 900.0, 400.0, 0.0, 0.1]])
    assert impossible_box(ok, 448, 448) is None
    for row in ([224.0, 224.0, 1e308, 1e308, 0.9], [1e308, 224.0, 4.0, 4.0, 0.9], [224.0, -1e5, 4.0, 4.0, 0.9]):
        why = impossible_box(Detections(expert="far", boxes=[[224.0, 224.0, 9.0, 9.0, 0.5], row]), 448, 448)
        assert why is not None and why.startswith("Detections.boxes[1]:")


def test_an_expert_process_refuses_a_jpeg_decompression_bomb_at_once():
    """A 2 kB JPEG whose header claims 30000x30000 px took OpenCV 30 s and 5 GB before
    Frame.image could compare sizes; the expert node caps what OpenCV decodes."""
    code = """if True:
        import time
        import services.expert.node  # sets the cap before cv2 is imported
        import cv2, numpy as np
        from common.messages import Frame, MessageError
        ok, buf = cv2.imencode(".jpg", np.zeros((32, 32, 3), np.uint8))
        data = bytearray(buf.tobytes())
        at = data.find(b"\\xff\\xc0")
        data[at + 5:at + 9] = (30000).to_bytes(2, "big") * 2
        t0 = time.monotonic()
        try:
            Frame(width=448, height=448, encoding="jpeg", data=bytes(data)).image("k")
        except MessageError as e:
            print("refused", round(time.monotonic() - t0, 2), e)
    """
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    refused = [ln for ln in r.stdout.splitlines() if ln.startswith("refused")]
    assert refused and float(refused[0].split()[1]) < 2.0 and "JPEG does not decode" in refused[0], r.stdout


def test_sim_drops_impossible_commands_and_refuses_hurricanes():
    assert impossible_command(VelocityCommand(vx=12.0, vy=-12.0, vz=-8.0, yaw_rate=1.5)) is None
    why = impossible_command(VelocityCommand(vx=1e308))
    assert why is not None and why.startswith("VelocityCommand.vx:")
    check_wind(ResetRequest(wind_mps=MAX_WIND_MPS, gust_mps=5.0), "k")
    with pytest.raises(MessageError, match="ResetRequest.gust_mps"):
        check_wind(ResetRequest(gust_mps=1e308), "k")


@pytest.mark.parametrize("box,size", [
    ((224.0, 224.0, 1e300, 1e300), {}),              # finite, but w*h overflows: used to give NaN commands
    ((224.0, 224.0, 1e-200, 1e-200), {}),            # w*h underflows to 0: used to divide by zero
    ((1e308, -1e308, 40.0, 40.0), {}),               # centre far outside the frame
    ((224.0, 224.0, 40.0, 40.0), {"width": 0}),      # a frame of no width: used to divide by zero
    ((224.0, 224.0, 40.0, 40.0), {"height": -448}),
])
def test_controller_impossible_boxes_are_no_target_and_commands_stay_finite(box, size):
    c = Controller()
    for s in range(40):  # through acquire, align and on: every state sees the box
        tg = Target(seq=s, t=0.1 * s, trial="A", valid=True, box=list(box), raw_box=list(box), **size)
        cmd, _ = c.update(tg, None, tg.t)
        assert all(math.isfinite(x) for x in (cmd.vx, cmd.vy, cmd.vz)), (s, c.state, cmd)
    assert c.state in ("acquire", "lost")  # treated as no target


def test_controller_a_good_box_after_impossible_ones_still_steers():
    c = Controller()
    huge, good = [224.0, 224.0, 1e300, 1e300], [124.0, 224.0, 40.0, 40.0]
    for s in range(5):
        c.update(Target(seq=s, t=0.1 * s, trial="A", valid=True, box=huge, raw_box=huge), None, 0.1 * s)
    cmds = [c.update(Target(seq=s, t=0.1 * s, trial="A", valid=True, box=good, raw_box=good), None, 0.1 * s)[0]
            for s in range(5, 15)]
    assert cmds[-1].vy > 0 and math.isfinite(cmds[-1].vy)  # pad left of centre: go left
