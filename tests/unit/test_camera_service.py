"""services.camera's core and sources: calibration files, intrinsics, undistortion, a lost live source.

The camera through the experts and fusion as real processes: tests/live/test_camera_service.py.
"""
from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from common.keys import Keys
from common.messages import Event, Frame
from services.camera.__main__ import CameraService
from services.camera.core import CalibrationError, Calibration, CameraCore, load_calibration, pinhole
from services.camera.sources import FolderSource, SourceError, kind_of, open_source

NAMESPACE = "test/cam"
KEYS = Keys(NAMESPACE)


# ----------------------------------------------------------------- calibration and intrinsics


def _write_yaml(path: Path, K, dist, w, h) -> None:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", w)
    fs.write("image_height", h)
    fs.write("camera_matrix", np.asarray(K, float))
    fs.write("distortion_coefficients", np.asarray(dist, float).reshape(1, -1))
    fs.release()


K640 = [[500.0, 0.0, 330.0], [0.0, 505.0, 238.0], [0.0, 0.0, 1.0]]
DIST = [-0.25, 0.08, 0.001, -0.002, 0.0]


def test_calibration_reads_opencv_yaml_and_json_alike(tmp_path):
    _write_yaml(tmp_path / "cam.yaml", K640, DIST, 640, 480)
    (tmp_path / "cam.json").write_text(json.dumps({"camera_matrix": K640, "dist_coeffs": DIST,
                                                   "image_width": 640, "image_height": 480}))
    a, b = load_calibration(tmp_path / "cam.yaml"), load_calibration(tmp_path / "cam.json")
    for c in (a, b):
        np.testing.assert_allclose(c.K, K640)
        np.testing.assert_allclose(c.dist, DIST)
        assert (c.width, c.height) == (640, 480)


@pytest.mark.parametrize("content, says", [
    ("{not json", "not JSON"),
    (json.dumps({"camera_matrix": [[1, 0], [0, 1]], "dist_coeffs": DIST, "image_width": 640, "image_height": 480}),
     "3x3"),
    (json.dumps({"camera_matrix": K640, "dist_coeffs": [0.1, 0.2], "image_width": 640, "image_height": 480}),
     "distortion_coefficients"),
    (json.dumps({"camera_matrix": K640, "dist_coeffs": DIST, "image_height": 480}), "image_width"),
    (json.dumps({"camera_matrix": [[-5, 0, 1], [0, 5, 1], [0, 0, 1]], "dist_coeffs": DIST, "image_width": 640,
                 "image_height": 480}), "positive"),
])
def test_a_bad_calibration_file_is_refused_in_one_line_naming_it(tmp_path, content, says):
    f = tmp_path / "bad.json"
    f.write_text(content)
    with pytest.raises(CalibrationError) as e:
        load_calibration(f)
    assert says in str(e.value) and str(f) in str(e.value) and "\n" not in str(e.value)


def test_without_calibration_the_intrinsics_are_a_pinhole_of_the_field_of_view():
    frame = CameraCore("t", hfov_deg=90.0).update(np.zeros((300, 400, 3), np.uint8), 0.0)
    assert (frame.fx, frame.fy, frame.cx, frame.cy) == pytest.approx((200.0, 200.0, 200.0, 150.0))
    assert pinhole(448, 448, 90.0) == pytest.approx((224.0, 224.0, 224.0, 224.0))


def test_resizing_scales_the_intrinsics_and_seq_counts_frames():
    cal = Calibration(np.asarray(K640), np.zeros(5), 640, 480)
    core = CameraCore("t", size=(320, 240), calibration=cal)
    frames = [core.update(np.full((480, 640, 3), 90, np.uint8), k * 0.1) for k in range(3)]
    f = frames[-1]
    assert (f.width, f.height, len(f.data)) == (320, 240, 320 * 240 * 3)
    assert (f.fx, f.fy, f.cx, f.cy) == pytest.approx((250.0, 252.5, 165.0, 119.0))
    assert [g.seq for g in frames] == [0, 1, 2] and f.trial == "t"
    Frame.decode(f.encode(), "k")  # a valid message


def test_a_square_crop_shifts_the_principal_point_before_the_resize():
    cal = Calibration(np.asarray(K640), np.zeros(5), 640, 480)
    img = np.zeros((480, 640, 3), np.uint8)
    img[:, 80] = img[:, 559] = 255  # the crop's first and last columns
    f = CameraCore("t", size=(240, 240), calibration=cal, crop_square=True).update(img, 0.0)
    assert (f.width, f.height) == (240, 240)
    assert (f.fx, f.fy, f.cx, f.cy) == pytest.approx((250.0, 252.5, 125.0, 119.0))
    cols = f.image()[..., 0].max(axis=0)
    assert cols[0] > 100 and cols[-1] > 100 and cols[120] == 0


def test_undistortion_moves_a_point_where_the_lens_model_says():
    """A white dot drawn where the lens puts a ray lands, after undistortion, where a pinhole of K puts it."""
    cal = Calibration(np.asarray(K640), np.asarray(DIST), 640, 480)
    ideal = np.array([[[560.0, 420.0]]])  # undistorted pixel, near a corner where distortion is large
    ray = cv2.undistortPoints(ideal, cal.K, None)  # normalised coordinates of that pixel
    seen = cv2.projectPoints(np.array([[ray[0, 0, 0], ray[0, 0, 1], 1.0]]), np.zeros(3), np.zeros(3), cal.K, cal.dist)[0]
    img = np.zeros((480, 640, 3), np.uint8)
    cv2.circle(img, tuple(int(round(v)) for v in seen[0, 0]), 3, (255, 255, 255), -1)
    frame = CameraCore("t", calibration=cal).update(img, 0.0)
    grey = frame.image()[..., 0].astype(float)
    v, u = np.unravel_index(np.argmax(cv2.GaussianBlur(grey, (9, 9), 0)), grey.shape)
    assert abs(u - ideal[0, 0, 0]) <= 2 and abs(v - ideal[0, 0, 1]) <= 2
    assert (frame.fx, frame.cx) == (500.0, 330.0)  # undistorted onto the calibration's own matrix


def test_a_calibration_at_another_resolution_is_scaled_to_the_picture():
    cal = Calibration(np.asarray(K640), np.zeros(5), 640, 480)
    f = CameraCore("t", calibration=cal).update(np.zeros((240, 320, 3), np.uint8), 0.0)
    assert (f.fx, f.fy, f.cx, f.cy) == pytest.approx((250.0, 252.5, 165.0, 119.0))


def test_a_picture_that_is_not_an_image_is_a_value_error():
    with pytest.raises(ValueError, match="HxWx3 uint8"):
        CameraCore("t").update(np.zeros((10, 10), np.float32), 0.0)


# ----------------------------------------------------------------- sources


def test_source_kinds_from_the_text_of_source(tmp_path):
    (tmp_path / "v.avi").write_bytes(b"x")
    assert kind_of(str(tmp_path)) == "folder"
    assert kind_of(str(tmp_path / "v.avi")) == "file"
    assert kind_of("0") == "device"
    assert kind_of("rtsp://127.0.0.1:8554/cam") == "stream" and kind_of("http://127.0.0.1/x.mjpg") == "stream"
    with pytest.raises(SourceError, match="no such file"):
        kind_of(str(tmp_path / "missing.mp4"))


def test_a_folder_plays_its_images_in_name_order_and_skips_what_does_not_decode(tmp_path):
    for k in (2, 0, 1):
        cv2.imwrite(str(tmp_path / f"img_{k}.png"), np.full((8, 8, 3), 10 * k, np.uint8))
    (tmp_path / "img_15.jpg").write_bytes(b"not a jpeg")
    src = open_source(str(tmp_path))
    assert isinstance(src, FolderSource) and not src.live
    values = []
    while (img := src.read()) is not None:
        values.append(int(img[0, 0, 0]))
    assert values == [0, 10, 20]
    src.rewind()
    assert int(src.read()[0, 0, 0]) == 0


def test_an_empty_folder_or_a_file_opencv_cannot_open_is_refused(tmp_path):
    with pytest.raises(SourceError, match="no images"):
        open_source(str(tmp_path))
    (tmp_path / "junk.mp4").write_bytes(b"\0" * 100)
    with pytest.raises(SourceError, match="could not open"):
        open_source(str(tmp_path / "junk.mp4"))


class _Pub:
    def __init__(self):
        self.sent: list[bytes] = []

    def put(self, payload: bytes) -> None:
        self.sent.append(payload)


class _Session:
    """Just enough of a Zenoh session for the camera's shell."""

    def __init__(self):
        self.pubs: dict[str, _Pub] = {}

    def declare_publisher(self, key):
        return self.pubs.setdefault(key, _Pub())

    def liveliness(self):
        return self

    def declare_token(self, key):
        return key


class _Flaky:
    """A live source that gives two pictures, then loses its link."""

    kind, live, fps = "stream", True, 0.0

    def __init__(self):
        self.left = 2

    def read(self):
        self.left -= 1
        return np.zeros((4, 4, 3), np.uint8) if self.left >= 0 else None

    def close(self):
        pass


def test_a_lost_live_source_is_an_event_and_is_reopened(monkeypatch):
    import services.camera.__main__ as shell

    opened = []

    def fake_open(spec):
        opened.append(spec)
        if len(opened) < 3:
            raise SourceError(f"--source {spec!r}: not up yet")
        return _Flaky()

    monkeypatch.setattr(shell, "open_source", fake_open)
    monkeypatch.setattr(shell, "BACKOFF_S", (0.01, 0.02))
    session, stop = _Session(), threading.Event()
    svc = CameraService(session, KEYS, CameraCore("t"), "rtsp://cam", _Flaky(), 0.0, False)
    worker = threading.Thread(target=svc.run, args=(stop,), daemon=True)
    worker.start()
    deadline = time.monotonic() + 10
    while svc.published < 4 and time.monotonic() < deadline:
        time.sleep(0.01)
    stop.set()
    worker.join(5)
    kinds = [Event.decode(p).kind for p in session.pubs[KEYS.camera_event].sent]
    assert kinds[:3] == ["source_lost", "source_back", "source_lost"], kinds
    assert svc.published >= 4 and len(opened) >= 3  # two failed tries, then it answered


# ----------------------------------------------------------------- live: video -> camera -> experts -> fusion
