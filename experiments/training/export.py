"""Export an expert's fused inference network to ONNX, for the torch-free backends.

    python -m experiments.export --expert far|near [--weights W] [--out F] [--int8]

Reads the weights file (default ``weights/<expert>.pt``), folds BatchNorm as
the torch expert does, and writes the network, input ``images`` (1, 3, S, S)
and the three raw head levels out, to ``--out`` (default beside the weights:
``weights/far.onnx``), with the metadata of :mod:`detector.exported` (the
sha256 of the weights file, input size, reg_max, strides, and its confidence calibration). Before writing it
runs the file with ONNX Runtime on a frame and refuses to write one whose
head outputs differ from torch's by more than :data:`MAX_OUTPUT_DIFF`.
``--int8`` writes the statically quantised network instead (default
``weights/far.int8.onnx``), calibrated on validation frames only (scene seeds
200000+ far, 250000+ near). Ends with one line: the file, its size, and the
difference from torch.
"""
from __future__ import annotations

import argparse
import io
import logging
import os
import sys
import warnings
from pathlib import Path

import numpy as np

from common.argtypes import positive_int
from detector.errors import WeightsError
from detector.exported import INPUT_NAME, exported_path, metadata

log = logging.getLogger("export")

OPSET = 17  # ONNX Runtime 1.32 runs it; torch's legacy exporter writes it without onnxscript
MAX_OUTPUT_DIFF = 1e-3  # head logits, abs: float reordering gives ~1e-5; more means a wrong graph
PRODUCER = "dual-expert-landing experiments.export"
CALIBRATION_FRAMES = 64  # int8: validation frames whose activation ranges set the scales


def export(expert: str, weights, out, int8: bool = False,
           calibration_frames: int = CALIBRATION_FRAMES) -> tuple[Path, float]:
    """Write the exported file of ``weights`` to ``out``; returns (out, max |ORT - torch| of the head outputs).

    ``int8``: the network statically quantised (:func:`quantize_int8`); its difference from torch is that of
    int8 arithmetic, so it is reported, not bounded (the test set decides: ``python -m experiments.eval_detector
    --exported``, weights/MODEL_CARD.md).
    Raises WeightsError (one line) for a missing or bad weights file, or one of the other expert's size.
    """
    model, x, info = _fused_model(expert, weights)
    proto = _to_onnx(model, x, info["strides"])
    quantization = "int8-static" if int8 else "none"
    if int8:
        proto = quantize_int8(proto, validation_frames(expert, calibration_frames), info["input_size"])
    del proto.metadata_props[:]
    for key, value in metadata(expert, weights, **info, quantization=quantization).items():
        proto.metadata_props.add(key=key, value=value)
    data = proto.SerializeToString()
    diff = max_output_diff(data, model, x)
    if not int8 and not diff <= MAX_OUTPUT_DIFF:
        raise WeightsError(f"{weights}: exported network differs from torch's by {diff:.2e} (> {MAX_OUTPUT_DIFF})")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, out)  # atomic: a crash mid-write never leaves a truncated file beside the weights
    return out, diff


def quantize_int8(proto, frames: list[np.ndarray], input_size: int):
    """``proto`` statically quantised by ONNX Runtime: QDQ, per-channel int8 weights on 7 bits (this CPU has
    no VNNI, whose absence makes 8-bit products saturate), uint8 activations, min-max ranges from ``frames``."""
    import tempfile

    import onnx
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static

    from detector.inference import preprocess_nchw

    class Frames(CalibrationDataReader):
        def __init__(self):
            self.inputs = iter([{INPUT_NAME: preprocess_nchw(f, input_size)} for f in frames])

        def get_next(self):
            return next(self.inputs, None)

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "int8.onnx"
        quantize_static(proto, out, Frames(), quant_format=QuantFormat.QDQ, per_channel=True, reduce_range=True,
                        activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8)
        return onnx.load(str(out))


def _fused_model(expert: str, weights):
    """The fused eval model (NCHW memory), a sample input (a validation frame) and its metadata."""
    import torch

    from detector.expert import EXPERT_INPUT_SIZE, load_weights, preprocess

    model, cfg, size, meta = load_weights(weights)
    if size != EXPERT_INPUT_SIZE[expert]:
        raise WeightsError(f"{weights}: input {size} px is not the {expert} expert's {EXPERT_INPUT_SIZE[expert]} px "
                           "(near and far swapped?)")
    model = model.to(memory_format=torch.contiguous_format)  # NCHW: ONNX's layout
    x = preprocess(validation_frames(expert, 1)[0], size).contiguous()
    info = {"input_size": size, "reg_max": cfg.reg_max, "num_classes": cfg.num_classes, "strides": tuple(model.strides),
            "calibration": meta.get("calibration")}  # carried into the exported file: its experts apply it too
    return model, x, info


def validation_frames(expert: str, n: int, seed: int = 0) -> list[np.ndarray]:
    """``n`` frames of ``expert``'s validation split, as make_dataset renders it (scene seeds 200000+ far,
    250000+ near; a quarter pad-free over decoy roofs): never the training or test scenes."""
    from experiments.training.make_dataset import SPLIT_SEEDS, SampleSource

    first = SPLIT_SEEDS["val"] + (0 if expert == "far" else 50_000)
    src = SampleSource(expert, first, np.random.default_rng([seed, first]))
    return [src.draw().image for _ in range(n)]


def _to_onnx(model, x, strides):
    import onnx
    import torch

    buf = io.BytesIO()
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the legacy exporter's deprecation and tracer notes
        torch.onnx.export(model, (x,), buf, dynamo=False, opset_version=OPSET, input_names=[INPUT_NAME],
                          output_names=[f"p{s}" for s in strides], do_constant_folding=True)
    proto = onnx.load_from_string(buf.getvalue())
    proto.producer_name, proto.doc_string = PRODUCER, "fused helipad expert; metadata: detector/exported.py"
    onnx.checker.check_model(proto)
    return proto


def max_output_diff(data: bytes, model, x) -> float:
    """Largest abs difference of the head outputs of ``data`` under ONNX Runtime and of ``model`` on ``x``."""
    import onnxruntime as ort
    import torch

    sess = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
    got = sess.run(None, {INPUT_NAME: x.numpy()})
    with torch.inference_mode():
        want = model(x)
    return float(max(np.abs(g - w.numpy()).max() for g, w in zip(got, want)))


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m experiments.export", description=__doc__.splitlines()[0])
    p.add_argument("--expert", required=True, choices=("far", "near"))
    p.add_argument("--weights", type=Path, default=None,
                   help="the expert's weights file (default: weights/<expert>.pt)")
    p.add_argument("--out", type=Path, default=None,
                   help="the ONNX file to write (default: beside the weights, .onnx)")
    p.add_argument("--int8", action="store_true",
                   help="static int8 quantisation, calibrated on validation frames "
                        "(default out: weights/<expert>.int8.onnx)")
    p.add_argument("--calibration-frames", type=positive_int("--calibration-frames"), default=CALIBRATION_FRAMES,
                   help=f"--int8: validation frames to calibrate on (default: {CALIBRATION_FRAMES})")
    a = p.parse_args(argv)
    a.weights = a.weights or Path("weights") / f"{a.expert}.pt"
    if not a.weights.is_file():
        p.error(f"--weights: {a.weights} not found")
    a.out = a.out or Path(exported_path(a.weights, "int8-static" if a.int8 else "none"))
    if a.out.resolve() == a.weights.resolve():
        p.error(f"--out: {a.out} is the weights file itself")
    return a


def main(argv=None) -> int:
    a = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        out, diff = export(a.expert, a.weights, a.out, a.int8, a.calibration_frames)
    except WeightsError as e:
        log.error("%s", e)
        return 1
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB) from {a.weights}: max |onnxruntime - torch| {diff:.1e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
