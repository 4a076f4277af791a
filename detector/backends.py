"""The experts' inference backends: torch (the weights file), or the exported ONNX file beside it run by
ONNX Runtime, without torch.

    load_expert("weights/far.pt", "onnxruntime", conf_threshold=0.5, nms_iou=0.5, threads=1)

An exported expert takes the frame checks, resize, numpy decoding and NMS of
:mod:`detector.inference`, and its network from ``weights/<far|near>.onnx``,
which must say it was exported from the very weights file given (its sha256,
:mod:`detector.exported`). A file that is missing, unreadable, of another
format or made from other weights is refused in one log line naming it and
why, and the expert then runs the weights file with torch (said in that line:
never a silent fallback). Importing this module loads neither torch nor ONNX
Runtime; each is imported when an expert of its backend is built.

OpenVINO 2026.5 was tried on the same file and left out: on this CPU it was
slower than ONNX Runtime for both experts (near 51.4 / far 138.9 ms against
47.9 / 131.0, torch 60.9 / 151.8, one bench.detector run) and held more
memory (160 / 190 MB against 115 / 153). On a later host (AMD Zen 5, AVX-512
with VNNI and BF16; session 26) its float network was again slower (11.3 /
31.1 ms against ONNX Runtime's 7.6 / 22.0, the network alone); only int8 made
it faster (5.5 / 16.5 ms), and int8 breaks the far expert's accuracy bound
(weights/MODEL_CARD.md, "Exported files").
"""
from __future__ import annotations

import logging
import os

import numpy as np

from detector.errors import ExportedFileError, WeightsError, one_line
from detector.exported import INPUT_NAME, ExportInfo, check_metadata, exported_path
from detector.inference import decode, preprocess_nchw, scale_boxes, validate_frame

log = logging.getLogger(__name__)

BACKENDS = ("torch", "onnxruntime")
DEVICES = ("cpu", "cuda")  # where the network runs (detector.expert.check_device)


class OnnxRuntimeNet:
    """The exported network in an ONNX Runtime session: ``net(x)`` -> the head levels, numpy float32."""

    def __init__(self, path, threads: int = 1, device: str = "cpu"):
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads, so.inter_op_num_threads = int(threads), 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.log_severity_level = 3  # errors only: a refused file is reported by us, in one line
        # Idle pool threads sleep instead of spinning: two experts and the light services share two cores.
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        try:
            self.session = ort.InferenceSession(str(path), so, providers=providers(device))
        except Exception as exc:  # noqa: BLE001 - ORT raises its own types (InvalidProtobuf, Fail, ...) for bad bytes
            raise ExportedFileError(f"{path}: not a readable ONNX file ({one_line(exc)})") from None
        self.metadata = dict(self.session.get_modelmeta().custom_metadata_map)
        self.input_shape = tuple(self.session.get_inputs()[0].shape)
        self.output_names = [o.name for o in self.session.get_outputs()]

    def __call__(self, x: np.ndarray) -> list[np.ndarray]:
        return self.session.run(self.output_names, {INPUT_NAME: x})


def providers(device: str) -> list[str]:
    """ONNX Runtime's execution providers for ``device``; NoDeviceError where it has no CUDA provider."""
    if device == "cpu":
        return ["CPUExecutionProvider"]
    import onnxruntime as ort

    if "CUDAExecutionProvider" not in ort.get_available_providers():
        raise NoDeviceError(f"onnxruntime {ort.__version__} has no CUDA provider (it needs the onnxruntime-gpu build)")
    return ["CUDAExecutionProvider", "CPUExecutionProvider"]


class NoDeviceError(RuntimeError):
    """The backend cannot run on the device asked for."""


class ExportedExpert:
    """An expert whose network runs from an exported file in ONNX Runtime: the interface of
    :class:`detector.expert.Expert`.

    Args:
        path: the exported file (``weights/far.onnx``).
        weights: the weights file it must have been exported from (its sha256 is checked).
        conf_threshold, nms_iou: as the torch expert's.
        threads: the runtime's intra-op threads (this session only; inter-op: 1).
    Raises:
        ExportedFileError: ``path`` is refused (one line naming it and why).
        WeightsError: ``weights`` is missing.
    """

    backend = "onnxruntime"

    def __init__(self, path, weights, *, conf_threshold: float = 0.5, nms_iou: float = 0.5, threads: int = 1,
                 device: str = "cpu"):
        self.path, self.device = str(path), device
        if not os.path.isfile(self.path):
            raise ExportedFileError(f"{path}: not found (write it with python -m experiments.export)")
        self.net = OnnxRuntimeNet(path, threads, device)
        self.info: ExportInfo = check_metadata(path, self.net.metadata, weights)
        _check_graph(path, self.info, self.net)
        self.input_size = self.info.input_size
        self.conf_threshold, self.nms_iou = float(conf_threshold), float(nms_iou)
        self.meta = {"exported": self.path, "weights": str(weights), "quantization": self.info.quantization}
        self.calibration = self.info.calibration

    def detect(self, image_rgb: np.ndarray, with_sigma: bool = False) -> np.ndarray:
        """Helipad boxes ``(N, 5)`` [u, v, w, h, conf] (``(N, 6)`` with the centre's sigma) in frame px,
        conf descending (as Expert.detect)."""
        validate_frame(image_rgb)
        levels = self.net(preprocess_nchw(image_rgb, self.input_size))
        boxes = decode(levels, reg_max=self.info.reg_max, strides=self.info.strides,
                       conf_threshold=self.conf_threshold, nms_iou=self.nms_iou, with_sigma=with_sigma)
        return scale_boxes(boxes, self.input_size, image_rgb.shape[:2])


def _check_graph(path, info: ExportInfo, net) -> None:
    """The graph's input and outputs are what the metadata says (a file edited by hand, or another network)."""
    want_in = (1, 3, info.input_size, info.input_size)
    if tuple(net.input_shape) != want_in:
        raise ExportedFileError(f"{path}: input shape {tuple(net.input_shape)}, metadata says {want_in}")
    if net.output_names != info.output_names:
        raise ExportedFileError(f"{path}: outputs {net.output_names}, expected {info.output_names}")


def load_expert(weights, backend: str = "torch", *, conf_threshold: float = 0.5, nms_iou: float = 0.5,
                threads: int = 1, exported: str | None = None, device: str = "cpu"):
    """The expert of weights file ``weights`` on ``backend``; an exported file that is refused, or a
    runtime that cannot use ``device``, falls back to torch, logged at WARNING naming the file, why, and
    the fallback.

    Args:
        exported: the exported file (default: beside the weights, :func:`detector.exported.exported_path`).
        device: ``cpu`` or ``cuda`` (see :class:`detector.expert.Expert`).
    Raises:
        WeightsError: the weights file itself is missing or bad (no backend can run it).
        ValueError: ``device`` is not one this machine has (torch cannot run there either).
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend {backend!r}: expected one of {BACKENDS}")
    if backend == "onnxruntime":
        path = exported or exported_path(weights)
        try:
            return ExportedExpert(path, weights, conf_threshold=conf_threshold, nms_iou=nms_iou, threads=threads,
                                  device=device)
        except ExportedFileError as e:
            log.warning("%s backend refused %s; falling back to %s with torch", backend, e, weights)
        except ImportError as e:  # a runtime missing from this install: say so, run torch
            log.warning("%s backend not installed (%s); falling back to %s with torch", backend, e, weights)
        except NoDeviceError as e:
            log.warning("%s backend cannot run on %s: %s; falling back to %s with torch", backend, device, e, weights)
    from detector.expert import Expert  # torch is imported only here

    return Expert(str(weights), input_size=None, conf_threshold=conf_threshold, nms_iou=nms_iou, threads=threads,
                  device=device)


__all__ = ["BACKENDS", "DEVICES", "ExportedExpert", "ExportedFileError", "NoDeviceError", "OnnxRuntimeNet",
           "WeightsError", "load_expert"]
