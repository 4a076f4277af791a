"""Tests of the pure-PyTorch helipad detector: model, assigner, loss, post-processing, weights, Expert."""
from __future__ import annotations

import copy

import cv2
import numpy as np
import pytest
import torch
from torch import nn

from detector.expert import (
    Expert, WeightsError, default_config, load_weights, preprocess, save_weights,
)
from detector.loss import DetectionLoss, TaskAlignedAssigner, box_iou, targets_to_padded
from detector.model import (
    STRIDES, DetectorConfig, build_model, decode_outputs, fuse_for_inference, make_anchors,
)
from detector.postprocess import postprocess

torch.set_num_threads(1)

TINY = DetectorConfig(width_multiple=0.125, depth_multiple=0.33, box_channels=16, cls_channels=16)
NO = 4 * 16 + 1  # head channels per level: 4 sides x 16 DFL bins + 1 class


@pytest.fixture(scope="module")
def tiny_model():
    torch.manual_seed(0)
    return build_model(TINY)


# --------------------------------------------------------------------------- model


@pytest.mark.parametrize("size", [256, 512, 832])
def test_output_shapes_follow_strides(tiny_model, size):
    tiny_model.eval()
    with torch.inference_mode():
        outs = tiny_model(torch.rand(1, 3, size, size))
    assert [tuple(o.shape) for o in outs] == [(1, NO, size // s, size // s) for s in STRIDES]
    boxes, scores = decode_outputs(outs)
    anchors = sum((size // s) ** 2 for s in STRIDES)
    assert boxes.shape == (1, anchors, 4) and scores.shape == (1, anchors, 1)
    assert torch.all((scores >= 0) & (scores <= 1))


def test_non_square_input_and_training_mode_outputs(tiny_model):
    tiny_model.train()
    outs = tiny_model(torch.rand(2, 3, 160, 224))
    assert [tuple(o.shape) for o in outs] == [(2, NO, 160 // s, 224 // s) for s in STRIDES]
    assert all(o.requires_grad for o in outs)


def test_anchor_points_are_cell_centres_in_px():
    points, strides = make_anchors([(2, 3), (1, 2)], (8, 16))
    assert points[:3].tolist() == [[4, 4], [12, 4], [20, 4]]
    assert points[6].tolist() == [8, 8] and strides[6].item() == 16
    assert points.shape == (8, 2)


def _one_hot_distances(bins: tuple[int, int, int, int], reg_max: int = 16) -> torch.Tensor:
    logits = torch.full((4, reg_max), -20.0)
    for side, k in enumerate(bins):
        logits[side, k] = 20.0
    return logits.flatten()


def test_decode_places_box_around_anchor_in_px():
    outs = [torch.zeros(1, NO, 64 // s, 64 // s) for s in STRIDES]
    outs[1][0, : 4 * 16, 1, 2] = _one_hot_distances((1, 2, 3, 0))  # stride 16, anchor (40, 24)
    boxes, _ = decode_outputs(outs)
    idx = (64 // 8) ** 2 + 1 * (64 // 16) + 2
    assert torch.allclose(boxes[0, idx], torch.tensor([40 - 16, 24 - 32, 40 + 48, 24.0]), atol=1e-3)


def _randomise_bn(model: nn.Module) -> None:
    g = torch.Generator().manual_seed(1)
    for m in model.modules():
        if isinstance(m, nn.BatchNorm2d):
            n = m.num_features
            m.running_mean.copy_(torch.randn(n, generator=g) * 0.1)
            m.running_var.copy_(torch.rand(n, generator=g) + 0.5)
            m.weight.data.copy_(torch.rand(n, generator=g) + 0.5)
            m.bias.data.copy_(torch.randn(n, generator=g) * 0.1)


@pytest.mark.parametrize("channels_last", [False, True])
def test_bn_fusion_keeps_outputs(channels_last):
    torch.manual_seed(0)
    model = build_model(TINY)
    _randomise_bn(model)
    model.eval()
    x = torch.rand(1, 3, 128, 160)
    with torch.inference_mode():
        ref = model(x)
        fused = fuse_for_inference(copy.deepcopy(model), channels_last=channels_last)
        if channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        out = fused(x)
    assert fused.is_fused and not model.is_fused
    assert not any(isinstance(m, nn.BatchNorm2d) for m in fused.modules())
    for r, o in zip(ref, out):
        assert torch.allclose(r, o, rtol=1e-4, atol=1e-4)


# --------------------------------------------------------------------------- assigner and loss


def _grid_predictions(size: int):
    """Anchors of a size x size input; every anchor predicts a 24 px box around itself, score 0.5."""
    points, _ = make_anchors([(size // s, size // s) for s in STRIDES], STRIDES)
    boxes = torch.cat((points - 12, points + 12), 1)
    return points, boxes


def test_assigner_assigns_topk_anchors_inside_the_box_and_none_without_boxes():
    points, pd = _grid_predictions(128)
    a = len(points)
    pd_boxes = pd.expand(2, -1, -1)
    pd_scores = torch.full((2, a, 1), 0.5)
    gt = torch.tensor([[[30.0, 40.0, 90.0, 80.0]], [[0.0, 0.0, 0.0, 0.0]]])  # image 1: padding only
    labels = torch.zeros(2, 1, 1)
    mask = torch.tensor([[[True]], [[False]]])
    res = TaskAlignedAssigner(topk=10)(pd_scores, pd_boxes, points, labels, gt, mask)
    fg0 = res.fg_mask[0]
    assert 0 < fg0.sum() <= 10
    inside = points[fg0]
    assert torch.all((inside[:, 0] > 30) & (inside[:, 0] < 90) & (inside[:, 1] > 40) & (inside[:, 1] < 80))
    assert torch.allclose(res.target_boxes[0, fg0], gt[0, 0].expand(int(fg0.sum()), 4))
    assert res.target_scores[0, ~fg0].abs().sum() == 0 and res.target_scores[0, fg0].max() > 0
    assert not res.fg_mask[1].any() and res.target_scores[1].sum() == 0


def test_assigner_two_boxes_each_gets_at_most_topk_and_batch_without_boxes():
    points, pd = _grid_predictions(128)
    a = len(points)
    gt = torch.tensor([[[10.0, 10.0, 60.0, 60.0], [40.0, 40.0, 120.0, 120.0]]])
    res = TaskAlignedAssigner(topk=5)(
        torch.full((1, a, 1), 0.5), pd[None], points, torch.zeros(1, 2, 1), gt, torch.ones(1, 2, 1, dtype=torch.bool)
    )
    for j in range(2):
        mine = res.fg_mask[0] & (res.gt_index[0] == j)
        assert 0 < mine.sum() <= 5
    empty = TaskAlignedAssigner()(
        torch.full((3, a, 1), 0.5), pd.expand(3, -1, -1), points,
        torch.zeros(3, 0, 1), torch.zeros(3, 0, 4), torch.zeros(3, 0, 1, dtype=torch.bool),
    )
    assert empty.fg_mask.shape == (3, a) and not empty.fg_mask.any()


def test_targets_to_padded_handles_images_without_boxes():
    rows = torch.tensor([[2, 0, 0.5, 0.5, 0.25, 0.5], [0, 0, 0.25, 0.25, 0.5, 0.5], [2, 0, 0.1, 0.1, 0.1, 0.1]])
    labels, boxes, mask = targets_to_padded(rows, batch_size=4, img_hw=(100, 200))
    assert boxes.shape == (4, 2, 4) and mask[:, :, 0].sum(1).tolist() == [1, 0, 2, 0]
    assert boxes[2, 0].tolist() == [75.0, 25.0, 125.0, 75.0]  # px: cx 100, cy 50, w 50, h 50
    _, boxes, mask = targets_to_padded(torch.zeros(0, 6), batch_size=3, img_hw=(64, 64))
    assert boxes.shape == (3, 0, 4) and mask.numel() == 0


def test_ciou_of_identical_boxes_is_one_and_below_iou_otherwise():
    a = torch.tensor([[0.0, 0.0, 10.0, 10.0], [0.0, 0.0, 10.0, 10.0]])
    b = torch.tensor([[0.0, 0.0, 10.0, 10.0], [5.0, 0.0, 15.0, 20.0]])
    iou, ciou = box_iou(a, b), box_iou(a, b, ciou=True)
    assert torch.allclose(iou[0], torch.tensor(1.0), atol=1e-5) and torch.allclose(ciou[0], torch.tensor(1.0), atol=1e-5)
    assert torch.allclose(iou[1], torch.tensor(50 / 250)) and ciou[1] < iou[1]


def test_loss_with_no_boxes_in_batch_is_finite_and_backpropagates(tiny_model):
    tiny_model.train()
    loss_fn = DetectionLoss(tiny_model)
    total, parts = loss_fn(tiny_model(torch.rand(2, 3, 64, 64)), torch.zeros(0, 6), 64)
    total.backward()
    assert torch.isfinite(total) and parts["box"] == 0 and parts["dfl"] == 0 and parts["cls"] > 0
    assert set(parts) == {"box", "cls", "dfl"}


def test_loss_trains_after_inference_at_same_size(tiny_model):
    """The anchor cache is shared; anchors first built under inference_mode must not break autograd."""
    x = torch.rand(1, 3, 96, 96)
    tiny_model.eval()
    with torch.inference_mode():
        postprocess(tiny_model(x))
    tiny_model.train()
    outs = tiny_model(x)
    total, _ = DetectionLoss(TINY)(outs, torch.tensor([[0, 0, 0.5, 0.5, 0.3, 0.3]]), 96)
    boxes, _ = decode_outputs(outs)  # multiplies by the cached strides: autograd saves them
    (total + boxes.mean()).backward()
    assert torch.isfinite(total)


def test_targets_with_bad_batch_index_are_rejected():
    with pytest.raises(ValueError, match="batch_index"):
        targets_to_padded(torch.tensor([[3, 0, 0.5, 0.5, 0.1, 0.1]]), batch_size=2, img_hw=(64, 64))


class _StubModel(nn.Module):
    """Returns fixed raw outputs: a confident box at stride 8 cell (3, 5) and a weaker one at stride 16."""

    is_fused = True
    strides = STRIDES
    cfg = DetectorConfig()

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        h, w = x.shape[2:]
        outs = [torch.full((1, NO, h // s, w // s), -10.0) for s in STRIDES]
        outs[0][0, :64, 3, 5] = _one_hot_distances((2, 1, 2, 3))  # anchor (44, 28) -> box 28..60 x 20..52
        outs[0][0, 64, 3, 5] = 5.0
        outs[0][0, :64, 3, 6] = _one_hot_distances((2, 1, 2, 3))  # a duplicate one cell right: NMS drops it
        outs[0][0, 64, 3, 6] = 3.0
        outs[1][0, :64, 6, 1] = _one_hot_distances((1, 1, 1, 1))  # anchor (24, 104) -> 32x32 box
        outs[1][0, 64, 6, 1] = 0.0
        return outs


def test_postprocess_thresholds_and_suppresses_duplicates():
    outs = _StubModel()(torch.zeros(1, 3, 128, 128))
    det = postprocess(outs, conf_threshold=0.25, nms_iou=0.5)[0]
    assert det.shape == (2, 5) and det.dtype == np.float32
    assert np.allclose(det[0], [44, 36, 32, 32, 1 / (1 + np.exp(-5))], atol=1e-3)
    assert np.allclose(det[1], [24, 104, 32, 32, 0.5], atol=1e-3)
    assert len(postprocess(outs, conf_threshold=0.9)[0]) == 1


def test_expert_returns_boxes_in_frame_px_sorted_by_conf():
    expert = Expert(input_size=128, model=_StubModel(), conf_threshold=0.25)
    frame = np.zeros((256, 448, 3), np.uint8)  # H 256 (x2), W 448 (x3.5) of the 128 px input
    det = expert.detect(frame)
    assert det.shape == (2, 5) and det.dtype == np.float32
    assert np.allclose(det[0, :4], [44 * 3.5, 36 * 2, 32 * 3.5, 32 * 2], atol=1e-2)
    assert np.all(np.diff(det[:, 4]) <= 0)


@pytest.mark.parametrize(
    "bad",
    [np.zeros((64, 64), np.uint8), np.zeros((64, 64, 4), np.uint8), np.zeros((64, 64, 3), np.float32),
     np.zeros((0, 64, 3), np.uint8), [[0, 0, 0]]],
)
def test_expert_rejects_bad_frames(bad):
    with pytest.raises(ValueError):
        Expert(input_size=128, model=_StubModel()).detect(bad)


def test_preprocess_is_inter_linear_resize_in_unit_range():
    img = np.random.default_rng(0).integers(0, 256, (100, 60, 3), dtype=np.uint8)
    x = preprocess(img, 64)
    ref = cv2.resize(img, (64, 64), interpolation=cv2.INTER_LINEAR).astype(np.float32) / 255
    assert x.shape == (1, 3, 64, 64) and x.dtype == torch.float32
    assert np.allclose(x[0].permute(1, 2, 0).numpy(), ref)


def test_default_configs_differ_only_in_head():
    near, far = default_config("near"), default_config("far")
    assert near.width_multiple == far.width_multiple and near.box_channels < far.box_channels
    with pytest.raises(ValueError):
        default_config("middle")


# --------------------------------------------------------------------------- weights files


def test_weights_round_trip(tmp_path, tiny_model):
    path = tmp_path / "near.pt"
    _randomise_bn(tiny_model)
    save_weights(path, tiny_model, TINY, 256, {"epochs": 3, "map50": 0.5})
    model, cfg, size, meta = load_weights(path)
    assert cfg == TINY and size == 256 and meta == {"epochs": 3, "map50": 0.5} and model.is_fused
    x = torch.rand(1, 3, 64, 64)
    tiny_model.eval()
    with torch.inference_mode():
        for r, o in zip(tiny_model(x), model(x.contiguous(memory_format=torch.channels_last))):
            assert torch.allclose(r, o, rtol=1e-4, atol=1e-4)
    assert Expert(path, input_size=None).input_size == 256
    with pytest.raises(ValueError, match="trained for input 256"):
        Expert(path, input_size=512)
    with pytest.raises(ValueError, match="fused"):
        save_weights(tmp_path / "x.pt", model, TINY, 256, {})


def _bad_files(tmp_path, tiny_model) -> dict:
    good = tmp_path / "good.pt"
    save_weights(good, tiny_model, TINY, 256, {})
    data = good.read_bytes()
    files = {
        "missing": tmp_path / "nope.pt",
        "random": tmp_path / "random.pt",
        "truncated": tmp_path / "truncated.pt",
        "format": tmp_path / "format.pt",
        "shape": tmp_path / "shape.pt",
        "keys": tmp_path / "keys.pt",
    }
    files["random"].write_bytes(np.random.default_rng(0).bytes(4096))
    files["truncated"].write_bytes(data[: len(data) // 2])
    torch.save({"format": "something/else", "state_dict": {}}, files["format"])
    save_weights(files["shape"], build_model(DetectorConfig(box_channels=32)), TINY, 256, {})  # cfg says 16
    payload = torch.load(good, weights_only=True)
    payload["state_dict"].pop(next(iter(payload["state_dict"])))
    torch.save(payload, files["keys"])
    return files


def test_weights_errors_are_one_line(tmp_path, tiny_model):
    expected = {"missing": "not found", "random": "corrupt", "truncated": "corrupt", "format": "wrong format",
                "shape": "shape mismatches", "keys": "missing keys"}
    for kind, path in _bad_files(tmp_path, tiny_model).items():
        with pytest.raises(WeightsError, match=expected[kind]) as err:
            load_weights(path)
        assert "\n" not in str(err.value), kind
        assert isinstance(err.value, ValueError)


def test_band_maps_score_each_band_on_its_frames_and_charge_decoys_only_with_negatives():
    from experiments.training.eval_detector import BANDS, band_maps

    gt = [100.0, 120.0, 40.0, 40.0]
    items = [{"band": b, "gt": [gt]} for b in BANDS for _ in range(3)] + [{"band": "negative", "gt": []}] * 4
    hit = np.array([[*gt, 0.6]], dtype=np.float32)
    decoy = np.array([[300.0, 300.0, 40.0, 40.0, 0.9]], dtype=np.float32)  # surer than any hit
    dets = [hit for it in items if it["gt"]] + [decoy] * 4
    neg = [i for i, it in enumerate(items) if not it["gt"]]
    own, charged = band_maps(items, dets, []), band_maps(items, dets, neg)
    for b in BANDS:
        assert own[b]["n"] == 3 and own[b]["map50"] == pytest.approx(1.0)
        assert charged[b]["map50"] < 0.7, "decoy false positives above every hit must lower the band"


def test_frozen_network_gives_bit_identical_outputs(tiny_model):
    # The expert runs a traced, frozen copy for speed; lock-step results rely on it
    # computing exactly what the eager model computes.
    from detector.expert import Expert

    ex = Expert(model=tiny_model, input_size=64, threads=1)
    assert ex.net is not ex.model, "tracing fell back to eager"
    x = torch.rand(1, 3, 64, 64).contiguous(memory_format=torch.channels_last)
    with torch.inference_mode():
        a, b = ex.model(x), ex.net(x)
    a = a if isinstance(a, (list, tuple)) else [a]
    b = b if isinstance(b, (list, tuple)) else [b]
    assert all(torch.equal(p, q) for p, q in zip(a, b))


def test_shipped_experts_frozen_match_eager_on_a_rendered_frame():
    from detector.expert import Expert, preprocess
    from world.camera import CameraModel, Renderer, WEATHER_PRESETS
    from world.scene import make_scene

    img = Renderer(make_scene(7, (-80.0, 75.0)), CameraModel(448, 448, 90.0), noise_seed=7).render(
        (-78.0, 73.0, 60.0, 0.0, 0.0, 0.3), WEATHER_PRESETS["clear"], np.random.default_rng(0))
    for name in ("far", "near"):
        ex = Expert(f"weights/{name}.pt", input_size=None, threads=1)
        x = preprocess(img, ex.input_size)
        with torch.inference_mode():
            a, b = ex.model(x), ex.net(x)
        a = a if isinstance(a, (list, tuple)) else [a]
        b = b if isinstance(b, (list, tuple)) else [b]
        assert all(torch.equal(p, q) for p, q in zip(a, b)), f"{name}: frozen outputs differ"


def test_init_from_loads_a_weights_file_into_a_trainable_model(tmp_path, tiny_model):
    from dataclasses import replace

    from detector.expert import WeightsError, init_from

    path = tmp_path / "w.pt"
    _randomise_bn(tiny_model)
    save_weights(path, tiny_model, TINY, 256, {"epochs": 3})
    torch.manual_seed(1)
    fresh = build_model(TINY)
    assert init_from(path, fresh) == {"epochs": 3}
    assert not fresh.is_fused
    for (k, a), b in zip(tiny_model.state_dict().items(), fresh.state_dict().values()):
        assert torch.equal(a, b), k
    with pytest.raises(WeightsError, match="architecture"):
        init_from(path, build_model(replace(TINY, box_channels=TINY.box_channels + 16)))


def test_the_centre_sigma_is_the_spread_of_the_dfl_distributions():
    from detector.inference import centre_sigma

    reg_max = 16
    sharp = np.zeros((1, 4, reg_max), np.float32)
    sharp[..., 5] = 1.0  # every side certain
    flat = np.full((1, 4, reg_max), 1.0 / reg_max, np.float32)  # every side uniform over 0..15 bins
    two = np.zeros((1, 4, reg_max), np.float32)
    two[..., 4] = two[..., 6] = 0.5  # each side 4 or 6 bins: variance 1 bin^2
    stride = np.array([[8.0], [8.0], [8.0]], np.float32)
    got = centre_sigma(np.concatenate([sharp, flat, two]), stride)
    uniform_var = (reg_max ** 2 - 1) / 12.0
    assert got == pytest.approx([0.0, np.sqrt(4 * uniform_var / 8) * 8, np.sqrt(4 * 1.0 / 8) * 8], rel=1e-5)


def test_detect_with_sigma_adds_a_column_and_keeps_the_boxes():
    expert = Expert(input_size=128, model=build_model(TINY), conf_threshold=0.0)
    img = np.random.default_rng(0).integers(0, 255, (96, 96, 3), dtype=np.uint8)
    plain, with_sigma = expert.detect(img), expert.detect(img, with_sigma=True)
    assert with_sigma.shape == (len(plain), 6) and len(plain) > 0
    assert np.array_equal(with_sigma[:, :5], plain) and (with_sigma[:, 5] >= 0).all()
