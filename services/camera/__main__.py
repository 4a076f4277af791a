"""python -m services.camera --source SRC: frames from a real camera, a video or a folder of images.

Publishes ``{ns}/camera/frame`` (Frame: RGB or JPEG, with the frame's
intrinsics) and ``{ns}/camera/event`` (Event ``source_end`` at the end of a
file or folder, ``source_lost`` / ``source_back`` when a device or stream
drops and comes back); holds ``{ns}/alive/camera``. The experts read these
frames with ``--frame-source camera`` (env EXPERT_FRAME_SOURCE).

A live source (device, stream, pipeline) that fails is reopened with
back-off (0.5 s doubling to 8 s) until it answers or the service is
stopped; nothing crashes. A file or folder plays once at ``--rate`` (or its
own frame rate) and the service exits 0 after its ``source_end`` Event,
unless ``--loop``.
"""
from __future__ import annotations

import argparse
import logging
import os
import threading
import time

from common import session as zs
from common.argtypes import number, one_of
from common.messages import Event, Frame
from common.service import stop_on_signals
from services.camera.core import CalibrationError, CameraCore, load_calibration
from services.camera.sources import SourceError, kind_of, open_source

log = logging.getLogger("camera")

FOLDER_HZ = 10.0  # a folder of images has no rate of its own: played at this rate unless --rate, Hz
BACKOFF_S = (0.5, 8.0)  # first and longest wait between attempts to reopen a live source, s
LINGER_S = 0.3  # after the last put, before the session closes (so the end Event is delivered), s


class CameraService:
    """Source -> core -> publisher, paced; reopens live sources that fail."""

    def __init__(self, session, keys, core: CameraCore, spec: str, source, rate_hz: float, loop: bool):
        self.keys, self.core, self.spec, self.source, self.loop = keys, core, spec, source, loop
        self.frame_pub = session.declare_publisher(keys.camera_frame)
        self.event_pub = session.declare_publisher(keys.camera_event)
        self.token = session.liveliness().declare_token(keys.alive("camera"))
        own = source.fps if source.fps > 0 else (0.0 if source.live else FOLDER_HZ)
        self.rate_hz = rate_hz or own  # 0: as fast as a live source delivers
        self.published = self.bad = self.losses = 0
        self._t0: float | None = None

    def event(self, kind: str, reason: str) -> None:
        self.event_pub.put(Event(kind=kind, seq=self.core.seq, t=self._time(), trial=self.core.trial, reason=reason,
                                 source="camera").encode())
        log.log(logging.INFO if kind in ("source_end", "source_back") else logging.WARNING, "%s: %s", kind, reason)

    def run(self, stop: threading.Event) -> None:
        period = 1.0 / self.rate_hz if self.rate_hz > 0 else 0.0
        next_s = time.monotonic()
        while not stop.is_set():
            img = self.source.read()
            if img is None:
                if not self._after_gap(stop):
                    return
                next_s = time.monotonic()
                continue
            if self.source.live and period and time.monotonic() < next_s:
                continue  # a live source faster than --rate: drop this picture
            self._publish(img)
            next_s = _wait_until(next_s + period, stop, live=self.source.live) if period else time.monotonic()

    def _publish(self, img) -> None:
        try:
            frame = self.core.update(img, self._time())
        except ValueError as e:  # a picture OpenCV handed over that is no image, or a failed encode
            self.bad += 1
            log.warning("picture %d dropped: %s (dropped so far: %d)", self.core.seq, e, self.bad)
            return
        self.frame_pub.put(frame.encode())
        self.published += 1

    def _time(self) -> float:
        """Frame time, s: the file's own clock for a file or folder (seq / rate), wall time for a live source."""
        if not self.source.live and self.rate_hz > 0:
            return self.core.seq / self.rate_hz
        now = time.monotonic()
        if self._t0 is None:
            self._t0 = now
        return now - self._t0

    def _after_gap(self, stop: threading.Event) -> bool:
        """No picture: the end of a file (loop or stop) or a lost live source (reopen). False = stop."""
        if not self.source.live:
            self.event("source_end", f"end of {self.source.kind} {self.spec!r} after {self.published} frames"
                                     + (", playing it again" if self.loop else ""))
            if self.loop:
                self.source.rewind()
                return True
            return False
        self.losses += 1
        self.event("source_lost", f"{self.source.kind} {self.spec!r} gave no picture; reopening")
        self.source.close()
        source = reopen(self.spec, stop)
        if source is None:
            return False
        self.source = source
        self.event("source_back", f"{source.kind} {self.spec!r} answers again")
        return True


def _wait_until(t: float, stop: threading.Event, live: bool) -> float:
    """Sleep until monotonic ``t`` (or stop); a file that fell behind by a period starts pacing anew."""
    now = time.monotonic()
    if t > now:
        stop.wait(t - now)
        return t
    return t if not live and now - t < 1.0 else now


def reopen(spec: str, stop: threading.Event):
    """Open ``spec`` again, waiting 0.5 s doubling to 8 s between tries; None when stopped first."""
    wait = BACKOFF_S[0]
    while not stop.is_set():
        try:
            return open_source(spec)
        except SourceError as e:
            log.debug("%s; next try in %.1f s", e, wait)
        stop.wait(wait)
        wait = min(2 * wait, BACKOFF_S[1])
    return None


def _first_open(spec: str, stop: threading.Event):
    """Open the source at start: a file or folder that fails is a bad --source (SourceError); a live
    one (a camera still booting, a stream not up yet) is waited for like a lost one."""
    try:
        return open_source(spec)
    except SourceError as e:
        if kind_of(spec) in ("file", "folder"):
            raise
        log.warning("%s; retrying with back-off", e)
        return reopen(spec, stop)


def _size(text: str) -> tuple[int, int] | None:
    """``"448x448"`` -> (448, 448); empty -> None (the source's size)."""
    if not text.strip():
        return None
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--size (or env CAMERA_SIZE): {text!r} is not WIDTHxHEIGHT in px") from None
    if not (0 < w <= Frame.MAX_SIDE and 0 < h <= Frame.MAX_SIDE):
        raise argparse.ArgumentTypeError(f"--size (or env CAMERA_SIZE): {w}x{h} outside 1..{Frame.MAX_SIDE} px")
    return w, h


def parse_args(argv=None) -> argparse.Namespace:
    env = os.environ.get
    p = argparse.ArgumentParser(prog="python -m services.camera", description=__doc__.splitlines()[0])
    g = p.add_argument_group("camera")
    g.add_argument("--source", default=env("CAMERA_SOURCE"), required=env("CAMERA_SOURCE") is None,
                   help="video file, folder of images, V4L2 device index (0), rtsp:// or http:// URL, or a GStreamer "
                        "pipeline (env CAMERA_SOURCE)")
    g.add_argument("--rate", type=number("--rate (or env CAMERA_RATE_HZ)", float, 0.0, 1000.0),
                   default=env("CAMERA_RATE_HZ", "0"),
                   help="frames per second, Hz; 0 = the source's own (a folder: 10) (env CAMERA_RATE_HZ; default 0)")
    g.add_argument("--loop", action="store_true", default=env("CAMERA_LOOP", "") == "1",
                   help="play a file or folder again from the start at its end (env CAMERA_LOOP=1)")
    g.add_argument("--size", type=_size, default=env("CAMERA_SIZE", ""), metavar="WxH",
                   help="resize every frame to WIDTHxHEIGHT px; the intrinsics scale (env CAMERA_SIZE; default the source's)")
    g.add_argument("--crop-square", action="store_true", default=env("CAMERA_CROP_SQUARE", "") == "1",
                   help="keep the centred square of each picture before --size: the experts were trained on square "
                        "frames, and resizing 4:3 to square would squash the pad (env CAMERA_CROP_SQUARE=1)")
    g.add_argument("--calibration", default=env("CAMERA_CALIBRATION") or None,
                   help="OpenCV camera matrix + distortion (YAML/XML FileStorage or JSON): frames are undistorted and "
                        "carry its fx, fy, cx, cy (env CAMERA_CALIBRATION)")
    g.add_argument("--hfov-deg", type=number("--hfov-deg (or env CAMERA_HFOV_DEG)", float, above=0.0, hi=179.0),
                   default=env("CAMERA_HFOV_DEG", "90"),
                   help="horizontal field of view without --calibration, deg (env CAMERA_HFOV_DEG; default 90, the sim's)")
    g.add_argument("--encoding", type=one_of(Frame.ENCODINGS, "--encoding (or env CAMERA_ENCODING)"),
                   default=env("CAMERA_ENCODING", "rgb8"), metavar="{" + ",".join(Frame.ENCODINGS) + "}",
                   help="rgb8 (raw) or jpeg (for links between machines) (env CAMERA_ENCODING; default rgb8)")
    g.add_argument("--trial", default=env("CAMERA_TRIAL", ""),
                   help="trial id the frames carry (env CAMERA_TRIAL; default camera-<start time>): a new id per run, "
                        "so the experts and fusion start afresh")
    zs.add_args(p)
    return p.parse_args(argv)


def main(args: argparse.Namespace) -> int:
    keys = zs.keys_from_args(args)
    conf = zs.config_from_args(args)
    stop = stop_on_signals()
    try:
        calibration = load_calibration(args.calibration) if args.calibration else None
        source = _first_open(args.source, stop)
    except (CalibrationError, SourceError) as e:
        raise SystemExit(f"camera: {e}") from None
    if source is None:
        return 0  # stopped while waiting for a live source
    trial = args.trial or time.strftime("camera-%Y%m%dT%H%M%S")
    core = CameraCore(trial, args.size, calibration, args.hfov_deg, args.encoding, args.crop_square)
    with zs.open_session(conf, stop) as session:
        svc = CameraService(session, keys, core, args.source, source, args.rate, args.loop)
        log.info("camera up: %s %r at %s, trial %r, %s, publishing %s", source.kind, args.source,
                 f"{svc.rate_hz:g} Hz" if svc.rate_hz else "the source's pace", trial,
                 f"calibration {args.calibration}" if calibration else f"pinhole hfov {args.hfov_deg:g} deg",
                 keys.camera_frame)
        svc.run(stop)
        stop.wait(LINGER_S)
        log.info("camera stopped: %d frames published, %d pictures dropped, %d losses", svc.published, svc.bad,
                 svc.losses)
        svc.source.close()
    return 0


if __name__ == "__main__":
    a = parse_args()
    zs.setup_logging(a.log_level, "camera")
    raise SystemExit(main(a))
