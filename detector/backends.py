"""The experts' inference backends: torch (the weights file), or the exported ONNX file beside it run by
ONNX Runtime or OpenVINO, without torch.

    load_expert("weights/far.pt", "onnxruntime", conf_threshold=0.5, nms_iou=0.5, threads=1)
    load_expert("weights/far.pt", "openvino", precision="bf16")

An exported expert takes the frame checks, resize, numpy decoding and NMS of
:mod:`detector.inference`, and its network from ``weights/<far|near>.onnx``,
which must say it was exported from the very weights file given (its sha256,
:mod:`detector.exported`). A file that is missing, unreadable, of another
format or made from other weights is refused in one log line naming it and
why, and the expert then runs the weights file with torch (said in that line:
never a silent fallback). Importing this module loads neither torch nor a
runtime; each is imported when an expert of its backend is built.

Precision (``precision``, EXPERT_PRECISION): ``f32`` everywhere gives torch's
boxes within 1e-3 px (tests/training/test_backend_parity.py). ``bf16`` is
OpenVINO's alone: its CPU plugin runs the convolutions in bfloat16 on a CPU
with AVX512_BF16 or AMX (f32 accumulation), about 1.5x faster than f32 on
the AMD Zen 5 host of session 27; its boxes are not torch's, so it is held to
issue 14's reduced-precision bound on the test set instead (weights/MODEL_CARD.md,
"Exported files"). On a CPU without bf16 OpenVINO runs f32, and the expert
says so at WARNING.

OpenVINO's f32 was measured slower than ONNX Runtime's on both hosts
(sessions 25-26: near 51.4 / far 138.9 ms a frame against 47.9 / 131.0 on
the first; the network alone 11.3 / 31.1 ms against 7.6 / 22.0 on Zen 5);
static int8 (experiments.export --int8) breaks the far expert's accuracy bound
on either runtime.
"""
from __future__ import annotations

import ctypes
import functools
import logging
import os

import numpy as np

from detector.errors import ExportedFileError, WeightsError, one_line
from detector.exported import INPUT_NAME, ExportInfo, check_metadata, exported_path
from detector.inference import (WindowInputError, check_window_input, decode, network_for, preprocess_nchw, scale_boxes,
                                shift_boxes, validate_frame, window_view)

log = logging.getLogger(__name__)

BACKENDS = ("torch", "onnxruntime", "openvino")
EXPORTED_BACKENDS = ("onnxruntime", "openvino")  # run the exported file, without torch
PRECISIONS = ("f32", "bf16")  # the network's arithmetic; bf16: openvino only
DEVICES = ("cpu", "cuda")  # where the network runs (detector.expert.check_device)


class OnnxRuntimeNet:
    """The exported network in an ONNX Runtime session: ``net(x)`` -> the head levels, numpy float32."""

    precision = "f32"  # ONNX Runtime's CPU kernels here: no bf16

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


@functools.cache  # one OpenVINO Core per process, not one per expert recorded
def cpu_precision(precision: str) -> str:
    """What OpenVINO's CPU plugin runs when asked for ``precision`` on this machine: bf16 only where the CPU has
    bf16 instructions (OPTIMIZATION_CAPABILITIES), else f32, as :class:`OpenVinoNet` compiles it. A run's record
    holds this, not the request: boxes at bf16 and at f32 differ, so trials flown on two kinds of CPU must not
    be mixed in one run."""
    if precision != "bf16":
        return precision
    import openvino as ov

    return "bf16" if "BF16" in ov.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES") else "f32"


class OpenVinoNet:
    """The exported network compiled by OpenVINO's CPU plugin: ``net(x)`` -> the head levels, numpy float32.

    ``precision``: ``f32``, or ``bf16`` where the CPU has it (else f32, :attr:`precision` says which ran).
    The inference runs on the calling thread's request (one stream, ``threads`` threads, no pinning: the
    experts share the cores with the light services, and EXPERT_CPUS is the process's own affinity).
    ``side``: compile the (fully convolutional) network for a square input of this side instead of the file's
    (the expert's window, :attr:`ExportedExpert.window_input`)."""

    def __init__(self, path, threads: int = 1, device: str = "cpu", precision: str = "f32", side: int = 0):
        import openvino as ov

        if device != "cpu":
            raise NoDeviceError(f"openvino {ov.__version__} runs on the CPU here (its GPU plugin is Intel's, not CUDA)")
        core = ov.Core()
        try:
            model = core.read_model(str(path))
            if side:
                model.reshape([1, 3, side, side])
            self.compiled = core.compile_model(model, "CPU", {
                "INFERENCE_NUM_THREADS": int(threads), "NUM_STREAMS": 1, "PERFORMANCE_HINT": "LATENCY",
                "INFERENCE_PRECISION_HINT": precision, "ENABLE_CPU_PINNING": False})
            self.metadata = _rt_metadata(model)
            self.input_shape = tuple(d.get_length() if d.is_static else -1 for d in model.inputs[0].get_partial_shape())
            self.output_names = [o.get_any_name() for o in model.outputs]
            self._outputs = [self.compiled.output(n) for n in self.output_names]
        except Exception as exc:  # noqa: BLE001 - OpenVINO raises RuntimeError subclasses of its own for bad bytes
            raise ExportedFileError(f"{path}: not a readable ONNX file ({one_line(exc)})") from None
        self.precision = self.compiled.get_property("INFERENCE_PRECISION_HINT").get_type_name()  # what runs
        self.request = self.compiled.create_infer_request()
        del model  # the compiled network holds what it needs

    def warm_up(self) -> None:
        """One inference on zeros (the plugin allocates its buffers on the first), then the heap compiling and
        that first call freed goes back to the OS: ~25 MB less resident for the far expert at bf16."""
        self(np.zeros(self.input_shape, np.float32))
        release_freed_heap()

    def __call__(self, x: np.ndarray) -> list[np.ndarray]:
        # Shared, not copied: the frame's tensor is read in place, and the outputs are decoded before the next call.
        result = self.request.infer({0: x}, share_inputs=True, share_outputs=True)
        return [np.asarray(result[o]) for o in self._outputs]


def release_freed_heap() -> None:
    """Give the heap's freed pages back to the OS (glibc's malloc_trim; nothing elsewhere)."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # not glibc
        pass


def _rt_metadata(model) -> dict[str, str]:
    """An ONNX file's metadata_props as OpenVINO keeps them (its rt_info under ``framework``), all strings."""
    if not model.has_rt_info(["framework"]):
        return {}
    keys = model.get_rt_info(["framework"]).astype(dict)
    return {k: model.get_rt_info(["framework", k]).astype(str) for k in keys}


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
    """An expert whose network runs from an exported file in ONNX Runtime or OpenVINO: the interface of
    :class:`detector.expert.Expert`.

    Args:
        path: the exported file (``weights/far.onnx``).
        weights: the weights file it must have been exported from (its sha256 is checked).
        conf_threshold, nms_iou: as the torch expert's.
        threads: the runtime's intra-op threads (this session only; inter-op: 1).
        backend: ``onnxruntime`` or ``openvino``.
        precision: ``f32``, or ``bf16`` (openvino only; see the module docstring).
        window_input: the side, px, of the network compiled a second time for :meth:`detect`'s window
            (0: none; openvino only).
    Raises:
        ExportedFileError: ``path`` is refused (one line naming it and why).
        WindowInputError: ``window_input`` is not one this backend and expert can run.
        WeightsError: ``weights`` is missing.
        ValueError: an unknown backend, or a precision the backend does not have.
        NoDeviceError: the backend cannot run on ``device``.
    """

    def __init__(self, path, weights, *, conf_threshold: float = 0.5, nms_iou: float = 0.5, threads: int = 1,
                 device: str = "cpu", backend: str = "onnxruntime", precision: str = "f32", window_input: int = 0):
        check_precision(backend, precision)
        self.path, self.device, self.backend = str(path), device, backend
        if not os.path.isfile(self.path):
            raise ExportedFileError(f"{path}: not found (write it with python -m experiments.export)")
        if backend == "openvino":
            self.net = OpenVinoNet(path, threads, device, precision)
            if self.net.precision != precision:
                log.warning("openvino: %s asked for, this CPU runs %s (no bf16 instructions)", precision,
                            self.net.precision)
        else:
            self.net = OnnxRuntimeNet(path, threads, device)
        self.precision = self.net.precision
        self.info: ExportInfo = check_metadata(path, self.net.metadata, weights)
        _check_graph(path, self.info, self.net)
        self.input_size = self.info.input_size
        self.window_input, self.window_net = check_window_input(window_input, self.input_size, backend), None
        if backend == "openvino":
            self.net.warm_up()  # only once the file is known to be the expert's (its input shape checked)
            if self.window_input:
                self.window_net = OpenVinoNet(path, threads, device, precision, side=self.window_input)
                self.window_net.warm_up()
        self.conf_threshold, self.nms_iou = float(conf_threshold), float(nms_iou)
        self.meta = {"exported": self.path, "weights": str(weights), "quantization": self.info.quantization,
                     "backend": backend, "precision": self.precision}
        self.calibration = self.info.calibration

    def detect(self, image_rgb: np.ndarray, with_sigma: bool = False, window=None) -> np.ndarray:
        """Helipad boxes ``(N, 5)`` [u, v, w, h, conf] (``(N, 6)`` with the centre's sigma) in frame px,
        conf descending (as Expert.detect); ``window`` ``(x0, y0, w, h)``: only that part of the frame, read
        by the network at :attr:`window_input` (:func:`detector.inference.window_at`)."""
        validate_frame(image_rgb)
        net, size = network_for(window, (self.net, self.input_size), (self.window_net, self.window_input))
        img = window_view(image_rgb, window)
        levels = net(preprocess_nchw(img, size))
        boxes = decode(levels, reg_max=self.info.reg_max, strides=self.info.strides,
                       conf_threshold=self.conf_threshold, nms_iou=self.nms_iou, with_sigma=with_sigma)
        return shift_boxes(scale_boxes(boxes, size, img.shape[:2]), window)


def check_precision(backend: str, precision: str) -> None:
    """ValueError unless ``backend`` is known and can run ``precision`` (bf16: openvino only)."""
    if backend not in BACKENDS:
        raise ValueError(f"backend {backend!r}: expected one of {BACKENDS}")
    if precision not in PRECISIONS:
        raise ValueError(f"precision {precision!r}: expected one of {PRECISIONS}")
    if precision == "bf16" and backend != "openvino":
        raise ValueError(f"precision bf16: only the openvino backend runs bf16 ({backend} runs f32)")


def _check_graph(path, info: ExportInfo, net) -> None:
    """The graph's input and outputs are what the metadata says (a file edited by hand, or another network)."""
    want_in = (1, 3, info.input_size, info.input_size)
    if tuple(net.input_shape) != want_in:
        raise ExportedFileError(f"{path}: input shape {tuple(net.input_shape)}, metadata says {want_in}")
    if net.output_names != info.output_names:
        raise ExportedFileError(f"{path}: outputs {net.output_names}, expected {info.output_names}")


def load_expert(weights, backend: str = "torch", *, conf_threshold: float = 0.5, nms_iou: float = 0.5,
                threads: int = 1, exported: str | None = None, device: str = "cpu", precision: str = "f32",
                window_input: int = 0):
    """The expert of weights file ``weights`` on ``backend``; an exported file that is refused, or a
    runtime that cannot use ``device``, falls back to torch (f32), logged at WARNING naming the file, why,
    and the fallback.

    Args:
        exported: the exported file (default: beside the weights, :func:`detector.exported.exported_path`).
        device: ``cpu`` or ``cuda`` (see :class:`detector.expert.Expert`).
        precision: ``f32`` or ``bf16`` (openvino only).
        window_input: the side, px, of a second network input for a window of the frame (0: none; openvino
            or torch; :func:`check_window_input`).
    Raises:
        WeightsError: the weights file itself is missing or bad (no backend can run it).
        ValueError: an unknown backend or precision, or bf16 on a backend without it; or ``device`` is not
            one this machine has (torch cannot run there either).
    """
    check_precision(backend, precision)
    if backend in EXPORTED_BACKENDS:
        path = exported or exported_path(weights)
        try:
            return ExportedExpert(path, weights, conf_threshold=conf_threshold, nms_iou=nms_iou, threads=threads,
                                  device=device, backend=backend, precision=precision, window_input=window_input)
        except ExportedFileError as e:
            log.warning("%s backend refused %s; falling back to %s with torch", backend, e, weights)
        except ImportError as e:  # a runtime missing from this install: say so, run torch
            log.warning("%s backend not installed (%s); falling back to %s with torch", backend, e, weights)
        except NoDeviceError as e:
            log.warning("%s backend cannot run on %s: %s; falling back to %s with torch", backend, device, e, weights)
    from detector.expert import Expert  # torch is imported only here

    return Expert(str(weights), input_size=None, conf_threshold=conf_threshold, nms_iou=nms_iou, threads=threads,
                  device=device, window_input=window_input)


__all__ = ["BACKENDS", "DEVICES", "EXPORTED_BACKENDS", "PRECISIONS", "ExportedExpert", "ExportedFileError",
           "NoDeviceError", "OnnxRuntimeNet", "OpenVinoNet", "WeightsError", "WindowInputError", "check_precision",
           "check_window_input", "load_expert"]
