"""Recorder service: every message of a namespace into an MCAP file, until stopped.

    python -m services.recorder --out FILE.mcap [--namespace NS] [--image jpeg|raw] [--compression lz4|zstd|none]
                                [--scene-seed S --helipad X,Y] [--flush-s S] [--connect ...]

Subscribes ``{ns}/**``; writes each message raw (its key as topic) and as
Foxglove channels (:mod:`services.recorder.core` lists them); holds the
liveliness token ``{ns}/alive/recorder``. SIGINT/SIGTERM finish the file
(summary and footer); every ``--flush-s`` the chunk in progress goes to the
operating system, so a ``kill -9`` loses at most that much. Zenoh's
callbacks only queue (key, payload, receipt time); one thread writes.
"""
from __future__ import annotations

import argparse
import logging
import os
import queue
import sys
import threading
import time
from pathlib import Path

import zenoh

from common.argtypes import join_negative_values, number, one_of
from common.keys import Keys
from common.service import payload_bytes, stop_on_signals
from common.session import add_args, config_from_args, keys_from_args, open_session, parse_checked, setup_logging
from recording.channels import add_pad_args, pad_of
from services.recorder.core import IMAGE_FORMATS, RecorderConfig, RecorderCore
from recording.mcap_file import COMPRESSIONS, McapSink

log = logging.getLogger("recorder")

READY_GET_S = 2.0  # the liveliness round trip that shows the subscription reached the router, s


class RecorderService:
    """Zenoh subscriber -> bounded queue -> one writer thread -> :class:`McapSink`."""

    def __init__(self, session: zenoh.Session, keys: Keys, core: RecorderCore, queue_size: int):
        self.core = core
        self.queue: queue.Queue[tuple[str, bytes, int]] = queue.Queue(maxsize=queue_size)
        self.overflow = 0
        self._sub = session.declare_subscriber(keys.everything, self._receive)
        self._token = session.liveliness().declare_token(keys.alive("recorder"))
        # A round trip through the router: it has our subscription once this answers.
        list(session.liveliness().get(keys.alive_any, timeout=READY_GET_S))

    def _receive(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        try:
            self.queue.put_nowait((str(sample.key_expr), payload_bytes(sample), time.time_ns()))
        except queue.Full:  # the writer fell behind: losing a message beats growing without bound
            self.overflow += 1
            level = logging.WARNING if self.overflow == 1 else logging.DEBUG
            log.log(level, "queue full (%d): message on %s not recorded (so far: %d)", self.queue.maxsize,
                    sample.key_expr, self.overflow)

    def run(self, sink: McapSink, stop: threading.Event, flush_s: float) -> None:
        for w in self.core.start(time.time_ns()):
            sink.write(w)
        last_flush, dirty = time.monotonic(), True
        while not stop.is_set():
            dirty |= self._drain(sink, timeout_s=min(0.05, flush_s))
            if dirty and time.monotonic() - last_flush >= flush_s:
                sink.flush()
                last_flush, dirty = time.monotonic(), False
        self._sub.undeclare()
        self._drain(sink, timeout_s=0.0, until_empty=True)

    def _drain(self, sink: McapSink, timeout_s: float, until_empty: bool = False) -> bool:
        """Write what is queued (waiting up to ``timeout_s`` for the first); whether anything was written."""
        wrote = False
        try:
            item = self.queue.get(timeout=timeout_s) if timeout_s > 0 else self.queue.get_nowait()
            while True:
                for w in self.core.record(*item):
                    sink.write(w)
                    wrote = True
                if not until_empty and wrote and self.queue.empty():
                    return wrote
                item = self.queue.get_nowait()
        except queue.Empty:
            return wrote

    def close(self) -> None:
        self._token.undeclare()


def config_from(args: argparse.Namespace) -> RecorderConfig:
    return RecorderConfig(image=args.image, jpeg_quality=args.jpeg_quality)


def _out_file(text: str) -> Path:
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"--out (or env RECORDER_OUT): {text!r} is a directory, not a file")
    return path


def build_parser() -> argparse.ArgumentParser:
    env = os.environ.get
    p = argparse.ArgumentParser(prog="python -m services.recorder", description=__doc__.splitlines()[0])
    g = p.add_argument_group("recorder")
    g.add_argument("--out", type=_out_file, default=env("RECORDER_OUT") or None, required=not env("RECORDER_OUT"),
                   help="MCAP file to write, replaced if it exists (env RECORDER_OUT)")
    g.add_argument("--image", type=one_of(IMAGE_FORMATS, "--image (or env RECORDER_IMAGE)"),
                   default=env("RECORDER_IMAGE", "jpeg"), metavar="{" + ",".join(IMAGE_FORMATS) + "}",
                   help="rgb8 frames as foxglove.CompressedImage JPEG or foxglove.RawImage; JPEG frames stay "
                        "JPEG (env RECORDER_IMAGE; default %(default)s)")
    g.add_argument("--jpeg-quality", type=number("--jpeg-quality (or env RECORDER_JPEG_QUALITY)", int, 1, 100),
                   default=env("RECORDER_JPEG_QUALITY", "90"), help="1..100 (env RECORDER_JPEG_QUALITY; default %(default)s)")
    # The sim's frames carry sensor noise: lz4 saves 1.6 % of a raw frame for 2.6 ms, zstd 29 % for 14 ms.
    g.add_argument("--compression", type=one_of(tuple(COMPRESSIONS), "--compression (or env RECORDER_COMPRESSION)"),
                   default=env("RECORDER_COMPRESSION", "none"), metavar="{" + ",".join(COMPRESSIONS) + "}",
                   help="chunk compression (env RECORDER_COMPRESSION; default %(default)s: rendered frames hardly "
                        "compress)")
    g.add_argument("--nice", type=number("--nice (or env RECORDER_NICE)", int, 0, 19), default=env("RECORDER_NICE", "10"),
                   help="niceness added at start, 0..19: the loop's light services preempt the recorder, which "
                        "shares the CPU with the (equally niced) experts; its queue absorbs the wait "
                        "(env RECORDER_NICE; default %(default)s)")
    g.add_argument("--chunk-kb", type=number("--chunk-kb (or env RECORDER_CHUNK_KB)", int, 16, 65536),
                   default=env("RECORDER_CHUNK_KB", "1024"),
                   help="chunk size before compression, KiB, 16..65536 (env RECORDER_CHUNK_KB; default %(default)s)")
    g.add_argument("--flush-s", type=number("--flush-s (or env RECORDER_FLUSH_S)", float, above=0.0),
                   default=env("RECORDER_FLUSH_S", "0.5"),
                   help="close the chunk in progress at least this often, s, > 0: a kill -9 loses at most this "
                        "much (env RECORDER_FLUSH_S; default %(default)s)")
    g.add_argument("--queue", type=number("--queue (or env RECORDER_QUEUE)", int, 1),
                   default=env("RECORDER_QUEUE", "2000"),
                   help="messages waiting to be written, >= 1; more are dropped and counted (env RECORDER_QUEUE; "
                        "default %(default)s)")
    add_pad_args(g, "RECORDER", "write its helipad as a scene entity")
    add_args(p)
    return p


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    argv = join_negative_values(sys.argv[1:] if argv is None else list(argv))
    return parse_checked(build_parser(), config_from, argv)


def main(args: argparse.Namespace, stop: threading.Event | None = None) -> int:
    keys = keys_from_args(args)
    cfg = RecorderConfig(image=args.image, jpeg_quality=args.jpeg_quality, pad=pad_of(args))
    stop = stop if stop is not None else stop_on_signals()
    if args.nice:
        os.nice(args.nice)  # before Zenoh starts its threads, which inherit it
    try:
        session = open_session(config_from_args(args), stop)
    except zenoh.ZError:
        if not stop.is_set():
            raise
        log.info("recorder stopped before a router answered: nothing recorded")
        return 0
    with session:
        svc = RecorderService(session, keys, RecorderCore(keys, cfg), args.queue)
        meta = {"namespace": keys.ns, "image": cfg.image, "started_ns": str(time.time_ns())}
        args.out.parent.mkdir(parents=True, exist_ok=True)
        sink = McapSink(args.out, args.compression, args.chunk_kb * 1024, metadata=meta)
        log.info("recording %s/** to %s (image %s, %s chunks of %d KiB, flushed every %.2f s)", keys.ns, args.out,
                 cfg.image, args.compression, args.chunk_kb, args.flush_s)
        try:
            svc.run(sink, stop, args.flush_s)
        finally:
            sink.close()
            svc.close()
        log.info("recorder stopped: %s overflow=%d file=%s bytes=%d", svc.core.summary(), svc.overflow, args.out,
                 args.out.stat().st_size)
    return 0


if __name__ == "__main__":
    a = parse_args()
    setup_logging(a.log_level, "recorder")
    raise SystemExit(main(a))
