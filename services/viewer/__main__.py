"""Viewer service: the running loop live in a browser, or a recording played back.

    python -m services.viewer [--namespace NS] [--port 8765] [--recording FILE.mcap [--speed X]]
                              [--scene-seed S --helipad X,Y] [--connect ...]

Serves a page at ``http://HOST:PORT/`` (camera image with both experts'
boxes and the fused target, the chosen expert and the phase, D_k of each
expert and the altitude over time, the top-down path with the pad) fed over
a WebSocket at ``/ws``. Live, it subscribes ``{ns}/**`` and holds the
liveliness token ``{ns}/alive/viewer``; with ``--recording`` it plays the
raw channels of a services.recorder file at their recorded pace instead
(no Zenoh), from when the first page connects. Bad messages are dropped and counted; SIGINT/SIGTERM stop it.
"""
from __future__ import annotations

import argparse
import logging
import os
import sys
import threading
import time
from pathlib import Path

import zenoh

from common.argtypes import join_negative_values, number
from common.keys import Keys
from common.service import Inbox, payload_bytes, stop_on_signals
from common.session import add_args, config_from_args, keys_from_args, open_session, parse_checked, setup_logging
from recording.channels import add_pad_args, message_types, pad_of
from recording.mcap_file import read_messages, recorded_namespace
from services.viewer.core import ViewerConfig, ViewerCore
from services.viewer.server import FeedServer

log = logging.getLogger("viewer")


class ViewerService:
    """Payloads (from Zenoh or a recording) -> :class:`ViewerCore` -> :class:`FeedServer`."""

    def __init__(self, keys: Keys, core: ViewerCore, feed_factory):
        self.core, self.types, self.inbox = core, message_types(keys), Inbox(log)
        self._lock = threading.Lock()  # Zenoh calls back from several threads; the feed reads snapshots
        self.feed = feed_factory(self.snapshot)

    def snapshot(self) -> list[dict]:
        with self._lock:
            return self.core.snapshot()

    def receive(self, key: str, payload: bytes, now_s: float) -> None:
        cls = self.types.get(key)
        if cls is None:
            self.inbox.drop(key, "no message type for this key")
            return
        msg = self.inbox.decode(cls, payload, key)
        if msg is None:
            return
        try:
            with self._lock:
                updates = self.core.update(msg, now_s)
        except ValueError as e:  # a JPEG frame that does not decode, an image OpenCV cannot encode
            self.inbox.drop(key, str(e))
            return
        self.feed.publish(updates)

    def on_sample(self, sample) -> None:
        self.receive(str(sample.key_expr), payload_bytes(sample), time.monotonic())

    def play(self, path: Path, speed: float, stop: threading.Event) -> None:
        """Feed a recording's raw channels at ``speed`` times their recorded pace."""
        t0_wall, t0_log, n = time.monotonic(), None, 0
        for _, channel, message in read_messages(path):
            if channel.topic not in self.types or stop.is_set():
                continue
            t0_log = message.log_time if t0_log is None else t0_log
            wait = t0_wall + (message.log_time - t0_log) / 1e9 / speed - time.monotonic()
            if wait > 0 and stop.wait(wait):
                return
            self.receive(channel.topic, message.data, time.monotonic())
            n += 1
        log.info("recording played: %d messages", n)

    def summary(self) -> str:
        by_key = " ".join(f"{k}={n}" for k, n in sorted(self.inbox.by_key.items())) or "none"
        return f"frames_sent={self.core.frames_sent} dropped_bad={self.inbox.dropped} ({by_key})"


def _recording(text: str) -> Path:
    path = Path(text)
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"--recording: no such file {text!r}")
    return path


def build_parser() -> argparse.ArgumentParser:
    env = os.environ.get
    d = ViewerConfig()
    p = argparse.ArgumentParser(prog="python -m services.viewer", description=__doc__.splitlines()[0])
    g = p.add_argument_group("viewer")
    g.add_argument("--host", default=env("VIEWER_HOST", "127.0.0.1"),
                   help="address the page is served on (env VIEWER_HOST; default %(default)s: this machine only)")
    g.add_argument("--port", type=number("--port (or env VIEWER_PORT)", int, 0, 65535), default=env("VIEWER_PORT", "8765"),
                   help="TCP port of the page and its feed, 0 = any free one (env VIEWER_PORT; default %(default)s)")
    g.add_argument("--max-fps", type=number("--max-fps (or env VIEWER_MAX_FPS)", float, above=0.0),
                   default=env("VIEWER_MAX_FPS", str(d.max_fps)),
                   help="camera frames sent to the browser per second, at most, > 0 (env VIEWER_MAX_FPS; default %(default)s)")
    g.add_argument("--jpeg-quality", type=number("--jpeg-quality (or env VIEWER_JPEG_QUALITY)", int, 1, 100),
                   default=env("VIEWER_JPEG_QUALITY", str(d.jpeg_quality)), help="1..100 (env VIEWER_JPEG_QUALITY)")
    g.add_argument("--history", type=number("--history (or env VIEWER_HISTORY)", int, 1),
                   default=env("VIEWER_HISTORY", str(d.history)),
                   help="points kept for the plots and the path, >= 1 (env VIEWER_HISTORY; default %(default)s)")
    g.add_argument("--recording", type=_recording, default=None, metavar="FILE",
                   help="play this services.recorder MCAP file instead of subscribing live")
    g.add_argument("--speed", type=number("--speed", float, above=0.0), default=1.0,
                   help="playback speed of --recording, x real time, > 0 (default 1)")
    add_pad_args(g, "VIEWER", "draw its helipad in the top-down view")
    add_args(p)
    return p


def config_from(args: argparse.Namespace) -> ViewerConfig:
    return ViewerConfig(max_fps=args.max_fps, jpeg_quality=args.jpeg_quality, history=args.history)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    argv = join_negative_values(sys.argv[1:] if argv is None else list(argv))
    return parse_checked(build_parser(), config_from, argv)


def serve_live(svc: ViewerService, args: argparse.Namespace, keys: Keys, stop: threading.Event) -> None:
    """Feed ``svc`` from ``{ns}/**`` until ``stop`` (also when it comes before a router answered)."""
    try:
        session = open_session(config_from_args(args), stop)
    except zenoh.ZError:
        if not stop.is_set():
            raise
        return
    with session:
        sub = session.declare_subscriber(keys.everything, svc.on_sample)
        token = session.liveliness().declare_token(keys.alive("viewer"))
        stop.wait()
        sub.undeclare()
        token.undeclare()


def main(args: argparse.Namespace, stop: threading.Event | None = None) -> int:
    stop = stop if stop is not None else stop_on_signals()
    pad = pad_of(args)
    core = ViewerCore(config_from(args), {"x": pad.x, "y": pad.y, "size": pad.size} if pad else None)
    keys = Keys(recorded_namespace(args.recording)) if args.recording else keys_from_args(args)
    try:
        svc = ViewerService(keys, core, lambda snapshot: FeedServer(args.host, args.port, snapshot))
    except OSError as e:
        raise SystemExit(f"viewer: cannot serve on {args.host}:{args.port}: {e}") from None
    log.info("viewer at http://%s:%d/ (%s)", args.host, svc.feed.port,
             f"playing {args.recording}" if args.recording else f"live {keys.ns}/**")
    try:
        if args.recording:
            while not (svc.feed.first_client.wait(0.1) or stop.is_set()):
                pass  # playback starts when the first page is there to see it from the start
            svc.play(args.recording, args.speed, stop)
            stop.wait()
        else:
            serve_live(svc, args, keys, stop)
    finally:
        svc.feed.close()
    log.info("viewer stopped: %s", svc.summary())
    return 0


if __name__ == "__main__":
    a = parse_args()
    setup_logging(a.log_level, "viewer")
    raise SystemExit(main(a))
