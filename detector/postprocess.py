"""Raw head outputs -> confident, non-overlapping boxes, as numpy arrays.

Hot path per frame: threshold the class logits of all anchors (one vectorised
comparison), decode the DFL distances of the survivors only, then run OpenCV's
C++ NMS. No Python loop runs over boxes.
"""
from __future__ import annotations

import math

import cv2
import numpy as np
import torch

from detector.model import STRIDES, distances_to_xyxy, dfl_distances, flatten_outputs

MAX_CANDIDATES = 1000  # boxes handed to NMS per image at most; bounds its time
MAX_DETECTIONS = 100   # boxes returned per image at most


def _logit(p: float) -> float:
    """The class logit at which sigmoid reaches ``p``; thresholding logits skips a sigmoid over all anchors."""
    if p <= 0.0:
        return -math.inf
    if p >= 1.0:
        return math.inf
    return math.log(p / (1.0 - p))


def _select(cls_logits: torch.Tensor, conf_threshold: float, max_candidates: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices and confidences (0..1) of one image's anchors above the threshold, at most ``max_candidates``."""
    best = cls_logits.amax(-1)  # class-agnostic: the output has no class column
    idx = torch.nonzero(best > _logit(conf_threshold)).squeeze(1)
    if idx.numel() > max_candidates:
        idx = idx[best[idx].topk(max_candidates).indices]
    return idx, best[idx].sigmoid()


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


def postprocess(
    outputs: list[torch.Tensor],
    *,
    reg_max: int = 16,
    strides: tuple[int, ...] = STRIDES,
    conf_threshold: float = 0.25,
    nms_iou: float = 0.5,
    max_candidates: int = MAX_CANDIDATES,
    max_det: int = MAX_DETECTIONS,
) -> list[np.ndarray]:
    """Detections of each image of a batch of raw head outputs.

    Args:
        outputs: raw per-level head outputs (see :mod:`detector.model`).
        conf_threshold: minimum class confidence, 0..1.
        nms_iou: IoU above which a lower-scored box is suppressed, 0..1.
    Returns:
        One float32 array ``(N, 5)`` per image: ``[u, v, w, h, conf]`` with the box
        centre (u, v) and size (w, h) in input-image px, sorted by conf descending.
    """
    dist, cls, points, stride_col = flatten_outputs(outputs, reg_max, strides)
    results = []
    for b in range(dist.shape[0]):  # loop over images, not boxes
        idx, conf = _select(cls[b], conf_threshold, max_candidates)
        xyxy = distances_to_xyxy(dfl_distances(dist[b, idx], reg_max) * stride_col[idx], points[idx])
        xyxy_np, conf_np = xyxy.detach().float().cpu().numpy(), conf.detach().float().cpu().numpy()
        keep = nms_xyxy(xyxy_np, conf_np, nms_iou, max_det)
        results.append(xyxy_to_uvwh(xyxy_np[keep], conf_np[keep]))
    return results


def xyxy_to_uvwh(xyxy: np.ndarray, conf: np.ndarray) -> np.ndarray:
    """``(N, 4)`` corner boxes + ``(N,)`` confidences -> ``(N, 5)`` [u, v, w, h, conf], same px."""
    out = np.empty((len(xyxy), 5), dtype=np.float32)
    out[:, 0:2] = (xyxy[:, 0:2] + xyxy[:, 2:4]) * 0.5
    out[:, 2:4] = xyxy[:, 2:4] - xyxy[:, 0:2]
    out[:, 4] = conf
    return out
