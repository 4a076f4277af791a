"""Camera core: a picture from a real source in, a Frame out (no Zenoh, no clock).

Each picture goes through the same steps, in order:

1. **undistort** (with a calibration): OpenCV's pinhole + distortion model,
   remapped onto the calibration's own camera matrix, so the undistorted
   picture keeps the calibrated focal lengths and principal point;
2. **crop** (``--crop-square``, optional) to the centred square, since the
   experts were trained on square frames: the principal point shifts;
3. **resize** to ``--size`` (optional): the intrinsics scale with it;
4. **publish**: a :class:`common.messages.Frame` in RGB with the frame's
   ``fx, fy, cx, cy`` (px), its ``seq`` (0, 1, 2, ... over the whole run,
   loops included) and ``t`` (s since the first frame).

Without a calibration the intrinsics come from a horizontal field of view
(``hfov_deg``; 90 deg is the sim's camera) and the image centre.

A calibration file is OpenCV's: a YAML/XML ``cv::FileStorage`` (as written by
OpenCV's calibration sample) or a JSON file, each with ``camera_matrix``
(3x3), ``distortion_coefficients`` (4, 5, 8, 12 or 14 numbers; JSON may say
``dist_coeffs``) and ``image_width`` / ``image_height`` (px: the size it was
calibrated at; a picture of another size scales the matrix).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from common.messages import Frame

DIST_LENGTHS = (4, 5, 8, 12, 14)  # the distortion models OpenCV knows


class CalibrationError(ValueError):
    """A calibration file that cannot be used; ``str()`` names the file and the reason."""


@dataclass(frozen=True)
class Calibration:
    """Pinhole intrinsics ``K`` (3x3, px) and distortion ``dist`` at ``width`` x ``height`` px."""

    K: np.ndarray
    dist: np.ndarray
    width: int
    height: int

    def scaled(self, width: int, height: int) -> "Calibration":
        """The same camera at another resolution (the matrix scales; distortion does not)."""
        if (width, height) == (self.width, self.height):
            return self
        sx, sy = width / self.width, height / self.height
        K = self.K.copy()
        K[0, [0, 2]] *= sx
        K[1, [1, 2]] *= sy
        return Calibration(K, self.dist, width, height)


def load_calibration(path: str | Path) -> Calibration:
    """Read an OpenCV calibration file (YAML/XML FileStorage or JSON); CalibrationError if unusable."""
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"--calibration: no such file {str(path)!r}")
    if path.suffix.lower() == ".json":
        fields = _json_fields(path)
    else:
        fields = _storage_fields(path)
    return _check(path, *fields)


def _json_fields(path: Path):
    try:
        d = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise CalibrationError(f"--calibration {path}: not JSON ({e})") from None
    if not isinstance(d, dict):
        raise CalibrationError(f"--calibration {path}: expected a JSON object")
    dist = d.get("distortion_coefficients", d.get("dist_coeffs"))
    return d.get("camera_matrix"), dist, d.get("image_width"), d.get("image_height")


def _storage_fields(path: Path):
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except cv2.error:
        fs = None
    if fs is None or not fs.isOpened():
        raise CalibrationError(f"--calibration {path}: not an OpenCV YAML/XML file")
    try:
        def matrix(name):
            n = fs.getNode(name)
            return None if n.empty() else n.mat()

        def number(name):
            n = fs.getNode(name)
            return n.real() if n.isInt() or n.isReal() else None
        return matrix("camera_matrix"), matrix("distortion_coefficients"), number("image_width"), number("image_height")
    finally:
        fs.release()


def _check(path: Path, K, dist, width, height) -> Calibration:
    where = f"--calibration {path}"
    try:
        K = np.asarray(K, dtype=np.float64)
        dist = np.asarray(dist, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise CalibrationError(f"{where}: camera_matrix and distortion_coefficients must be numbers") from None
    if K.shape != (3, 3) or not np.isfinite(K).all():
        raise CalibrationError(f"{where}: camera_matrix must be 3x3 finite numbers, got shape {K.shape}")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise CalibrationError(f"{where}: camera_matrix focal lengths must be positive, got {K[0, 0]}, {K[1, 1]}")
    if dist.size not in DIST_LENGTHS or not np.isfinite(dist).all():
        raise CalibrationError(f"{where}: distortion_coefficients must be {DIST_LENGTHS} finite numbers, "
                               f"got {dist.size}")
    for name, v in (("image_width", width), ("image_height", height)):
        if v is None or not float(v).is_integer() or not 0 < v <= Frame.MAX_SIDE:
            raise CalibrationError(f"{where}: {name} must be a whole number of px in 1..{Frame.MAX_SIDE}, got {v}")
    return Calibration(K, dist, int(width), int(height))


def pinhole(width: int, height: int, hfov_deg: float) -> tuple[float, float, float, float]:
    """``fx, fy, cx, cy`` (px) of an ideal camera with square pixels and a horizontal FOV."""
    fx = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
    return fx, fx, width / 2, height / 2


class CameraCore:
    """Pictures (BGR, as OpenCV reads them) in, Frames out.

    ``size``: output ``(width, height)`` px, or None to keep the source's.
    ``calibration``: undistort with it (None: take the picture as a pinhole of
    ``hfov_deg``). ``encoding``: the Frame's, ``rgb8`` or ``jpeg``.
    ``crop_square``: keep the centred square of each picture (before resizing).
    """

    def __init__(self, trial: str, size: tuple[int, int] | None = None, calibration: Calibration | None = None,
                 hfov_deg: float = 90.0, encoding: str = "rgb8", crop_square: bool = False):
        if encoding not in Frame.ENCODINGS:
            raise ValueError(f"encoding {encoding!r}: expected one of {Frame.ENCODINGS}")
        if not 0 < hfov_deg < 180:
            raise ValueError(f"hfov_deg {hfov_deg}: must be in (0, 180)")
        self.trial, self.size, self.calibration = trial, size, calibration
        self.hfov_deg, self.encoding, self.crop_square = hfov_deg, encoding, crop_square
        self.seq = 0
        self._maps: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, Calibration]] = {}

    def update(self, bgr: np.ndarray, t: float) -> Frame:
        """The Frame of one picture at ``t`` s; ValueError for a picture that is not an image."""
        if not isinstance(bgr, np.ndarray) or bgr.dtype != np.uint8 or bgr.ndim != 3 or bgr.shape[2] != 3:
            raise ValueError(f"picture: expected an HxWx3 uint8 image, got {getattr(bgr, 'shape', type(bgr))}")
        h, w = bgr.shape[:2]
        if not (0 < w <= Frame.MAX_SIDE and 0 < h <= Frame.MAX_SIDE):
            raise ValueError(f"picture: {w}x{h} outside 1..{Frame.MAX_SIDE} px")
        img, (fx, fy, cx, cy) = self._undistort(bgr)
        if self.crop_square and w != h:
            side = min(w, h)
            x0, y0 = (w - side) // 2, (h - side) // 2
            img, cx, cy, w, h = img[y0:y0 + side, x0:x0 + side], cx - x0, cy - y0, side, side
        if self.size is not None and self.size != (w, h):
            ow, oh = self.size
            img = cv2.resize(img, (ow, oh), interpolation=cv2.INTER_AREA if ow < w else cv2.INTER_LINEAR)
            sx, sy = ow / w, oh / h
            fx, cx, fy, cy = fx * sx, cx * sx, fy * sy, cy * sy
        rgb = np.ascontiguousarray(img[..., ::-1])
        frame = Frame.from_image(rgb, self.encoding, seq=self.seq, t=t, trial=self.trial, fx=fx, fy=fy, cx=cx, cy=cy)
        self.seq += 1
        return frame

    def _undistort(self, bgr: np.ndarray):
        h, w = bgr.shape[:2]
        if self.calibration is None:
            return bgr, pinhole(w, h, self.hfov_deg)
        if (w, h) not in self._maps:
            cal = self.calibration.scaled(w, h)
            m1, m2 = cv2.initUndistortRectifyMap(cal.K, cal.dist, None, cal.K, (w, h), cv2.CV_16SC2)
            self._maps[(w, h)] = (m1, m2, cal)
        m1, m2, cal = self._maps[(w, h)]
        img = cv2.remap(bgr, m1, m2, cv2.INTER_LINEAR)
        return img, (cal.K[0, 0], cal.K[1, 1], cal.K[0, 2], cal.K[1, 2])
