"""Encode and decode cost of the two messages every frame carries: common.messages against msgspec Structs.

    python -m bench.messages [--repeats N]

Times (median of ``--repeats``, us per message, one thread) ``encode`` and
validated ``decode`` of a 448x448 rgb8 Frame and of a Detections with 5 boxes,
with this project's dataclass + msgpack schema and, where msgspec is
installed (``pip install msgspec==0.22.0``; it is not a dependency), with
equivalent ``msgspec.Struct`` types and msgspec's own msgpack codec, which
checks types but not this project's ranges and cross-field rules. The last
line is ``frame_decode_us=<n> detections_decode_us=<n> msgspec_frame_decode_us=<n|na>
msgspec_detections_decode_us=<n|na>``.
"""
from __future__ import annotations

import argparse
import logging
import statistics
import time

import numpy as np

from common.argtypes import positive_int
from common.messages import Detections, Frame

log = logging.getLogger("bench.messages")


def _median_us(fn, repeats: int, inner: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            fn()
        times.append((time.perf_counter() - t0) / inner * 1e6)
    return statistics.median(times)


def samples() -> tuple[Frame, Detections]:
    img = np.random.default_rng(0).integers(0, 256, (448, 448, 3), dtype=np.uint8)
    frame = Frame.from_image(img, seq=7, t=0.7, trial="bench", fx=224.0, fy=224.0, cx=224.0, cy=224.0)
    det = Detections(seq=7, t=0.7, trial="bench", expert="far", boxes=[[200.0 + k, 210.0, 30.0, 28.0, 0.9] for k in range(5)],
                     inference_ms=50.0, input_size=832, frame_stamp_ns=1, received_ns=2)
    return frame, det


def ours(repeats: int) -> dict[str, float]:
    frame, det = samples()
    fb, db = frame.encode(), det.encode()
    return {"frame_encode_us": _median_us(frame.encode, repeats, 50),
            "frame_decode_us": _median_us(lambda: Frame.decode(fb, "k"), repeats, 50),
            "detections_encode_us": _median_us(det.encode, repeats, 500),
            "detections_decode_us": _median_us(lambda: Detections.decode(db, "k"), repeats, 500)}


def with_msgspec(repeats: int) -> dict[str, float] | None:
    try:
        import msgspec
    except ImportError:
        return None

    class MFrame(msgspec.Struct):
        v: int
        seq: int
        t: float
        trial: str
        stamp_ns: int
        width: int
        height: int
        encoding: str
        data: bytes
        fx: float
        fy: float
        cx: float
        cy: float

    class MDetections(msgspec.Struct):
        v: int
        seq: int
        t: float
        trial: str
        stamp_ns: int
        expert: str
        boxes: list[list[float]]
        inference_ms: float
        input_size: int
        frame_stamp_ns: int = 0
        received_ns: int = 0

    frame, det = samples()
    mf = MFrame(1, frame.seq, frame.t, frame.trial, 1, frame.width, frame.height, frame.encoding, frame.data,
                frame.fx, frame.fy, frame.cx, frame.cy)
    md = MDetections(1, det.seq, det.t, det.trial, 1, det.expert, det.boxes, det.inference_ms, det.input_size, 1, 2)
    enc = msgspec.msgpack.Encoder()
    fdec, ddec = msgspec.msgpack.Decoder(MFrame), msgspec.msgpack.Decoder(MDetections)
    fb, db = enc.encode(mf), enc.encode(md)
    return {"frame_encode_us": _median_us(lambda: enc.encode(mf), repeats, 50),
            "frame_decode_us": _median_us(lambda: fdec.decode(fb), repeats, 50),
            "detections_encode_us": _median_us(lambda: enc.encode(md), repeats, 500),
            "detections_decode_us": _median_us(lambda: ddec.decode(db), repeats, 500)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.messages", description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=positive_int("--repeats"), default=15, help="timed rounds (median taken)")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    mine, theirs = ours(a.repeats), with_msgspec(a.repeats)
    for name, v in mine.items():
        other = f"{theirs[name]:8.1f} us (msgspec, {v / theirs[name]:.1f}x)" if theirs else "msgspec not installed"
        log.info("%-22s %8.1f us (common.messages)   %s", name, v, other)
    ms = {k: (f"{theirs[k]:.1f}" if theirs else "na") for k in ("frame_decode_us", "detections_decode_us")}
    print(f"frame_decode_us={mine['frame_decode_us']:.1f} detections_decode_us={mine['detections_decode_us']:.1f} "
          f"msgspec_frame_decode_us={ms['frame_decode_us']} msgspec_detections_decode_us={ms['detections_decode_us']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
