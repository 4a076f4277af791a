"""A YOLOv8-style, single-class, anchor-free helipad detector in plain PyTorch.

Layout (as in YOLOv8): a backbone of Conv-BN-SiLU and C2f blocks ending in
SPPF, a PAN neck (top-down then bottom-up), and a decoupled head per stride
(8, 16, 32 px) with a box branch that predicts a distribution over
``reg_max`` bins for each of the four side distances (DFL) and a class branch.

The network is fully convolutional: any input whose height and width are
multiples of 32 px works, so training runs on small crops and inference on the
full 512 or 832 px image.

Raw head output, level ``i`` (stride ``s_i``): a tensor ``(B, 4*reg_max + nc,
H/s_i, W/s_i)``; channels ``[0, 4*reg_max)`` are the logits of the side
distances (left, top, right, bottom; bin ``k`` means ``k * s_i`` px from the
anchor point), the last ``nc`` channels are class logits. Anchor points lie at
the cell centres, ``((x + 0.5) * s_i, (y + 0.5) * s_i)`` px.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from detector.inference import STRIDES  # px of input per head cell, finest level first (one definition)
# YOLOv8 channel widths (stem, P2, P3, P4, P5) and block repeats before scaling.
_BASE_CHANNELS = (64, 128, 256, 512, 1024)
_BASE_REPEATS = (3, 6, 6, 3)


@dataclass
class DetectorConfig:
    """Architecture of one detector; every field is plain data so it can be saved.

    Fields:
        width_multiple: scales every backbone/neck channel count (YOLOv8n: 0.25,
            range (0, 1]); channels are rounded up to multiples of 8.
        depth_multiple: scales the number of bottlenecks in each C2f block
            (YOLOv8n: 0.33); at least one bottleneck is kept.
        max_channels: cap on the unscaled channel count, applied before
            ``width_multiple`` (YOLOv8n: 1024).
        box_channels: width of the two 3x3 convs of each head's box branch
            (YOLOv8 uses max(16, P3/4, 4*reg_max) = 64); the main speed knob of
            the head, since it runs at stride 8.
        cls_channels: width of the two 3x3 convs of each head's class branch
            (YOLOv8 uses max(P3 channels, nc)).
        reg_max: number of DFL bins per box side; a side can reach at most
            ``reg_max - 1`` strides from its anchor point.
        num_classes: number of object classes (1: "helipad").
    """

    width_multiple: float = 0.125
    depth_multiple: float = 0.33
    max_channels: int = 1024
    box_channels: int = 64
    cls_channels: int = 32
    reg_max: int = 16
    num_classes: int = 1

    def __post_init__(self) -> None:
        if not 0.0 < self.width_multiple <= 2.0:
            raise ValueError(f"width_multiple {self.width_multiple}: expected (0, 2]")
        if not 0.0 < self.depth_multiple <= 2.0:
            raise ValueError(f"depth_multiple {self.depth_multiple}: expected (0, 2]")
        for name in ("max_channels", "box_channels", "cls_channels", "reg_max", "num_classes"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} {getattr(self, name)}: expected a positive integer")

    def channels(self) -> tuple[int, ...]:
        """Scaled channel counts (stem, P2, P3, P4, P5)."""
        return tuple(_make_divisible(min(c, self.max_channels) * self.width_multiple) for c in _BASE_CHANNELS)

    def repeats(self) -> tuple[int, ...]:
        """Scaled bottleneck counts of the backbone C2f blocks (P2, P3, P4, P5)."""
        return tuple(max(round(n * self.depth_multiple), 1) for n in _BASE_REPEATS)


def _make_divisible(x: float, divisor: int = 8) -> int:
    return int(math.ceil(x / divisor) * divisor)


# --------------------------------------------------------------------------- blocks


class Conv(nn.Module):
    """Conv2d (no bias) -> BatchNorm -> SiLU; after fusion BN is an Identity."""

    def __init__(self, c_in: int, c_out: int, k: int = 1, s: int = 1):
        super().__init__()
        self.conv = nn.Conv2d(c_in, c_out, k, s, k // 2, bias=False)
        self.bn = nn.BatchNorm2d(c_out, eps=1e-3, momentum=0.03)  # YOLOv8 BN settings
        self.act = nn.SiLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.bn(self.conv(x)))


class Bottleneck(nn.Module):
    """Two 3x3 Convs with an optional residual connection."""

    def __init__(self, c: int, shortcut: bool):
        super().__init__()
        self.cv1 = Conv(c, c, 3)
        self.cv2 = Conv(c, c, 3)
        self.add = shortcut

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.cv2(self.cv1(x))
        return x + y if self.add else y


class C2f(nn.Module):
    """CSP block with two convs: split, chain n bottlenecks, concat every stage."""

    def __init__(self, c_in: int, c_out: int, n: int, shortcut: bool):
        super().__init__()
        self.c = c_out // 2
        self.cv1 = Conv(c_in, 2 * self.c, 1)
        self.cv2 = Conv((2 + n) * self.c, c_out, 1)
        self.m = nn.ModuleList(Bottleneck(self.c, shortcut) for _ in range(n))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = list(self.cv1(x).chunk(2, 1))
        for m in self.m:
            y.append(m(y[-1]))
        return self.cv2(torch.cat(y, 1))


class SPPF(nn.Module):
    """Spatial pyramid pooling (fast): three chained 5x5 max-pools, concatenated."""

    def __init__(self, c_in: int, c_out: int, k: int = 5):
        super().__init__()
        c_mid = c_in // 2
        self.cv1 = Conv(c_in, c_mid, 1)
        self.cv2 = Conv(c_mid * 4, c_out, 1)
        self.pool = nn.MaxPool2d(k, 1, k // 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = [self.cv1(x)]
        for _ in range(3):
            y.append(self.pool(y[-1]))
        return self.cv2(torch.cat(y, 1))


class DetectHead(nn.Module):
    """Decoupled head: per level a box branch (4*reg_max) and a class branch (nc)."""

    def __init__(self, in_channels: tuple[int, ...], cfg: DetectorConfig):
        super().__init__()
        self.reg_max, self.nc = cfg.reg_max, cfg.num_classes
        cb, cc = cfg.box_channels, cfg.cls_channels
        self.box = nn.ModuleList(
            nn.Sequential(Conv(c, cb, 3), Conv(cb, cb, 3), nn.Conv2d(cb, 4 * self.reg_max, 1)) for c in in_channels
        )
        self.cls = nn.ModuleList(
            nn.Sequential(Conv(c, cc, 3), Conv(cc, cc, 3), nn.Conv2d(cc, self.nc, 1)) for c in in_channels
        )

    def init_biases(self, strides: tuple[int, ...], image_size: int = 640) -> None:
        """YOLOv8 bias priors: flat DFL logits; class prior ~5 objects per image."""
        for box, cls, s in zip(self.box, self.cls, strides):
            box[-1].bias.data[:] = 1.0
            cls[-1].bias.data[:] = math.log(5 / self.nc / (image_size / s) ** 2)

    def forward(self, feats: list[torch.Tensor]) -> list[torch.Tensor]:
        return [torch.cat((b(x), c(x)), 1) for x, b, c in zip(feats, self.box, self.cls)]


# --------------------------------------------------------------------------- network


class Detector(nn.Module):
    """YOLOv8 backbone + PAN neck + decoupled DFL head.

    ``forward(x)`` takes ``(B, 3, H, W)`` float images in 0..1 (H, W multiples
    of 32 px) and always returns the raw per-level head outputs (see the module
    docstring), in training and in eval mode; use :func:`decode_outputs` or
    :mod:`detector.postprocess` to turn them into boxes.
    """

    def __init__(self, cfg: DetectorConfig):
        super().__init__()
        self.cfg = cfg
        self.strides = STRIDES
        self.is_fused = False
        c0, c1, c2, c3, c4 = cfg.channels()
        n1, n2, n3, n4 = cfg.repeats()
        n_neck = max(round(3 * cfg.depth_multiple), 1)  # YOLOv8 neck C2f blocks: 3 before scaling
        # Backbone: P1/2 .. P5/32.
        self.stem = Conv(3, c0, 3, 2)
        self.p2 = nn.Sequential(Conv(c0, c1, 3, 2), C2f(c1, c1, n1, True))
        self.p3 = nn.Sequential(Conv(c1, c2, 3, 2), C2f(c2, c2, n2, True))
        self.p4 = nn.Sequential(Conv(c2, c3, 3, 2), C2f(c3, c3, n3, True))
        self.p5 = nn.Sequential(Conv(c3, c4, 3, 2), C2f(c4, c4, n4, True), SPPF(c4, c4))
        # PAN neck: top-down (upsample + concat) then bottom-up (stride-2 conv + concat).
        self.up = nn.Upsample(scale_factor=2, mode="nearest")
        self.td4 = C2f(c4 + c3, c3, n_neck, False)
        self.td3 = C2f(c3 + c2, c2, n_neck, False)
        self.down3 = Conv(c2, c2, 3, 2)
        self.bu4 = C2f(c2 + c3, c3, n_neck, False)
        self.down4 = Conv(c3, c3, 3, 2)
        self.bu5 = C2f(c3 + c4, c4, n_neck, False)
        self.head = DetectHead((c2, c3, c4), cfg)
        self.head.init_biases(self.strides)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        p3 = self.p3(self.p2(self.stem(x)))
        p4 = self.p4(p3)
        p5 = self.p5(p4)
        t4 = self.td4(torch.cat((self.up(p5), p4), 1))
        n3 = self.td3(torch.cat((self.up(t4), p3), 1))
        n4 = self.bu4(torch.cat((self.down3(n3), t4), 1))
        n5 = self.bu5(torch.cat((self.down4(n4), p5), 1))
        return self.head([n3, n4, n5])


def build_model(cfg: DetectorConfig) -> Detector:
    """A freshly initialised detector (training mode, BN not fused)."""
    return Detector(cfg)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


# --------------------------------------------------------------------------- inference helpers


def _fuse_conv_bn(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> nn.Conv2d:
    """A Conv2d with bias computing ``bn(conv(x))`` for BN in eval mode."""
    fused = nn.Conv2d(
        conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride, conv.padding,
        conv.dilation, conv.groups, bias=True,
    ).to(conv.weight.device)
    scale = bn.weight.detach() / torch.sqrt(bn.running_var + bn.eps)
    fused.weight.data = conv.weight.detach() * scale.view(-1, 1, 1, 1)
    conv_bias = conv.bias.detach() if conv.bias is not None else torch.zeros_like(bn.running_mean)
    fused.bias.data = bn.bias.detach() + (conv_bias - bn.running_mean) * scale
    return fused


def fuse_for_inference(model: Detector, channels_last: bool = True) -> Detector:
    """Fold every BatchNorm into its conv, in place; returns the model in eval mode.

    The fused model computes the same outputs as ``model.eval()`` did (up to
    float rounding) with one op less per conv. ``channels_last`` also stores
    weights NHWC, which oneDNN runs faster on CPU. A fused model can no longer
    be trained or saved with :func:`detector.expert.save_weights`.
    """
    model.eval()
    if not model.is_fused:
        for m in model.modules():
            if isinstance(m, Conv) and isinstance(m.bn, nn.BatchNorm2d):
                m.conv = _fuse_conv_bn(m.conv, m.bn)
                m.bn = nn.Identity()
        model.is_fused = True
    if channels_last:
        model.to(memory_format=torch.channels_last)
    return model


# --------------------------------------------------------------------------- decoding

_ANCHOR_CACHE: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}


def make_anchors(
    shapes: list[tuple[int, int]], strides: tuple[int, ...], dtype=torch.float32, device="cpu"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Anchor points of all levels, finest first, row-major within a level.

    Args:
        shapes: (H, W) of each level's output grid, in cells.
        strides: px of input per cell of each level.
    Returns:
        points ``(A, 2)`` cell centres (x, y) in input px, and the stride of each
        anchor ``(A, 1)`` in px. Cached per shape because it is rebuilt every frame.
    """
    key = (tuple(shapes), tuple(strides), dtype, str(device))
    if key not in _ANCHOR_CACHE:
        _ANCHOR_CACHE[key] = _build_anchors(shapes, strides, dtype, device)
    return _ANCHOR_CACHE[key]


# Built outside inference mode: the cache is shared by inference and training,
# and autograd refuses tensors created in inference mode.
@torch.inference_mode(False)
@torch.no_grad()
def _build_anchors(shapes, strides, dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
    points, stride_col = [], []
    for (h, w), s in zip(shapes, strides):
        ys = (torch.arange(h, dtype=dtype, device=device) + 0.5) * s
        xs = (torch.arange(w, dtype=dtype, device=device) + 0.5) * s
        gy, gx = torch.meshgrid(ys, xs, indexing="ij")
        points.append(torch.stack((gx, gy), -1).view(-1, 2))
        stride_col.append(torch.full((h * w, 1), float(s), dtype=dtype, device=device))
    if len(_ANCHOR_CACHE) > 32:  # bounded: a training loop may see many crop sizes
        _ANCHOR_CACHE.clear()
    return torch.cat(points), torch.cat(stride_col)


def flatten_outputs(
    outputs: list[torch.Tensor], reg_max: int, strides: tuple[int, ...] = STRIDES
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Concatenate raw per-level outputs over anchors.

    Returns:
        dist_logits ``(B, A, 4*reg_max)``, cls_logits ``(B, A, nc)``,
        anchor points ``(A, 2)`` in input px and anchor strides ``(A, 1)`` in px.
    """
    b = outputs[0].shape[0]
    flat = torch.cat([o.reshape(b, o.shape[1], -1) for o in outputs], 2).transpose(1, 2)
    points, stride_col = make_anchors(
        [tuple(o.shape[2:]) for o in outputs], strides, flat.dtype, flat.device
    )
    return flat[..., : 4 * reg_max], flat[..., 4 * reg_max :], points, stride_col


def dfl_distances(dist_logits: torch.Tensor, reg_max: int) -> torch.Tensor:
    """Expected side distances ``(..., 4)`` (l, t, r, b) in strides (bins) from DFL logits."""
    probs = dist_logits.unflatten(-1, (4, reg_max)).softmax(-1)
    bins = torch.arange(reg_max, dtype=probs.dtype, device=probs.device)
    return probs @ bins


def distances_to_xyxy(ltrb: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Boxes ``(..., 4)`` x1, y1, x2, y2 from side distances around anchor points (same unit)."""
    lt, rb = ltrb.chunk(2, -1)
    return torch.cat((points - lt, points + rb), -1)


def decode_outputs(
    outputs: list[torch.Tensor], reg_max: int = 16, strides: tuple[int, ...] = STRIDES
) -> tuple[torch.Tensor, torch.Tensor]:
    """Decode raw head outputs of every anchor.

    Returns:
        boxes ``(B, A, 4)`` xyxy in input px, and class scores ``(B, A, nc)``
        (sigmoid probabilities, 0..1).
    """
    dist, cls, points, stride_col = flatten_outputs(outputs, reg_max, strides)
    boxes = distances_to_xyxy(dfl_distances(dist, reg_max) * stride_col, points)
    return boxes, cls.sigmoid()
