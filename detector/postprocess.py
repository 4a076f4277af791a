"""Raw head outputs -> confident, non-overlapping boxes, as numpy arrays.

Hot path per frame: threshold the class logits of all anchors (one vectorised
comparison), decode the DFL distances of the survivors only, then run OpenCV's
C++ NMS. No Python loop runs over boxes. The numpy pieces (NMS, box layout) are
detector.inference's, shared with the exported backends.
"""
from __future__ import annotations

import numpy as np
import torch

from detector.inference import MAX_CANDIDATES, MAX_DETECTIONS, centre_sigma, logit, nms_xyxy, xyxy_to_uvwh
from detector.model import STRIDES, distances_to_xyxy, dfl_distances, flatten_outputs

__all__ = ["MAX_CANDIDATES", "MAX_DETECTIONS", "nms_xyxy", "postprocess", "xyxy_to_uvwh"]


def _select(cls_logits: torch.Tensor, conf_threshold: float, max_candidates: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices and confidences (0..1) of one image's anchors above the threshold, at most ``max_candidates``."""
    best = cls_logits.amax(-1)  # class-agnostic: the output has no class column
    idx = torch.nonzero(best > logit(conf_threshold)).squeeze(1)
    if idx.numel() > max_candidates:
        idx = idx[best[idx].topk(max_candidates).indices]
    return idx, best[idx].sigmoid()


def postprocess(
    outputs: list[torch.Tensor],
    *,
    reg_max: int = 16,
    strides: tuple[int, ...] = STRIDES,
    conf_threshold: float = 0.25,
    nms_iou: float = 0.5,
    max_candidates: int = MAX_CANDIDATES,
    max_det: int = MAX_DETECTIONS,
    with_sigma: bool = False,
) -> list[np.ndarray]:
    """Detections of each image of a batch of raw head outputs.

    Args:
        outputs: raw per-level head outputs (see :mod:`detector.model`).
        conf_threshold: minimum class confidence, 0..1.
        nms_iou: IoU above which a lower-scored box is suppressed, 0..1.
        with_sigma: add a sixth column, the centre's standard deviation, px
            (:func:`detector.inference.centre_sigma`).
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
        out = xyxy_to_uvwh(xyxy_np[keep], conf_np[keep])
        if with_sigma:  # the kept boxes' distributions only (a few), in numpy as the exported path
            sel = idx[torch.as_tensor(keep, dtype=torch.long)]
            probs = dist[b, sel].unflatten(-1, (4, reg_max)).softmax(-1).detach().float().cpu().numpy()
            sigma = centre_sigma(probs, stride_col[sel].detach().float().cpu().numpy())
            out = np.concatenate([out, sigma[:, None].astype(np.float32)], 1)
        results.append(out)
    return results

