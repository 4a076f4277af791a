"""COCO mAP with pycocotools on in-memory boxes (one class, ``helipad``).

Boxes are ``(u, v, w, h)`` centre/size in frame pixels; detections carry a
confidence. pycocotools' console tables are captured, not printed.
"""
from __future__ import annotations

import contextlib
import io

import numpy as np
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval


def _xywh(box) -> list[float]:
    u, v, w, h = (float(x) for x in box[:4])
    return [u - w / 2, v - h / 2, w, h]


def coco_map(gts: list[list], dets: list[np.ndarray], size: tuple[int, int] = (448, 448)) -> dict:
    """mAP50 and mAP50-95 over images.

    ``gts[i]``: list of ground-truth boxes (u, v, w, h) of image i (may be empty);
    ``dets[i]``: (N, 5) array of (u, v, w, h, conf) of image i.
    Returns ``{"map50": float, "map50_95": float, "n_images": int, "n_gt": int}``;
    mAP is 0.0 when there is no ground truth (nothing to find).
    """
    images = [{"id": i + 1, "width": size[0], "height": size[1]} for i in range(len(gts))]
    anns, k = [], 1
    for i, boxes in enumerate(gts):
        for b in boxes:
            xywh = _xywh(b)
            anns.append({"id": k, "image_id": i + 1, "category_id": 1, "bbox": xywh,
                         "area": xywh[2] * xywh[3], "iscrowd": 0})
            k += 1
    n_gt = len(anns)
    if n_gt == 0:
        return {"map50": 0.0, "map50_95": 0.0, "n_images": len(gts), "n_gt": 0}
    results = [{"image_id": i + 1, "category_id": 1, "bbox": _xywh(d), "score": float(d[4])}
               for i, ds in enumerate(dets) for d in ds]
    with contextlib.redirect_stdout(io.StringIO()):
        gt = COCO()
        gt.dataset = {"images": images, "annotations": anns, "categories": [{"id": 1, "name": "helipad"}]}
        gt.createIndex()
        if not results:
            return {"map50": 0.0, "map50_95": 0.0, "n_images": len(gts), "n_gt": n_gt}
        dt = gt.loadRes(results)
        ev = COCOeval(gt, dt, "bbox")
        ev.params.maxDets = [1, 10, 100]
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    return {"map50": float(max(ev.stats[1], 0.0)), "map50_95": float(max(ev.stats[0], 0.0)),
            "n_images": len(gts), "n_gt": n_gt, "precision_curve": _pr_curve(ev)}


def _pr_curve(ev: COCOeval) -> dict:
    """Precision at the 101 recall points, at IoU 0.5 (all areas, 100 dets)."""
    p = ev.eval["precision"][0, :, 0, 0, -1]  # [iou=0.5, recall, class, area=all, maxdet=100]
    return {"recall": ev.params.recThrs.tolist(), "precision": np.where(p < 0, 0.0, p).tolist()}


def iou(a, b) -> float:
    """IoU of two (u, v, w, h) boxes (px): detector.loss.box_iou, the one IoU of the project."""
    import torch  # here, not at import: command lines that only parse must not load torch

    from detector.loss import box_iou
    xyxy = [torch.tensor([u - w / 2, v - h / 2, u + w / 2, v + h / 2], dtype=torch.float64) for u, v, w, h in
            (a[:4], b[:4])]
    return float(box_iou(*xyxy))
