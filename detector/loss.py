"""YOLOv8 training loss: task-aligned assignment, CIoU + DFL box losses, BCE class loss.

Units: the assigner works in input-image px; the box losses work in strides
(grid cells) of each anchor's level, as YOLOv8 does, so DFL targets are bins.

Targets are YOLO labels: a float tensor ``(M, 6)`` with rows ``[batch_index,
class, cx, cy, w, h]``, the box normalised 0..1 to the input image. Images
without a box simply have no row; a batch may have no rows at all.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from detector.model import STRIDES, DetectorConfig, distances_to_xyxy, dfl_distances, flatten_outputs

BOX_GAIN = 7.5  # weight of the CIoU loss
CLS_GAIN = 0.5  # weight of the BCE class loss
DFL_GAIN = 1.5  # weight of the distribution focal loss


def box_iou(a: torch.Tensor, b: torch.Tensor, ciou: bool = False, eps: float = 1e-7) -> torch.Tensor:
    """Elementwise IoU (or CIoU) of xyxy boxes ``(..., 4)``, any common unit; returns ``(...)``."""
    (ax1, ay1, ax2, ay2), (bx1, by1, bx2, by2) = a.unbind(-1), b.unbind(-1)
    aw, ah = ax2 - ax1, (ay2 - ay1).clamp(min=eps)
    bw, bh = bx2 - bx1, (by2 - by1).clamp(min=eps)
    inter = (torch.minimum(ax2, bx2) - torch.maximum(ax1, bx1)).clamp(min=0) * (
        torch.minimum(ay2, by2) - torch.maximum(ay1, by1)
    ).clamp(min=0)
    iou = inter / (aw * ah + bw * bh - inter + eps)
    if not ciou:
        return iou
    # CIoU = IoU - centre distance^2 / enclosing diagonal^2 - alpha * aspect term.
    cw = torch.maximum(ax2, bx2) - torch.minimum(ax1, bx1)
    ch = torch.maximum(ay2, by2) - torch.minimum(ay1, by1)
    c2 = cw**2 + ch**2 + eps
    rho2 = ((bx1 + bx2 - ax1 - ax2) ** 2 + (by1 + by2 - ay1 - ay2) ** 2) / 4
    v = (4 / math.pi**2) * (torch.atan(bw / bh) - torch.atan(aw / ah)).pow(2)
    with torch.no_grad():
        alpha = v / (v - iou + (1 + eps))
    return iou - (rho2 / c2 + v * alpha)


# --------------------------------------------------------------------------- assigner


@dataclass
class Assignment:
    """Result of :class:`TaskAlignedAssigner` for a batch of B images and A anchors.

    Fields:
        fg_mask: ``(B, A)`` bool, anchor is assigned to an object.
        gt_index: ``(B, A)`` long, index of the assigned gt box within its image
            (meaningless where ``fg_mask`` is False).
        target_boxes: ``(B, A, 4)`` xyxy of the assigned gt box, input px.
        target_scores: ``(B, A, nc)`` soft class targets 0..1 (the normalised
            alignment metric at the assigned class, 0 elsewhere).
    """

    fg_mask: torch.Tensor
    gt_index: torch.Tensor
    target_boxes: torch.Tensor
    target_scores: torch.Tensor


class TaskAlignedAssigner(nn.Module):
    """YOLOv8's task-aligned assigner (TOOD).

    For each gt box, anchors whose point lies inside it are ranked by the
    alignment metric ``score^alpha * CIoU^beta`` of their prediction; the
    ``topk`` best are positives. An anchor claimed by several gts keeps the one
    it overlaps most.

    Args:
        topk: positives per gt box at most (YOLOv8: 10).
        num_classes: number of classes.
        alpha: exponent of the predicted class score (YOLOv8: 0.5).
        beta: exponent of the predicted box CIoU (YOLOv8: 6.0).
    """

    def __init__(self, topk: int = 10, num_classes: int = 1, alpha: float = 0.5, beta: float = 6.0, eps: float = 1e-9):
        super().__init__()
        self.topk, self.nc, self.alpha, self.beta, self.eps = topk, num_classes, alpha, beta, eps

    @torch.no_grad()
    def forward(
        self,
        pd_scores: torch.Tensor,
        pd_boxes: torch.Tensor,
        anchor_points: torch.Tensor,
        gt_labels: torch.Tensor,
        gt_boxes: torch.Tensor,
        mask_gt: torch.Tensor,
    ) -> Assignment:
        """Assign anchors to gt boxes.

        Args:
            pd_scores: ``(B, A, nc)`` predicted class probabilities 0..1.
            pd_boxes: ``(B, A, 4)`` predicted xyxy boxes, input px.
            anchor_points: ``(A, 2)`` anchor points (x, y), input px.
            gt_labels: ``(B, N, 1)`` class indices (N = most boxes in one image).
            gt_boxes: ``(B, N, 4)`` xyxy gt boxes, input px (padding rows: zeros).
            mask_gt: ``(B, N, 1)`` 1 for real gt rows, 0 for padding.
        """
        b, a = pd_scores.shape[:2]
        n = gt_boxes.shape[1]
        if n == 0:
            return self._empty(pd_scores, pd_boxes, b, a)
        mask_gt = mask_gt.to(pd_scores.dtype)
        inside = points_in_boxes(anchor_points, gt_boxes) * mask_gt  # (B, N, A)
        metric, overlaps = self._metrics(pd_scores, pd_boxes, gt_labels, gt_boxes, inside.bool())
        mask_pos = self._topk_mask(metric, mask_gt.bool()) * inside
        gt_index, fg_mask, mask_pos = self._resolve_multiple(mask_pos, overlaps)
        target_boxes, target_scores = self._targets(gt_labels, gt_boxes, gt_index, fg_mask)
        # Soft targets: each gt's best positive gets its best IoU, the others proportionally less.
        metric = metric * mask_pos
        pos_metric = metric.amax(-1, keepdim=True)
        pos_overlap = (overlaps * mask_pos).amax(-1, keepdim=True)
        norm = (metric * pos_overlap / (pos_metric + self.eps)).amax(-2).unsqueeze(-1)
        return Assignment(fg_mask.bool(), gt_index, target_boxes, target_scores * norm)

    def _empty(self, pd_scores, pd_boxes, b, a) -> Assignment:
        return Assignment(
            torch.zeros(b, a, dtype=torch.bool, device=pd_scores.device),
            torch.zeros(b, a, dtype=torch.long, device=pd_scores.device),
            torch.zeros_like(pd_boxes),
            torch.zeros_like(pd_scores),
        )

    def _metrics(self, pd_scores, pd_boxes, gt_labels, gt_boxes, inside):
        """Alignment metric and CIoU ``(B, N, A)``, zero for anchors outside their gt."""
        b, n, a = inside.shape
        overlaps = torch.zeros(b, n, a, dtype=pd_boxes.dtype, device=pd_boxes.device)
        scores = torch.zeros_like(overlaps)
        batch_idx = torch.arange(b, device=pd_scores.device).view(-1, 1).expand(-1, n)
        cls_idx = gt_labels.squeeze(-1).long().clamp(0, self.nc - 1)
        scores[inside] = pd_scores[batch_idx, :, cls_idx][inside]  # (B, N, A) score of the gt's class
        pd = pd_boxes.unsqueeze(1).expand(-1, n, -1, -1)[inside]
        gt = gt_boxes.unsqueeze(2).expand(-1, -1, a, -1)[inside]
        overlaps[inside] = box_iou(gt, pd, ciou=True).clamp_(0)
        return scores.pow(self.alpha) * overlaps.pow(self.beta), overlaps

    def _topk_mask(self, metric: torch.Tensor, valid_gt: torch.Tensor) -> torch.Tensor:
        """``(B, N, A)`` 1 at the top-k anchors of each real gt, by metric."""
        k = min(self.topk, metric.shape[-1])
        idx = metric.topk(k, dim=-1).indices  # (B, N, k)
        mask = torch.zeros_like(metric)
        mask.scatter_(-1, idx, 1.0)
        return mask * valid_gt.to(metric.dtype)

    def _resolve_multiple(self, mask_pos: torch.Tensor, overlaps: torch.Tensor):
        """Keep, for an anchor claimed by several gts, only the gt with the highest CIoU."""
        fg = mask_pos.sum(-2)  # (B, A)
        if fg.max() > 1:
            multi = (fg.unsqueeze(1) > 1).expand_as(mask_pos)
            best = torch.zeros_like(mask_pos).scatter_(1, overlaps.argmax(1, keepdim=True), 1.0)
            mask_pos = torch.where(multi, best, mask_pos)
            fg = mask_pos.sum(-2)
        return mask_pos.argmax(-2), fg, mask_pos

    def _targets(self, gt_labels, gt_boxes, gt_index, fg_mask):
        b, n = gt_boxes.shape[:2]
        flat_idx = gt_index + torch.arange(b, device=gt_index.device).view(-1, 1) * n
        labels = gt_labels.long().flatten()[flat_idx].clamp(0, self.nc - 1)  # (B, A)
        boxes = gt_boxes.view(-1, 4)[flat_idx]
        scores = F.one_hot(labels, self.nc).to(gt_boxes.dtype) * (fg_mask > 0).unsqueeze(-1)
        return boxes, scores


def points_in_boxes(points: torch.Tensor, boxes: torch.Tensor, eps: float = 1e-9) -> torch.Tensor:
    """``(B, N, A)`` 1.0 where anchor point ``(A, 2)`` lies strictly inside xyxy box ``(B, N, 4)``."""
    lt, rb = boxes.unsqueeze(2).chunk(2, -1)  # (B, N, 1, 2)
    deltas = torch.cat((points - lt, rb - points), -1)  # (B, N, A, 4)
    return (deltas.amin(-1) > eps).to(boxes.dtype)


# --------------------------------------------------------------------------- loss


def targets_to_padded(targets: torch.Tensor, batch_size: int, img_hw: tuple[int, int]):
    """YOLO label rows -> per-image padded tensors.

    Args:
        targets: ``(M, 6)`` ``[batch_index, class, cx, cy, w, h]``, box normalised 0..1.
        img_hw: input image (height, width) in px.
    Returns:
        labels ``(B, N, 1)``, xyxy boxes ``(B, N, 4)`` in px, mask ``(B, N, 1)``
        where N is the most boxes in one image (0 for a batch without boxes).
    """
    targets = targets.reshape(-1, 6)
    dev, dt = targets.device, targets.dtype
    bi = targets[:, 0].long()
    if len(bi) and (bi.min() < 0 or bi.max() >= batch_size):
        raise ValueError(f"target batch_index outside 0..{batch_size - 1}: {bi.min().item()}..{bi.max().item()}")
    counts = torch.bincount(bi, minlength=batch_size) if len(bi) else torch.zeros(batch_size, dtype=torch.long)
    n = int(counts.max()) if batch_size else 0
    labels = torch.zeros(batch_size, n, 1, device=dev, dtype=dt)
    boxes = torch.zeros(batch_size, n, 4, device=dev, dtype=dt)
    mask = torch.zeros(batch_size, n, 1, device=dev, dtype=torch.bool)
    if n:
        order = torch.argsort(bi, stable=True)
        bi, rows = bi[order], targets[order]
        starts = torch.cumsum(counts, 0) - counts
        slot = torch.arange(len(bi), device=dev) - starts[bi].to(dev)  # position within its image
        h, w = img_hw
        scale = torch.tensor([w, h, w, h], device=dev, dtype=dt)
        cxcywh = rows[:, 2:6] * scale
        xyxy = torch.cat((cxcywh[:, :2] - cxcywh[:, 2:] / 2, cxcywh[:, :2] + cxcywh[:, 2:] / 2), 1)
        labels[bi, slot, 0] = rows[:, 1]
        boxes[bi, slot] = xyxy
        mask[bi, slot, 0] = True
    return labels, boxes, mask


def dfl_loss(dist_logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Distribution focal loss ``(P, 1)``: cross-entropy to the two bins around each target.

    Args:
        dist_logits: ``(P, 4, reg_max)`` logits.
        target: ``(P, 4)`` side distances in bins, 0 <= t < reg_max - 1.
    """
    left = target.long()
    w_left = (left + 1) - target
    ce_l = F.cross_entropy(dist_logits.flatten(0, 1), left.flatten(), reduction="none").view_as(target)
    ce_r = F.cross_entropy(dist_logits.flatten(0, 1), (left + 1).flatten(), reduction="none").view_as(target)
    return (ce_l * w_left + ce_r * (1 - w_left)).mean(-1, keepdim=True)


class DetectionLoss:
    """YOLOv8 detection loss for a :class:`detector.model.Detector`.

    ``loss(preds, targets, img_size)`` returns ``(total, parts)``: ``total`` is
    the scalar ``(7.5*box + 0.5*cls + 1.5*dfl) * batch_size`` (YOLOv8's scaling,
    so per-image gradients do not shrink with batch size) and ``parts`` holds
    the detached per-image means ``{"box", "cls", "dfl"}`` after their gains.
    """

    def __init__(self, model_or_cfg, topk: int = 10, alpha: float = 0.5, beta: float = 6.0):
        cfg = model_or_cfg if isinstance(model_or_cfg, DetectorConfig) else model_or_cfg.cfg
        self.strides = tuple(getattr(model_or_cfg, "strides", STRIDES))
        self.reg_max, self.nc = cfg.reg_max, cfg.num_classes
        self.assigner = TaskAlignedAssigner(topk, self.nc, alpha, beta)

    def __call__(self, preds: list[torch.Tensor], targets: torch.Tensor, img_size=None):
        """Args:
            preds: raw per-level head outputs (training-mode forward).
            targets: ``(M, 6)`` YOLO labels, normalised 0..1.
            img_size: input (height, width) or side in px; inferred from preds if None.
        """
        bsz = preds[0].shape[0]
        img_hw = self._img_hw(preds, img_size)
        dist, cls, points, stride_col = flatten_outputs(preds, self.reg_max, self.strides)
        pd_boxes = distances_to_xyxy(dfl_distances(dist, self.reg_max), points / stride_col)  # strides
        gt_labels, gt_boxes, mask_gt = targets_to_padded(targets.to(dist.device, dist.dtype), bsz, img_hw)
        asg = self.assigner(cls.detach().sigmoid(), pd_boxes.detach() * stride_col, points, gt_labels, gt_boxes, mask_gt)
        score_sum = asg.target_scores.sum().clamp(min=1.0)
        loss_cls = F.binary_cross_entropy_with_logits(cls, asg.target_scores, reduction="sum") / score_sum
        loss_box, loss_dfl = self._box_losses(dist, pd_boxes, points / stride_col, stride_col, asg, score_sum)
        parts = torch.stack((loss_box * BOX_GAIN, loss_cls * CLS_GAIN, loss_dfl * DFL_GAIN))
        names = ("box", "cls", "dfl")
        return parts.sum() * bsz, {k: v.detach() for k, v in zip(names, parts)}

    def _img_hw(self, preds, img_size) -> tuple[int, int]:
        if img_size is None:
            h, w = preds[0].shape[2:]
            return int(h * self.strides[0]), int(w * self.strides[0])
        if isinstance(img_size, (int, float)):
            return int(img_size), int(img_size)
        return int(img_size[0]), int(img_size[1])

    def _box_losses(self, dist, pd_boxes, grid_points, stride_col, asg: Assignment, score_sum):
        """CIoU and DFL losses over positive anchors, in stride units; zeros when there are none."""
        fg = asg.fg_mask
        if not fg.any():
            zero = dist.sum() * 0.0  # keeps the graph connected so backward() still works
            return zero, zero
        target = asg.target_boxes / stride_col  # px -> strides of each anchor's level
        weight = asg.target_scores.sum(-1)[fg].unsqueeze(-1)
        iou = box_iou(pd_boxes[fg], target[fg], ciou=True).unsqueeze(-1)
        loss_box = ((1.0 - iou) * weight).sum() / score_sum
        lt, rb = target.chunk(2, -1)
        ltrb = torch.cat((grid_points - lt, rb - grid_points), -1).clamp(0, self.reg_max - 1 - 0.01)
        d = dist[fg].view(-1, 4, self.reg_max)
        loss_dfl = (dfl_loss(d, ltrb[fg]) * weight).sum() / score_sum
        return loss_box, loss_dfl
