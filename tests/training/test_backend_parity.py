"""The exported backends (ONNX Runtime, OpenVINO) give the torch expert's boxes on validation frames,
OpenVINO's bf16 stays within issue 14's bound on the test set, and the shipped exported files are what
experiments.export writes from the shipped weights.

Frames: each expert's validation split as the training tools render it
(SampleSource over scene seeds 200000+ for far, 250000+ for near: pads at the
expert's heights, a quarter pad-free over decoy roofs). On each frame an
exported expert at f32 must return the same number of boxes as torch, in the same
order, every box coordinate within 1e-3 px of torch's and the confidence
within 1e-4; at the services' threshold (0.5) and at the evaluation's
(0.001), where decoys and duplicates give NMS work to do.

bf16 (OpenVINO): on eval_detector's whole test set (the model card's table),
no band's mAP50 lower than f32's by more than 0.01 and no more decoy false
positives; on a CPU without bf16 OpenVINO runs f32 and the bound holds trivially.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import numpy_helper

from detector.backends import load_expert
from experiments.training.export import export, validation_frames

ROOT = Path(__file__).resolve().parents[2]
N_FRAMES = 24
MAX_BOX_DIFF_PX, MAX_CONF_DIFF = 1e-3, 1e-4


@pytest.fixture(scope="module")
def frames() -> dict[str, list[np.ndarray]]:
    return {name: validation_frames(name, N_FRAMES, seed=14) for name in ("far", "near")}  # not calibration's (0)


@pytest.mark.parametrize("backend", ["onnxruntime", "openvino"])
@pytest.mark.parametrize("conf", [0.5, 0.001])
@pytest.mark.parametrize("expert", ["far", "near"])
def test_an_exported_backend_gives_torchs_boxes_on_validation_frames(frames, expert, conf, backend):
    pt = ROOT / "weights" / f"{expert}.pt"
    ref, det = (load_expert(pt, b, conf_threshold=conf) for b in ("torch", backend))
    assert det.backend == backend and det.precision == "f32", "the exported file was refused"
    worst_px = worst_conf = worst_sigma = 0.0
    total = 0
    for i, img in enumerate(frames[expert]):
        want, got = ref.detect(img, with_sigma=True), det.detect(img, with_sigma=True)
        assert got.shape == want.shape, f"frame {i}: {len(got)} boxes on {backend}, {len(want)} on torch"
        if len(want):
            worst_px = max(worst_px, float(np.abs(got[:, :4] - want[:, :4]).max()))
            worst_conf = max(worst_conf, float(np.abs(got[:, 4] - want[:, 4]).max()))
            worst_sigma = max(worst_sigma, float(np.abs(got[:, 5] - want[:, 5]).max()))  # the DFL spread
        total += len(want)
    print(f"\n{expert} {backend} conf {conf}: {total} boxes on {len(frames[expert])} frames, worst "
          f"|d box| {worst_px:.2e} px, |d conf| {worst_conf:.2e}, |d sigma| {worst_sigma:.2e} px")
    assert total >= len(frames[expert]) // 2, "too few boxes for the comparison to mean anything"
    assert worst_px <= MAX_BOX_DIFF_PX and worst_conf <= MAX_CONF_DIFF and worst_sigma <= MAX_BOX_DIFF_PX


@pytest.mark.parametrize("expert", ["far", "near"])
def test_the_shipped_exported_file_is_what_export_writes(tmp_path, expert):
    out, diff = export(expert, ROOT / "weights" / f"{expert}.pt", tmp_path / f"{expert}.onnx")
    assert diff < 1e-3
    stale = f"weights/{expert}.onnx is stale: python -m experiments.export --expert {expert}"
    fresh, shipped = onnx.load(str(out)), onnx.load(str(ROOT / "weights" / f"{expert}.onnx"))
    assert fresh.metadata_props == shipped.metadata_props, stale  # the source weights' sha256, calibration, ...
    assert list(fresh.graph.node) == list(shipped.graph.node), stale
    assert list(fresh.graph.input) == list(shipped.graph.input), stale
    assert list(fresh.graph.output) == list(shipped.graph.output), stale
    # BatchNorm folded on another CPU rounds a weight or bias an ulp apart: the same tensors, not the same bytes
    # (a folded bias is a difference of larger terms: its rounding is relative to the tensor's scale)
    got = {i.name: numpy_helper.to_array(i) for i in fresh.graph.initializer}
    want = {i.name: numpy_helper.to_array(i) for i in shipped.graph.initializer}
    assert got.keys() == want.keys(), stale
    for name, w in want.items():
        assert got[name].dtype == w.dtype and got[name].shape == w.shape, f"{stale} ({name})"
        assert np.abs(got[name] - w).max(initial=0) <= 1e-6 * np.abs(w).max(initial=1), f"{stale} ({name})"


def test_eval_detector_scores_the_exported_file_as_the_weights(tmp_path):
    """`eval_detector --exported` (how an int8 file is held to its bound) scores the float file as torch
    scores the weights: the same test frames, the same bands and decoy count."""
    from experiments.training import eval_detector

    argv = ["--expert", "near", "--weights", str(ROOT / "weights/near.pt"), "--n-per-band", "3", "--n-negative", "4"]
    torch_m = eval_detector.main([*argv, "--out", str(tmp_path / "torch")])
    ort_m = eval_detector.main([*argv, "--out", str(tmp_path / "ort"), "--exported", str(ROOT / "weights/near.onnx")])
    assert ort_m["exported"].endswith("near.onnx") and ort_m["quantization"] == "none"
    for band, m in torch_m["bands"].items():
        assert ort_m["bands"][band]["map50"] == pytest.approx(m["map50"], abs=1e-6), band
    assert (ort_m["decoy_fp_per_100"], ort_m["recall"]) == (torch_m["decoy_fp_per_100"], torch_m["recall"])
    ov_m = eval_detector.main([*argv, "--out", str(tmp_path / "ov"), "--backend", "openvino"])
    assert ov_m["backend"] == "openvino" and ov_m["exported"].endswith("near.onnx") and ov_m["arithmetic"] == "f32"
    for band, m in torch_m["bands"].items():
        assert ov_m["bands"][band]["map50"] == pytest.approx(m["map50"], abs=1e-6), band


MAX_MAP50_DROP = 0.01  # issue 14's bound on a reduced-precision expert, per band of the test set


@pytest.fixture(scope="module")
def test_set():
    """eval_detector's test set as the model card's table scores it (its default seed, sizes and weathers)."""
    from experiments.training import eval_detector

    a = eval_detector.parse_args(["--expert", "far", "--weights", str(ROOT / "weights/far.pt"), "--out", "unused"])
    return eval_detector.render_test_set(a.test_seed, a.n_per_band, a.n_negative, a.weathers, a.occlusion)


@pytest.mark.parametrize("expert", ["far", "near"])
def test_openvino_bf16_stays_within_the_bound_on_the_test_set(test_set, expert):
    from experiments.training.eval_detector import evaluate

    pt = ROOT / "weights" / f"{expert}.pt"
    ref, _ = evaluate(expert, pt, test_set, 0.5, load_expert(pt, "onnxruntime", conf_threshold=0.001))
    bf16_ex = load_expert(pt, "openvino", conf_threshold=0.001, precision="bf16")
    got, _ = evaluate(expert, pt, test_set, 0.5, bf16_ex)
    drops = {band: round(ref["bands"][band]["map50"] - m["map50"], 4) for band, m in got["bands"].items()}
    print(f"\n{expert} openvino {bf16_ex.precision}: mAP50 drop per band {drops}, decoy FP/100 "
          f"{ref['decoy_fp_per_100']} -> {got['decoy_fp_per_100']}")
    assert got["arithmetic"] == bf16_ex.precision and ref["n_negative"] >= 100
    assert max(drops.values()) <= MAX_MAP50_DROP, drops
    assert got["decoy_fp_per_100"] <= ref["decoy_fp_per_100"]


def test_eval_detector_refuses_another_experts_exported_file(tmp_path):
    from experiments.training import eval_detector

    with pytest.raises(SystemExit, match="near.onnx"):
        eval_detector.main(["--expert", "far", "--weights", str(ROOT / "weights/far.pt"), "--out", str(tmp_path),
                            "--exported", str(ROOT / "weights/near.onnx")])


@pytest.fixture(scope="module")
def far_windowed():
    """The shipped far expert with its window network (fusion's --schedule-window), on torch and OpenVINO."""
    pt = ROOT / "weights" / "far.pt"
    return {b: load_expert(pt, b, window_input=416) for b in ("torch", "openvino")}


def test_the_far_experts_window_finds_the_pad_where_the_whole_frame_does(frames, far_windowed):
    """On validation frames, a window of the frame centred 20 px off the whole frame's top box (the pad as
    fusion last saw it, one frame earlier) gives that box again, in frame px, within 2 px; OpenVINO's window
    gives torch's window boxes within 1e-3 px, as on the whole frame."""
    from detector.inference import window_at

    ref, ov = far_windowed["torch"], far_windowed["openvino"]
    assert ov.backend == "openvino" and ov.window_input == 416 == ref.window_input
    compared = 0
    for i, img in enumerate(frames["far"]):
        whole = ref.detect(img, with_sigma=True)
        if not len(whole):
            continue  # a pad-free frame: nothing to centre a window on
        window = window_at(img.shape[:2], whole[0, :2] + np.array([20.0, -12.0]), 416, 832)
        want, got = ref.detect(img, with_sigma=True, window=window), ov.detect(img, with_sigma=True, window=window)
        assert len(want), f"frame {i}: the window {window} lost the pad at {whole[0, :4]}"
        assert np.abs(want[0, :2] - whole[0, :2]).max() <= 2.0, f"frame {i}: {want[0, :4]} vs {whole[0, :4]}"
        assert abs(float(want[0, 4]) - float(whole[0, 4])) <= 0.15
        assert got.shape == want.shape and np.abs(got[:, :4] - want[:, :4]).max() <= MAX_BOX_DIFF_PX
        compared += 1
    assert compared >= len(frames["far"]) // 2, "too few frames with a pad for the comparison to mean anything"
