"""The experts' inference backends: torch (the weights file), or the exported ONNX file beside it run by
ONNX Runtime or OpenVINO, without torch.

    load_expert("weights/far.pt", "onnxruntime", conf_threshold=0.5, nms_iou=0.5, threads=1)

An exported expert takes the frame checks, resize, numpy decoding and NMS of
:mod:`detector.inference`, and its network from ``weights/<far|near>.onnx``,
which must say it was exported from the very weights file given (its sha256,
:mod:`detector.exported`). A file that is missing, unreadable, of another
format or made from other weights is refused in one log line naming it and
why, and the expert then runs the weights file with torch (said in that line:
never a silent fallback). Importing this module loads neither torch nor a
runtime; each is imported when an expert of its backend is built.
"""
from __future__ import annotations

import logging
import os

import numpy as np

from detector.errors import ExportedFileError, WeightsError
from detector.exported import INPUT_NAME, ExportInfo, check_metadata, exported_path
from detector.inference import decode, preprocess_nchw, scale_boxes, validate_frame

log = logging.getLogger(__name__)

BACKENDS = ("torch", "onnxruntime", "openvino")


def _one_line(exc: BaseException) -> str:
    """``Type: first line`` of a runtime's exception (theirs run to many lines)."""
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0][:200]}" if text else type(exc).__name__


class OnnxRuntimeNet:
    """The exported network in an ONNX Runtime session: ``net(x)`` -> the head levels, numpy float32."""

    def __init__(self, path, threads: int = 1):
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads, so.inter_op_num_threads = int(threads), 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.log_severity_level = 3  # errors only: a refused file is reported by us, in one line
        # Idle pool threads sleep instead of spinning: two experts and the light services share two cores.
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        try:
            self.session = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        except Exception as exc:  # noqa: BLE001 - ORT raises its own types (InvalidProtobuf, Fail, ...) for bad bytes
            raise ExportedFileError(f"{path}: not a readable ONNX file ({_one_line(exc)})") from None
        self.metadata = dict(self.session.get_modelmeta().custom_metadata_map)
        self.input_shape = tuple(self.session.get_inputs()[0].shape)
        self.output_names = [o.name for o in self.session.get_outputs()]

    def __call__(self, x: np.ndarray) -> list[np.ndarray]:
        return self.session.run(self.output_names, {INPUT_NAME: x})


class OpenVinoNet:
    """The exported network compiled by OpenVINO for this CPU, f32, one stream, ``threads`` threads."""

    def __init__(self, path, threads: int = 1):
        import openvino as ov

        core = ov.Core()
        try:
            model = core.read_model(str(path))
            frame = model.get_rt_info()["framework"] if model.has_rt_info(["framework"]) else {}
            # ONNX metadata_props, as OpenVINO keeps them (values are OVAny: read each as str)
            self.metadata = {k: model.get_rt_info(["framework", k]).astype(str) for k in frame}
            self.input_shape = tuple(model.inputs[0].get_shape())
            self.output_names = [o.get_any_name() for o in model.outputs]
            compiled = core.compile_model(model, "CPU", {
                "INFERENCE_NUM_THREADS": int(threads), "NUM_STREAMS": 1, "PERFORMANCE_HINT": "LATENCY",
                "INFERENCE_PRECISION_HINT": "f32"})  # f32: a bf16/f16 CPU path would break parity with torch
        except Exception as exc:  # noqa: BLE001 - OpenVINO raises RuntimeError with pages of context
            raise ExportedFileError(f"{path}: OpenVINO cannot read it ({_one_line(exc)})") from None
        self.request = compiled.create_infer_request()
        self._outputs = [compiled.output(n) for n in self.output_names]

    def __call__(self, x: np.ndarray) -> list[np.ndarray]:
        res = self.request.infer({INPUT_NAME: x})
        return [res[o] for o in self._outputs]


_NETS = {"onnxruntime": OnnxRuntimeNet, "openvino": OpenVinoNet}


class ExportedExpert:
    """An expert whose network runs from an exported file: the interface of :class:`detector.expert.Expert`.

    Args:
        path: the exported file (``weights/far.onnx``).
        weights: the weights file it must have been exported from (its sha256 is checked).
        backend: ``onnxruntime`` or ``openvino``.
        conf_threshold, nms_iou: as the torch expert's.
        threads: the runtime's intra-op threads (this session only; inter-op: 1).
    Raises:
        ExportedFileError: ``path`` is refused (one line naming it and why).
        WeightsError: ``weights`` is missing.
    """

    def __init__(self, path, weights, backend: str = "onnxruntime", *, conf_threshold: float = 0.5,
                 nms_iou: float = 0.5, threads: int = 1):
        if backend not in _NETS:
            raise ValueError(f"backend {backend!r}: expected one of {tuple(_NETS)}")
        self.backend, self.path = backend, str(path)
        if not os.path.isfile(self.path):
            raise ExportedFileError(f"{path}: not found (write it with python -m experiments.export)")
        self.net = _NETS[backend](path, threads)
        self.info: ExportInfo = check_metadata(path, self.net.metadata, weights)
        _check_graph(path, self.info, self.net)
        self.input_size = self.info.input_size
        self.conf_threshold, self.nms_iou = float(conf_threshold), float(nms_iou)
        self.meta = {"exported": self.path, "weights": str(weights), "quantization": self.info.quantization}

    def detect(self, image_rgb: np.ndarray) -> np.ndarray:
        """Helipad boxes ``(N, 5)`` [u, v, w, h, conf] in frame px, conf descending (as Expert.detect)."""
        validate_frame(image_rgb)
        levels = self.net(preprocess_nchw(image_rgb, self.input_size))
        boxes = decode(levels, reg_max=self.info.reg_max, strides=self.info.strides,
                       conf_threshold=self.conf_threshold, nms_iou=self.nms_iou)
        return scale_boxes(boxes, self.input_size, image_rgb.shape[:2])


def _check_graph(path, info: ExportInfo, net) -> None:
    """The graph's input and outputs are what the metadata says (a file edited by hand, or another network)."""
    want_in = (1, 3, info.input_size, info.input_size)
    if tuple(net.input_shape) != want_in:
        raise ExportedFileError(f"{path}: input shape {tuple(net.input_shape)}, metadata says {want_in}")
    if net.output_names != info.output_names:
        raise ExportedFileError(f"{path}: outputs {net.output_names}, expected {info.output_names}")


def load_expert(weights, backend: str = "torch", *, conf_threshold: float = 0.5, nms_iou: float = 0.5,
                threads: int = 1, exported: str | None = None):
    """The expert of weights file ``weights`` on ``backend``; an exported file that is refused falls back to
    torch, logged at WARNING naming the file, why, and the fallback.

    Args:
        exported: the exported file (default: beside the weights, :func:`detector.exported.exported_path`).
    Raises:
        WeightsError: the weights file itself is missing or bad (no backend can run it).
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend {backend!r}: expected one of {BACKENDS}")
    if backend != "torch":
        path = exported or exported_path(weights)
        try:
            return ExportedExpert(path, weights, backend, conf_threshold=conf_threshold, nms_iou=nms_iou,
                                  threads=threads)
        except ExportedFileError as e:
            log.warning("%s backend refused %s; falling back to %s with torch", backend, e, weights)
        except ImportError as e:  # a runtime missing from this install: say so, run torch
            log.warning("%s backend not installed (%s); falling back to %s with torch", backend, e, weights)
    from detector.expert import Expert  # torch is imported only here

    return Expert(str(weights), input_size=None, conf_threshold=conf_threshold, nms_iou=nms_iou, threads=threads)


__all__ = ["BACKENDS", "ExportedExpert", "ExportedFileError", "OnnxRuntimeNet", "OpenVinoNet", "WeightsError",
           "load_expert"]
