"""Where pictures come from: a video file, a folder of images, a V4L2 device, a stream.

``open_source(spec)`` picks the kind from the text of ``--source``:

| spec                               | kind     | read with                                  |
|------------------------------------|----------|--------------------------------------------|
| a folder                           | folder   | ``cv2.imread`` of its images, name order   |
| an existing file                   | file     | ``cv2.VideoCapture`` (FFmpeg)              |
| digits, e.g. ``0``                 | device   | ``cv2.VideoCapture(index)`` (V4L2)         |
| ``rtsp://``, ``http(s)://``, ...   | stream   | ``cv2.VideoCapture(url)`` (FFmpeg)         |
| text with `` ! ``                  | pipeline | ``cv2.VideoCapture(text, CAP_GSTREAMER)``, where OpenCV was built with GStreamer |

A file or folder *ends*; a device, stream or pipeline is *live*: a failed
read means the link is lost, and the service reopens it with back-off.
"""
from __future__ import annotations

import logging
import re
from pathlib import Path

import cv2
import numpy as np

log = logging.getLogger("camera")

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm")
_URL = re.compile(r"^[a-z][a-z0-9+.-]*://", re.I)


class SourceError(RuntimeError):
    """A source that cannot be opened; ``str()`` names it and the reason."""


class FolderSource:
    """The images of a folder in file-name order (a picture that does not decode is skipped, logged)."""

    kind, live = "folder", False

    def __init__(self, path: Path):
        self.path = path
        self.files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not self.files:
            raise SourceError(f"--source {str(path)!r}: folder holds no images ({', '.join(IMAGE_SUFFIXES)})")
        self.fps = 0.0  # a folder has no rate of its own
        self._next = 0

    def read(self) -> np.ndarray | None:
        while self._next < len(self.files):
            f = self.files[self._next]
            self._next += 1
            img = cv2.imread(str(f), cv2.IMREAD_COLOR)
            if img is not None:
                return img
            log.warning("%s: not an image OpenCV can read, skipped", f)
        return None

    def rewind(self) -> None:
        self._next = 0

    def close(self) -> None:
        pass


class CaptureSource:
    """Anything ``cv2.VideoCapture`` opens: a file, a device index, a URL, a GStreamer pipeline."""

    def __init__(self, spec: str, kind: str):
        self.spec, self.kind = spec, kind
        self.live = kind != "file"
        self.cap = _capture(spec, kind)
        if not self.cap.isOpened():
            self.cap.release()
            raise SourceError(f"--source {spec!r}: OpenCV could not open this {kind}")
        fps = self.cap.get(cv2.CAP_PROP_FPS)
        self.fps = float(fps) if np.isfinite(fps) and 0 < fps <= 1000 else 0.0

    def read(self) -> np.ndarray | None:
        try:
            ok, img = self.cap.read()
        except cv2.error as e:
            log.warning("%s: read failed: %s", self.spec, str(e).splitlines()[0])
            return None
        return img if ok and img is not None else None

    def rewind(self) -> None:
        if not self.cap.set(cv2.CAP_PROP_POS_FRAMES, 0):  # some containers cannot seek: reopen instead
            self.cap.release()
            self.cap = _capture(self.spec, self.kind)

    def close(self) -> None:
        self.cap.release()


def _capture(spec: str, kind: str) -> cv2.VideoCapture:
    if kind == "device":
        return cv2.VideoCapture(int(spec))
    if kind == "pipeline":
        return cv2.VideoCapture(spec, cv2.CAP_GSTREAMER)
    return cv2.VideoCapture(spec)


def kind_of(spec: str) -> str:
    """The kind of source ``spec`` names (see the module table); SourceError if it names none."""
    spec = spec.strip()
    if not spec:
        raise SourceError("--source: empty")
    if " ! " in spec:
        if not has_gstreamer():
            raise SourceError(f"--source {spec!r}: a GStreamer pipeline, but this OpenCV was built without GStreamer")
        return "pipeline"
    if spec.isdigit():
        return "device"
    if _URL.match(spec):
        return "stream"
    p = Path(spec)
    if p.is_dir():
        return "folder"
    if p.is_file():
        return "file"
    raise SourceError(f"--source {spec!r}: no such file or folder, and not a device index, URL or pipeline")


def has_gstreamer() -> bool:
    info = cv2.getBuildInformation()
    return bool(re.search(r"GStreamer:\s+YES", info))


def open_source(spec: str):
    """Open ``spec`` as a :class:`FolderSource` or :class:`CaptureSource`; SourceError if it cannot be."""
    kind = kind_of(spec)
    if kind == "folder":
        return FolderSource(Path(spec))
    return CaptureSource(spec.strip(), kind)
