"""The MCAP recorder as a process on a real router (no torch, no stack).

- what is published is written: every channel has a schema, one image and
  one calibration per frame, one box annotation per detection, the raw
  payloads byte for byte, log times monotonic per channel, publish time =
  the message's stamp; SIGTERM finishes the file (summary and footer);
- ``kill -9`` leaves every chunk flushed before it readable;
- random bytes and mutated messages on every key it reads are dropped and
  counted (exactly as many as do not decode), and it still records after;
- the router restarted under it: it reconnects and records what comes after.
"""
from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader

from common.keys import Keys
from common.launch import free_port
from common.messages import (Detections, Event, Frame, PadPrior, Schedule, Target, Truth, VehicleState,
                             VelocityCommand)
from common.session import make_config, open_session
from recording.channels import message_types
from services.recorder.core import IMAGE, annotations_topic
from recording.mcap_file import read_messages
from tests.conftest import ROUTER_READY_S, spawn, stop_process, wait_for_tcp

READY_S = 20.0  # recorder start-up (imports, session, first round trip), s
N_FRAMES = 12
BLOCK = zenoh.CongestionControl.BLOCK


def start_recorder(router: str, ns: str, out: Path, *extra: str):
    log = out.with_suffix(".log")
    proc = spawn(["-m", "services.recorder", "--connect", router, "--namespace", ns, "--out", str(out),
                  "--flush-s", "0.2", *extra], log)
    deadline = time.monotonic() + READY_S
    while not out.exists() or "recording" not in log.read_text(errors="replace"):
        assert proc.poll() is None, f"recorder exited with {proc.returncode}:\n{log.read_text()[-3000:]}"
        assert time.monotonic() < deadline, f"recorder not ready after {READY_S} s:\n{log.read_text()[-3000:]}"
        time.sleep(0.05)
    return proc, log


def stop(proc, log: Path) -> str:
    stop_process(proc, grace_s=20.0)
    text = log.read_text(errors="replace")
    assert proc.returncode == 0 and "Traceback" not in text, text[-3000:]
    return text


def image(seed: int) -> np.ndarray:
    """A smooth picture (a gradient with a square), as compressible as a rendered city."""
    y, x = np.mgrid[0:448, 0:448]
    img = np.stack([x % 256, y % 256, (x + y + 40 * seed) % 256], axis=-1).astype(np.uint8)
    img[100 + seed:160 + seed, 200:260] = 255
    return img


def loop_messages(keys: Keys, k: int, trial: str = "rec") -> list[tuple[str, object]]:
    """One frame's worth of the loop: what each service would publish for seq k."""
    t = k / 10
    boxes = {"far": [[224.0 + k, 230.0, 30.0, 30.0, 0.9], [90.0, 80.0, 12.0, 12.0, 0.55]][:1 + k % 2],
             "near": [[226.0, 228.0 - k, 40.0, 38.0, 0.8]] if k % 3 else []}
    out = [(keys.frame, Frame.from_image(image(k), seq=k, t=t, trial=trial)),
           (keys.state, VehicleState(seq=k, t=t, trial=trial, x=-70.0 - k, y=65.0 + k, z=40.0 - k, yaw=0.3))]
    out += [(keys.detections(e), Detections(seq=k, t=t, trial=trial, expert=e, boxes=b)) for e, b in boxes.items()]
    out += [(keys.target, Target(seq=k, t=t, trial=trial, expert="far", raw_box=boxes["far"][0][:4],
                                 box=boxes["far"][0][:4], conf=0.9, valid=True, distances_px={"far": float(k)})),
            (keys.cmd, VelocityCommand(seq=k, t=t, trial=trial, vz=-1.0, phase="APPROACH" if k < 6 else "DESCEND"))]
    return out


def seqs_of(frames: list[bytes]) -> list[int | str]:
    """What a failure names instead of megabytes of pixels: the frames' seqs (or why one does not decode)."""
    out = []
    for f in frames:
        try:
            out.append(Frame.decode(f).seq)
        except Exception as e:  # noqa: BLE001 - a failure message must not fail itself
            out.append(f"undecodable: {e}")
    return out


def wait_matched(pubs: dict, within_s: float) -> None:
    """Until every publisher in ``pubs`` (key -> publisher) sees a subscriber, at most ``within_s``."""
    deadline = time.monotonic() + within_s
    while not all(p.matching_status.matching for p in pubs.values()):
        unmatched = sorted(k for k, p in pubs.items() if not p.matching_status.matching)
        assert time.monotonic() < deadline, f"no subscriber on {unmatched}"
        time.sleep(0.05)


def publish(client, keys: Keys, frames: range, matched_within_s: float = 20.0) -> dict[str, list[bytes]]:
    """Publish the loop's messages for ``frames`` (a reset Event first); returns the payloads per key.

    First waits (at most ``matched_within_s``) until every publisher sees a subscriber: the recorder's
    "recording" line and its liveliness token can reach the router before its subscribers do (after a
    router restart, and once in CI at start-up under load), and a message put in between has nobody to go to."""
    pubs = {key: client.declare_publisher(key, congestion_control=BLOCK) for key in message_types(keys)}
    wait_matched(pubs, matched_within_s)
    sent: dict[str, list[bytes]] = {}

    def put(key, msg):
        payload = msg.encode()
        pubs[key].put(payload)
        sent.setdefault(key, []).append(payload)

    if frames.start == 0:
        put(keys.event, Event(kind="reset", trial="rec", source="sim"))
    for k in frames:
        for key, msg in loop_messages(keys, k):
            put(key, msg)
    for p in pubs.values():
        p.undeclare()
    return sent


def by_topic(path: Path) -> dict[str, list]:
    out: dict[str, list] = {}
    for schema, channel, message in read_messages(path):
        out.setdefault(channel.topic, []).append((schema, channel, message))
    return out


def test_records_every_message_with_schemas_and_closes_on_sigterm(router, client, tmp_path):
    keys, out = Keys("rec/content"), tmp_path / "content.mcap"
    proc, log = start_recorder(router, keys.ns, out, "--scene-seed", "3")
    sent = publish(client, keys, range(N_FRAMES))
    time.sleep(0.5)
    text = stop(proc, log)
    assert "recorder stopped" in text and "dropped_bad=0" in text, text[-2000:]
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()  # a finished file: summary and footer
    counts = summary.statistics.channel_message_counts
    for ch in summary.channels.values():
        assert ch.schema_id in summary.schemas and summary.schemas[ch.schema_id].data, f"{ch.topic}: no schema"
    topics = by_topic(out)
    for key, payloads in sent.items():  # raw channels: byte for byte, in order, the stamp as publish time
        raw = topics[key]
        same = [m.data for _, _, m in raw] == payloads
        assert same, f"{key}: recorded {len(raw)} messages, not the {len(payloads)} sent byte for byte"
        assert [m.publish_time for _, _, m in raw] == [type_of(keys, key).decode(p).stamp_ns for p in payloads]
    assert counts[_id(summary, IMAGE)] == N_FRAMES == counts[_id(summary, "/camera/calibration")]
    for e in ("far", "near"):
        dets = [Detections.decode(p) for p in sent[keys.detections(e)]]
        anns = topics[annotations_topic(e)]
        assert [len(_annotations(m.data).points) for _, _, m in anns] == [len(d.boxes) for d in dets], e
    for topic in ("/vehicle/pose", "/tf", IMAGE):
        log_times = [m.log_time for _, _, m in topics[topic]]
        assert log_times == sorted(log_times), topic
    assert [m.data for _, _, m in topics["/controller/phase"]] and len(topics["/controller/phase"]) == 2
    assert len(topics["/scene/pad"]) == 2  # at the start and at the reset
    assert {ch.message_encoding for ch in summary.channels.values()} == {"protobuf", "json", "msgpack"}


def type_of(keys: Keys, key: str):
    return message_types(keys)[key]


def _id(summary, topic: str) -> int:
    return next(c.id for c in summary.channels.values() if c.topic == topic)


def _annotations(data: bytes):
    from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations

    msg = ImageAnnotations()
    msg.ParseFromString(data)
    return msg


def test_kill_9_leaves_every_flushed_chunk_readable(router, client, tmp_path):
    keys, out = Keys("rec/kill"), tmp_path / "killed.mcap"
    proc, log = start_recorder(router, keys.ns, out)
    sent = publish(client, keys, range(N_FRAMES))
    time.sleep(1.0)  # several --flush-s periods
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    with pytest.raises(Exception):  # no summary, no footer: the seeking reader refuses it
        with open(out, "rb") as f:
            make_reader(f).get_summary().statistics  # noqa: B018
    topics = by_topic(out)
    frames = [m.data for _, _, m in topics[keys.frame]]
    same = frames == sent[keys.frame]  # not in the assert: pytest would print both lists, megabytes of pixels
    assert same, f"recorded frames {seqs_of(frames)} of {seqs_of(sent[keys.frame])}"
    assert len(topics[IMAGE]) == N_FRAMES
    assert all(s is not None for rows in topics.values() for s, _, _ in rows)  # each chunk names its schemas


def wait_recorded(path: Path, topic: str, n: int, within_s: float) -> None:
    """Until the recorder's file (flushed every --flush-s) holds ``n`` messages on ``topic``."""
    deadline = time.monotonic() + within_s
    while len(by_topic(path).get(topic, [])) < n:
        assert time.monotonic() < deadline, f"{topic}: not {n} messages on disk after {within_s} s"
        time.sleep(0.1)


def router_process(port: int, log: Path):
    proc = spawn(["-m", "common.router", "--listen", f"tcp/127.0.0.1:{port}"], log)
    wait_for_tcp(port, proc, ROUTER_READY_S, log)
    return proc


def test_router_restart_the_recorder_reconnects_and_records_what_follows(tmp_path):
    port, keys, out = free_port(), Keys("rec/restart"), tmp_path / "restart.mcap"
    endpoint = f"tcp/127.0.0.1:{port}"
    router = router_process(port, tmp_path / "router1.log")
    proc = None
    try:
        proc, log = start_recorder(endpoint, keys.ns, out)
        with open_session(make_config("client", [endpoint]), max_wait_s=10) as s:
            before = publish(s, keys, range(0, 3))
        # A put returns once the message has left the publisher, not once the router has passed it on:
        # under load the router could be stopped with frames still in it (seen in CI, [0, 3, 4, 5]).
        wait_recorded(out, keys.frame, len(before[keys.frame]), within_s=20.0)
        stop_process(router)
        time.sleep(1.0)
        router = router_process(port, tmp_path / "router2.log")
        with open_session(make_config("client", [endpoint]), max_wait_s=10) as s:
            deadline = time.monotonic() + 20
            while not any(r.ok is not None for r in s.liveliness().get(keys.alive("recorder"), timeout=1.0)):
                assert time.monotonic() < deadline, f"recorder not back on the router:\n{log.read_text()[-2000:]}"
            after = publish(s, keys, range(3, 6))
        time.sleep(0.5)
        stop(proc, log)
        proc = None
    finally:
        if proc is not None:
            stop_process(proc)
        stop_process(router)
    frames = [m.data for _, _, m in by_topic(out)[keys.frame]]
    same = frames == before[keys.frame] + after[keys.frame]
    assert same, \
        f"recorded {seqs_of(frames)}; recorder:\n{log.read_text()[-2000:]}"


N_FUZZ = 3_000  # payloads per key (frames: N_FUZZ_FRAMES); the services' own fuzz sends 100,000
N_FUZZ_FRAMES = 300


def fuzz_loads(keys: Keys, seed: int) -> dict[str, tuple[type, list[bytes]]]:
    """Mutated and random payloads for every key the recorder (and the viewer) reads."""
    from tests.live import test_fuzz_services as fz

    r = fz.Draws(np.random.default_rng([fz.SEED, seed]))
    makers = {Frame: (fz.frame_bases(), fz.frame_faults), VehicleState: (fz.state_bases(), fz.state_faults),
              Target: (fz.target_bases(), fz.target_faults), VelocityCommand: (fz.command_bases(), fz.command_faults),
              Event: (fz.event_bases(), fz.event_faults), Truth: (fz.truth_bases(), fz.truth_faults),
              PadPrior: (fz.prior_bases(), fz.prior_faults), Schedule: (fz.schedule_bases(), fz.schedule_faults)}
    loads = {}
    for key, cls in message_types(keys).items():
        if cls is Detections:
            bases, faults = fz.detections_bases(key.split("/")[-2]), fz.detections_faults
        else:
            bases, faults = makers[cls]
        n = N_FUZZ_FRAMES if cls is Frame else N_FUZZ
        loads[key] = (cls, fz.Mutator(cls, bases, faults).payloads(n, r))
    return loads


def flood(client, loads: dict) -> dict[str, int]:
    """Publish every load (BLOCK: all delivered); returns the payloads per key that do not decode."""
    from tests.live.test_fuzz_services import decodes

    pubs = {key: client.declare_publisher(key, congestion_control=BLOCK) for key in loads}
    wait_matched(pubs, 20.0)
    for key, (_, payloads) in loads.items():
        for p in payloads:
            pubs[key].put(p)
    for p in pubs.values():
        p.undeclare()
    return {key: sum(decodes(cls, p) is None for p in payloads) for key, (cls, payloads) in loads.items()}


def wait_idle(pid: int, quiet_s: float = 1.0, limit_s: float = 60.0) -> None:
    """Until process ``pid`` has used no CPU for ``quiet_s`` (it has worked through what was sent to it;
    a fixed sleep was too short for a flood of 30,000 payloads on a loaded host), at most ``limit_s``."""
    def cpu() -> int:
        fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
        return int(fields[11]) + int(fields[12])  # utime + stime, clock ticks

    deadline, last, since = time.monotonic() + limit_s, cpu(), time.monotonic()
    while time.monotonic() < deadline and time.monotonic() - since < quiet_s:
        time.sleep(0.25)
        now = cpu()
        if now != last:
            last, since = now, time.monotonic()


def dropped_by_key(summary_line: str) -> dict[str, int]:
    inside = summary_line.split("dropped_bad=", 1)[1].split("(", 1)[1].split(")", 1)[0]
    return {k: int(v) for k, v in (item.rsplit("=", 1) for item in inside.split())} if inside != "none" else {}


def test_fuzz_on_every_key_is_dropped_and_counted_and_recording_goes_on(router, client, tmp_path):
    keys, out = Keys("rec/fuzz"), tmp_path / "fuzz.mcap"
    loads = fuzz_loads(keys, 31)
    proc, log = start_recorder(router, keys.ns, out, "--queue", "100000")
    expected = flood(client, loads)
    sent = publish(client, keys, range(3))
    wait_idle(proc.pid)
    text = stop(proc, log)
    line = [ln for ln in text.splitlines() if "recorder stopped" in ln][-1]
    assert dropped_by_key(line) == {k: n for k, n in expected.items() if n}, line
    assert "overflow=0" in line, line
    frames = [m.data for _, _, m in by_topic(out)[keys.frame]]
    same = frames[-3:] == sent[keys.frame]
    assert same, \
        f"recorded frames {seqs_of(frames)[-10:]} (the last 10), sent {seqs_of(sent[keys.frame])}"
    print(f"\nrecorder fuzz: {sum(len(p) for _, p in loads.values())} payloads, {sum(expected.values())} dropped; {line}")


def write_recording(path: Path, keys: Keys, n: int) -> Path:
    """An MCAP of ``n`` frames of :func:`loop_messages`, written by the recorder's core (no processes)."""
    from services.recorder.core import RecorderCore
    from recording.mcap_file import McapSink

    core, sink = RecorderCore(keys), McapSink(path)
    t0 = time.time_ns()
    messages = [(keys.event, Event(kind="reset", trial="rec", source="sim"))]
    messages += [m for k in range(n) for m in loop_messages(keys, k)]
    for i, (key, msg) in enumerate(messages):
        for w in core.record(key, msg.encode(), t0 + i * 10_000_000):  # 10 ms apart: 60 ms a frame
            sink.write(w)
    sink.close()
    return path
