"""Inference helpers every backend shares, in numpy and OpenCV only (no torch).

The torch expert (detector.expert) and the exported ones (detector.backends)
take their frame checks, resize, NMS and box scaling from here, so the pieces
that decide which boxes come out are one implementation. :func:`decode` is
the numpy twin of :func:`detector.postprocess.postprocess` for one image: the
same threshold on logits, DFL expectation, anchor points and NMS, computed
with numpy's float32 kernels (equal to torch's within float rounding,
tests/training/test_backends.py); the torch path keeps its own so that its
outputs stay bit-for-bit what they were.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

EXPERT_INPUT_SIZE = {"near": 512, "far": 832}  # network input side per expert, px
STRIDES = (8, 16, 32)  # px of input per head cell, finest level first (detector.model's too)
MAX_CANDIDATES = 1000  # boxes handed to NMS per image at most; bounds its time
MAX_DETECTIONS = 100   # boxes returned per image at most


def validate_frame(image_rgb) -> None:
    """Raise ValueError unless ``image_rgb`` is a non-empty HxWx3 uint8 array."""
    if not isinstance(image_rgb, np.ndarray):
        raise ValueError(f"image must be a numpy array, got {type(image_rgb).__name__}")
    if image_rgb.ndim != 3 or image_rgb.shape[2] != 3:
        raise ValueError(f"image must have shape (H, W, 3), got {image_rgb.shape}")
    if image_rgb.dtype != np.uint8:
        raise ValueError(f"image must be uint8, got {image_rgb.dtype}")
    if image_rgb.shape[0] == 0 or image_rgb.shape[1] == 0:
        raise ValueError(f"image is empty: shape {image_rgb.shape}")


def resize(image_rgb: np.ndarray, input_size: int) -> np.ndarray:
    """The frame resized to the square network input, ``cv2.INTER_LINEAR``, aspect ratio not kept."""
    return cv2.resize(image_rgb, (input_size, input_size), interpolation=cv2.INTER_LINEAR)


def preprocess_nchw(image_rgb: np.ndarray, input_size: int) -> np.ndarray:
    """``(1, 3, S, S)`` contiguous float32 in 0..1: the values of detector.expert.preprocess, NCHW memory."""
    x = resize(image_rgb, input_size).transpose(2, 0, 1)[None].astype(np.float32, order="C")  # NCHW memory
    x /= np.float32(255.0)  # a division, as torch's: x * (1/255) rounds differently
    return x


def scale_boxes(boxes: np.ndarray, input_size: int, frame_hw: tuple[int, int]) -> np.ndarray:
    """``(N, 5)`` [u, v, w, h, conf] (or ``(N, 6)`` with sigma) from network-input px to frame px
    (in place, returned)."""
    sy, sx = frame_hw[0] / input_size, frame_hw[1] / input_size
    boxes[:, [0, 2]] *= sx
    boxes[:, [1, 3]] *= sy
    if boxes.shape[1] > 5:
        boxes[:, 5] *= np.float32(math.sqrt(sx * sy))
    return boxes


def window_at(frame_hw: tuple[int, int], centre_uv, window_input: int, input_size: int) -> tuple[int, int, int, int]:
    """``(x0, y0, w, h)`` in frame px: the window around ``centre_uv`` that a network of side ``window_input``
    reads so that the pad keeps the scale it has in the whole frame at ``input_size`` (each side of the frame
    times ``window_input / input_size``), moved inside the frame where the centre is near an edge."""
    fh, fw = frame_hw
    w = min(fw, max(1, round(window_input * fw / input_size)))
    h = min(fh, max(1, round(window_input * fh / input_size)))
    x0 = min(max(round(float(centre_uv[0]) - w / 2), 0), fw - w)
    y0 = min(max(round(float(centre_uv[1]) - h / 2), 0), fh - h)
    return int(x0), int(y0), int(w), int(h)


class WindowInputError(ValueError):
    """A window input the expert cannot run (EXPERT_WINDOW_INPUT)."""


def check_window_input(window_input: int, input_size: int, backend: str) -> int:
    """``window_input`` (0: none) if ``backend`` can run a window of that side for an expert of ``input_size``,
    else WindowInputError naming why: a positive multiple of 32 below the input; ONNX Runtime runs the exported
    file's fixed input only."""
    window_input = int(window_input)
    if not window_input:
        return 0
    if window_input % 32 or not 0 < window_input < input_size:
        raise WindowInputError(f"window input {window_input} px: expected a multiple of 32 below the expert's "
                               f"input {input_size} px")
    if backend == "onnxruntime":
        raise WindowInputError("a window needs the openvino or torch backend (onnxruntime runs the exported "
                               "file's fixed input only)")
    return window_input


def network_for(window, whole: tuple, windowed: tuple) -> tuple:
    """``(net, input side)`` that reads ``window``: ``whole`` for the whole frame (None), else ``windowed``,
    which an expert without a window input (its net None) cannot give: ValueError."""
    if window is None:
        return whole
    if windowed[0] is None:
        raise ValueError("a window was given, but this expert has no window network (window_input 0)")
    return windowed


def window_view(image_rgb: np.ndarray, window: tuple[int, int, int, int] | None) -> np.ndarray:
    """The part of the frame a detection reads: all of it, or ``window``'s pixels (a view, not a copy)."""
    if window is None:
        return image_rgb
    x0, y0, w, h = window
    return image_rgb[y0:y0 + h, x0:x0 + w]


def shift_boxes(boxes: np.ndarray, window: tuple[int, int, int, int] | None) -> np.ndarray:
    """Boxes in ``window`` px moved to frame px (in place, returned)."""
    if window is not None:
        boxes[:, 0] += window[0]
        boxes[:, 1] += window[1]
    return boxes


def centre_sigma(probs: np.ndarray, stride: np.ndarray) -> np.ndarray:
    """``(n,)`` the box centre's standard deviation, px, from each side's DFL distribution ``probs``
    ``(n, 4, reg_max)``: u = (x1 + x2) / 2 has variance (var_l + var_r) / 4 (sides independent), v likewise;
    the mean of the two: ``sqrt((var_l + var_t + var_r + var_b) / 8) * stride``. The head predicts it with
    every box: an uncertainty at no extra network cost."""
    bins = np.arange(probs.shape[-1], dtype=np.float32)
    mean = probs @ bins
    var = probs @ (bins * bins) - mean * mean
    return np.sqrt(np.maximum(var, 0.0).sum(-1) / 8.0) * stride[:, 0]


def logit(p: float) -> float:
    """The class logit at which sigmoid reaches ``p``; thresholding logits skips a sigmoid over all anchors."""
    if p <= 0.0:
        return -math.inf
    if p >= 1.0:
        return math.inf
    return math.log(p / (1.0 - p))


def nms_xyxy(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float, max_det: int = MAX_DETECTIONS) -> np.ndarray:
    """Indices of the boxes kept by greedy NMS, highest score first.

    Args:
        boxes: ``(N, 4)`` x1, y1, x2, y2 in px.
        scores: ``(N,)`` confidences 0..1.
        iou_threshold: a box overlapping a kept one by more than this IoU is dropped.
    """
    if len(boxes) == 0:
        return np.zeros(0, dtype=np.int64)
    xywh = np.concatenate((boxes[:, :2], boxes[:, 2:] - boxes[:, :2]), 1).astype(np.float32)
    keep = cv2.dnn.NMSBoxes(xywh, scores.astype(np.float32), 0.0, float(iou_threshold), top_k=int(max_det))
    keep = np.asarray(keep, dtype=np.int64).reshape(-1)  # OpenCV returns () when nothing is kept
    return keep[np.argsort(-scores[keep], kind="stable")]


def xyxy_to_uvwh(xyxy: np.ndarray, conf: np.ndarray) -> np.ndarray:
    """``(N, 4)`` corner boxes + ``(N,)`` confidences -> ``(N, 5)`` [u, v, w, h, conf], same px."""
    out = np.empty((len(xyxy), 5), dtype=np.float32)
    out[:, 0:2] = (xyxy[:, 0:2] + xyxy[:, 2:4]) * 0.5
    out[:, 2:4] = xyxy[:, 2:4] - xyxy[:, 0:2]
    out[:, 4] = conf
    return out


# --------------------------------------------------------------------------- numpy decoding


def decode(
    levels: list[np.ndarray],
    *,
    reg_max: int,
    strides: tuple[int, ...] = STRIDES,
    conf_threshold: float = 0.25,
    nms_iou: float = 0.5,
    max_candidates: int = MAX_CANDIDATES,
    max_det: int = MAX_DETECTIONS,
    with_sigma: bool = False,
) -> np.ndarray:
    """Detections of one image from its raw head outputs (the layout of detector.model's docstring).

    Args:
        levels: per-level float32 arrays ``(1, 4*reg_max + nc, H/s, W/s)``, finest first.
        with_sigma: add a sixth column, the centre's standard deviation (:func:`centre_sigma`), px.
    Returns:
        float32 ``(N, 5)`` ``[u, v, w, h, conf]`` (``(N, 6)`` with sigma) in input px, by conf descending.
    """
    nb = 4 * reg_max
    flat = [lv[0].reshape(lv.shape[1], -1) for lv in levels]  # (C, H*W) views: no copy of the big maps
    starts = np.cumsum([0] + [f.shape[1] for f in flat])
    best = np.concatenate([f[nb:].max(0) for f in flat])  # class-agnostic: the output has no class column
    idx = np.flatnonzero(best > np.float32(logit(conf_threshold)))
    if len(idx) > max_candidates:
        idx = idx[np.argsort(-best[idx], kind="stable")[:max_candidates]]
    dist, points, stride = _gather(flat, levels, starts, idx, nb, strides)
    conf = (1.0 / (1.0 + np.exp(-best[idx]))).astype(np.float32)
    probs = _dfl_probs(dist, reg_max)
    xyxy = _dfl_xyxy(probs, reg_max, stride, points)
    keep = nms_xyxy(xyxy, conf, nms_iou, max_det)
    out = xyxy_to_uvwh(xyxy[keep], conf[keep])
    if with_sigma:
        out = np.concatenate([out, centre_sigma(probs[keep], stride[keep])[:, None].astype(np.float32)], 1)
    return out


def _gather(flat, levels, starts, idx, nb: int, strides) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The distance logits ``(n, nb)``, anchor points ``(n, 2)`` px and strides ``(n, 1)`` of anchors ``idx``."""
    level = np.searchsorted(starts, idx, side="right") - 1
    dist = np.empty((len(idx), nb), np.float32)
    points = np.empty((len(idx), 2), np.float32)
    stride = np.empty((len(idx), 1), np.float32)
    for i, (f, lv, s) in enumerate(zip(flat, levels, strides)):
        m = level == i
        local = idx[m] - starts[i]
        dist[m] = f[:nb, local].T
        y, x = np.divmod(local, lv.shape[3])  # row-major cells, as detector.model.make_anchors
        points[m, 0], points[m, 1] = (x + 0.5) * s, (y + 0.5) * s  # cell centres: exact in float32
        stride[m] = s
    return dist, points, stride


def _dfl_probs(dist: np.ndarray, reg_max: int) -> np.ndarray:
    """``(n, 4, reg_max)`` each side's softmax over its distance bins."""
    d = dist.reshape(-1, 4, reg_max)
    e = np.exp(d - d.max(-1, keepdims=True))
    return e / e.sum(-1, keepdims=True)


def _dfl_xyxy(probs: np.ndarray, reg_max: int, stride: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Corner boxes ``(n, 4)`` px: the expected bin of each side's softmax, times the stride, around the point."""
    ltrb = probs @ np.arange(reg_max, dtype=np.float32) * stride
    return np.concatenate((points - ltrb[:, :2], points + ltrb[:, 2:]), 1)
