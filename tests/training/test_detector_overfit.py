"""Tests of the pure-PyTorch helipad detector: model, assigner, loss, post-processing, weights, Expert."""
from __future__ import annotations

import cv2
import numpy as np
import torch

from detector.expert import Expert, preprocess
from detector.loss import DetectionLoss
from detector.model import DetectorConfig, build_model
from experiments.coco import iou

torch.set_num_threads(1)

TINY = DetectorConfig(width_multiple=0.125, depth_multiple=0.33, box_channels=16, cls_channels=16)
NO = 4 * 16 + 1  # head channels per level: 4 sides x 16 DFL bins + 1 class


def _synthetic_helipads(size: int, n: int = 8, seed: int = 0):
    """n dark images, all but the last with one white square carrying a dark 'H'; YOLO labels."""
    rng = np.random.default_rng(seed)
    images, rows = [], []
    for i in range(n):
        img = np.full((size, size, 3), 30, np.uint8)
        if i < n - 1:
            s = int(rng.integers(size // 5, size // 2))
            x0, y0 = (int(v) for v in rng.integers(0, size - s, 2))
            cv2.rectangle(img, (x0, y0), (x0 + s - 1, y0 + s - 1), (255, 255, 255), -1)
            t = max(2, s // 8)
            for p, q in (((1, 1), (1, 4)), ((3, 1), (3, 4)), ((1, 2.5), (3, 2.5))):  # the H, in quarter/fifth units
                cv2.line(img, (x0 + int(p[0] * s / 4), y0 + int(p[1] * s / 5)),
                         (x0 + int(q[0] * s / 4), y0 + int(q[1] * s / 5)), (20, 20, 20), t)
            rows.append([i, 0, (x0 + s / 2) / size, (y0 + s / 2) / size, s / size, s / size])
        images.append(img)
    return images, torch.tensor(rows, dtype=torch.float32)


def test_overfit_tiny_set_loss_falls_tenfold_and_expert_finds_boxes():
    torch.manual_seed(0)
    size = 128
    images, targets = _synthetic_helipads(size)
    x = torch.cat([preprocess(img, size) for img in images]).contiguous()
    model = build_model(TINY)
    loss_fn = DetectionLoss(model)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3, weight_decay=0.0)
    first = None
    for _ in range(220):
        total, _ = loss_fn(model(x), targets, size)
        opt.zero_grad()
        total.backward()
        opt.step()
        first = first if first is not None else total.item()
    assert total.item() < first / 10, (first, total.item())
    # The trained model through Expert, on frames twice the training size: boxes come back in frame px.
    expert = Expert(input_size=size, model=model, conf_threshold=0.3)
    hits = 0
    for img, row in zip(images, targets):
        frame = cv2.resize(img, (2 * size, 2 * size), interpolation=cv2.INTER_LINEAR)
        det = expert.detect(frame)
        gt = row[2:6].numpy() * 2 * size
        if len(det) and iou(det[0, :4], gt) > 0.5:
            hits += 1
    assert hits >= 5
    assert len(expert.detect(cv2.resize(images[-1], (2 * size, 2 * size)))) == 0  # the empty image


# --------------------------------------------------------------------------- post-processing and Expert
