"""One helipad expert: weights file I/O, the shared preprocessing, and ``Expert.detect``.

Weights file (``torch.save`` of a plain dict, loadable with ``weights_only=True``):

| key          | type  | meaning                                                   |
|--------------|-------|-----------------------------------------------------------|
| format       | str   | always ``"dual-expert-landing/detector"``                 |
| version      | int   | ``1``                                                     |
| config       | dict  | ``dataclasses.asdict(DetectorConfig)``                    |
| input_size   | int   | side of the square network input, px (512 near, 832 far)  |
| state_dict   | dict  | the *unfused* model's tensors                             |
| meta         | dict  | free-form plain data (epochs, metrics, dataset, ...)      |
"""
from __future__ import annotations

import copy
import logging
import os
import warnings
from dataclasses import asdict, fields, replace

import numpy as np
import torch

from detector.calibration import Calibration
from detector.errors import WeightsError, one_line
from detector.inference import (EXPERT_INPUT_SIZE, check_window_input, network_for, resize, scale_boxes, shift_boxes,
                                validate_frame, window_view)
from detector.model import Detector, DetectorConfig, build_model, fuse_for_inference
from detector.postprocess import postprocess

__all__ = ["EXPERT_INPUT_SIZE", "FRAME_SIZE", "Expert", "WeightsError", "default_config", "load_weights",
           "preprocess", "save_weights", "scale_boxes", "validate_frame"]

log = logging.getLogger(__name__)

WEIGHTS_FORMAT = "dual-expert-landing/detector"
WEIGHTS_VERSION = 1
FRAME_SIZE = 448  # default camera frame side, px

# Chosen for the per-frame budget on one CPU thread (near <= 30 ms, far <= 80 ms,
# see bench/detector.py): YOLOv8 layout at width 0.125 with slim head branches;
# the far expert, with more time, gets a wider box branch for small targets.
_DEFAULT_CONFIGS = {
    "near": DetectorConfig(width_multiple=0.125, depth_multiple=0.33, box_channels=32, cls_channels=32),
    "far": DetectorConfig(width_multiple=0.125, depth_multiple=0.33, box_channels=48, cls_channels=32),
}


def default_config(expert: str) -> DetectorConfig:
    """A fresh copy of the default architecture of expert ``"near"`` or ``"far"``."""
    if expert not in _DEFAULT_CONFIGS:
        raise ValueError(f"unknown expert {expert!r}; expected one of {tuple(_DEFAULT_CONFIGS)}")
    return replace(_DEFAULT_CONFIGS[expert])


# --------------------------------------------------------------------------- weights I/O


def save_weights(path, model: Detector, cfg: DetectorConfig, input_size: int, meta: dict | None = None) -> None:
    """Write ``model``'s unfused state_dict with its config to ``path`` (see module docstring)."""
    if getattr(model, "is_fused", False):
        raise ValueError("cannot save a BN-fused model: save the training model instead")
    payload = {
        "format": WEIGHTS_FORMAT,
        "version": WEIGHTS_VERSION,
        "config": asdict(cfg),
        "input_size": int(input_size),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "meta": dict(meta or {}),
    }
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.tmp"
    torch.save(payload, tmp)
    os.replace(tmp, path)  # atomic: a crash mid-save never leaves a truncated weights file


def load_weights(path) -> tuple[Detector, DetectorConfig, int, dict]:
    """Read a weights file; returns ``(fused eval model, cfg, input_size, meta)``.

    Raises:
        WeightsError: one-line reason if the file is missing, not a torch file,
            corrupt or truncated, of the wrong format/version, or its
            state_dict does not match the architecture in its config.
    """
    payload = _read_payload(path)
    cfg = _parse_config(path, payload)
    input_size = payload.get("input_size")
    if not isinstance(input_size, int) or input_size <= 0 or input_size % 32:
        raise WeightsError(f"{path}: input_size {input_size!r} is not a positive multiple of 32")
    model = build_model(cfg)
    _load_state(path, model, payload.get("state_dict"))
    meta = payload.get("meta") or {}
    return fuse_for_inference(model), cfg, input_size, meta


def init_from(path, model: Detector) -> dict:
    """Load the parameters of weights file ``path`` into the trainable (unfused)
    ``model`` of the same architecture, to fine-tune it; returns the file's meta.

    Raises WeightsError as :func:`load_weights` does, or if the architectures differ.
    """
    payload = _read_payload(path)
    cfg = _parse_config(path, payload)
    if cfg != model.cfg:
        raise WeightsError(f"{path}: architecture {cfg} is not the model's {model.cfg}")
    _load_state(path, model, payload.get("state_dict"))
    return payload.get("meta") or {}


def _one_line(exc: BaseException) -> str:
    return one_line(exc, first_sentence=True, limit=160)


def _read_payload(path) -> dict:
    if not os.path.isfile(path):
        raise WeightsError(f"weights file not found: {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for bad bytes: UnpicklingError, RuntimeError, EOFError...
        raise WeightsError(f"{path}: not a readable torch weights file (corrupt, truncated or not from torch.save): "
                           f"{_one_line(exc)}") from exc
    if not isinstance(payload, dict) or payload.get("format") != WEIGHTS_FORMAT:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise WeightsError(f"{path}: wrong format {found!r}, expected {WEIGHTS_FORMAT!r}")
    if payload.get("version") != WEIGHTS_VERSION:
        raise WeightsError(f"{path}: unsupported version {payload.get('version')!r}, expected {WEIGHTS_VERSION}")
    return payload


def _parse_config(path, payload: dict) -> DetectorConfig:
    raw = payload.get("config")
    if not isinstance(raw, dict):
        raise WeightsError(f"{path}: missing config dict")
    known = {f.name for f in fields(DetectorConfig)}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise WeightsError(f"{path}: config has unknown fields {unknown}")
    try:
        return DetectorConfig(**raw)
    except (TypeError, ValueError) as exc:
        raise WeightsError(f"{path}: invalid config: {_one_line(exc)}") from exc


def _load_state(path, model: Detector, state) -> None:
    if not isinstance(state, dict):
        raise WeightsError(f"{path}: missing state_dict")
    expected = model.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    bad_shape = [
        f"{k} file {tuple(getattr(state[k], 'shape', ()))} vs model {tuple(v.shape)}"
        for k, v in expected.items()
        if k in state and (not torch.is_tensor(state[k]) or state[k].shape != v.shape)
    ]
    if missing or unexpected or bad_shape:
        problems = [
            f"{len(lst)} {what} (e.g. {lst[0]})"
            for lst, what in ((missing, "missing keys"), (unexpected, "unexpected keys"),
                              (bad_shape, "shape mismatches"))
            if lst
        ]
        raise WeightsError(f"{path}: state_dict does not match the architecture: {'; '.join(problems)}")
    model.load_state_dict(state)


# --------------------------------------------------------------------------- inference


def preprocess(image_rgb: np.ndarray, input_size: int) -> torch.Tensor:
    """Camera frame -> network input; the same for training data and inference.

    Args:
        image_rgb: ``(H, W, 3)`` RGB uint8 frame, any size.
        input_size: side of the square network input, px (a multiple of 32).
    Returns:
        ``(1, 3, S, S)`` float32 in 0..1 (RGB), resized with ``cv2.INTER_LINEAR``
        without keeping the aspect ratio. Its memory is NHWC (channels_last),
        which the fused model runs fastest on; values are independent of layout.
    """
    resized = resize(image_rgb, input_size)
    # HWC -> CHW as a view keeps NHWC memory: no copy besides the float conversion.
    return torch.from_numpy(resized).permute(2, 0, 1).unsqueeze(0).float().div_(255.0)


class Expert:
    """A helipad detector for one range: camera frame in, boxes in frame px out.

    Args:
        weights_path: a weights file (see module docstring); None uses ``model``,
            or a randomly initialised model of ``cfg`` (for benchmarks/tests).
        input_size: network input side, px, a multiple of 32; None takes it from
            the weights file. A value that differs from the file's raises ValueError
            (it usually means near and far files were swapped).
        conf_threshold: minimum confidence of a returned box, 0..1.
        nms_iou: IoU above which a lower-confidence overlapping box is dropped, 0..1.
        threads: torch intra-op threads to set (process-wide); None leaves them.
        model: a Detector to use instead of a file; it is copied, fused and put in eval.
        cfg: architecture for a random model; defaults to ``DetectorConfig()``.
        device: ``cpu``, or ``cuda`` (the network on the GPU; resize before and
            decoding and NMS after stay on the CPU, as on every backend).
            :func:`check_device` refuses a device this machine lacks.
        trace: False runs the network eagerly (same outputs): for a handful of
            frames, where tracing (seconds) costs more than it saves.
        window_input: the side, px, of a second network input for :meth:`detect`'s window of
            the frame (0: none; detector.backends.check_window_input).
    """

    backend = "torch"  # what runs the network (detector.backends has the others)
    precision = "f32"  # the network's arithmetic (detector.backends.PRECISIONS)

    def __init__(
        self,
        weights_path=None,
        *,
        input_size,
        conf_threshold: float = 0.5,  # the services' operating threshold (chosen on validation scenes)
        nms_iou: float = 0.5,
        threads: int | None = 1,
        model: Detector | None = None,
        cfg: DetectorConfig | None = None,
        device: str = "cpu",
        trace: bool = True,
        window_input: int = 0,
    ):
        self.meta: dict = {}
        self.device = check_device(device)
        if weights_path is not None:
            self.model, self.cfg, file_size, self.meta = load_weights(weights_path)
            if input_size is not None and int(input_size) != file_size:
                raise ValueError(f"{weights_path}: trained for input {file_size} px, but input_size={input_size}")
            input_size = file_size
            self.calibration = calibration_of(self.meta, str(weights_path))
        else:
            self.model, self.cfg = self._model_without_file(model, cfg)
            self.calibration = Calibration()  # identity: a model without a file has no fit
        if input_size is None or int(input_size) <= 0 or int(input_size) % 32:
            raise ValueError(f"input_size {input_size!r}: expected a positive multiple of 32 px")
        self.input_size = int(input_size)
        self.conf_threshold, self.nms_iou = float(conf_threshold), float(nms_iou)
        if threads is not None:
            torch.set_num_threads(int(threads))
        self.model.to(self.device)
        self.net = frozen(self.model, self.input_size, self.device) if trace else self.model.eval()
        self.window_input = check_window_input(window_input, self.input_size, "torch")
        self.window_net = None
        if self.window_input:
            self.window_net = frozen(self.model, self.window_input, self.device) if trace else self.net

    @staticmethod
    def _model_without_file(model, cfg):
        if model is not None:
            return fuse_for_inference(copy.deepcopy(model)), cfg or model.cfg
        cfg = cfg or DetectorConfig()
        log.warning("expert has no weights: using a randomly initialised model (%s)", cfg)
        return fuse_for_inference(build_model(cfg)), cfg

    def detect(self, image_rgb: np.ndarray, with_sigma: bool = False, window=None) -> np.ndarray:
        """Helipad boxes in one camera frame.

        Args:
            image_rgb: ``(H, W, 3)`` RGB uint8 frame (default 448x448).
            with_sigma: add a sixth column, the box centre's standard deviation from the
                DFL head's distributions, frame px (:func:`detector.inference.centre_sigma`).
            window: ``(x0, y0, w, h)`` frame px: only that part of the frame, read by the
                network at :attr:`window_input` (:func:`detector.inference.window_at`).
        Returns:
            float32 ``(N, 5)`` rows ``[u, v, w, h, conf]``: box centre (u, v) and
            size (w, h) in frame px, confidence 0..1, sorted by conf descending.
        """
        validate_frame(image_rgb)
        net, size = network_for(window, (self.net, self.input_size), (self.window_net, self.window_input))
        img = window_view(image_rgb, window)
        x = preprocess(img, size).to(self.device)
        with torch.inference_mode():
            outputs = [o.cpu() for o in net(x)] if self.device != "cpu" else net(x)
        boxes = postprocess(
            outputs, reg_max=self.cfg.reg_max, strides=self.model.strides,
            conf_threshold=self.conf_threshold, nms_iou=self.nms_iou, with_sigma=with_sigma,
        )[0]
        return shift_boxes(scale_boxes(boxes, size, img.shape[:2]), window)


def calibration_of(meta: dict, source: str) -> Calibration:
    """The confidence calibration in a weights file's meta (identity, logged, for an older file)."""
    try:
        return Calibration.from_meta(meta.get("calibration"), source)
    except ValueError as e:
        raise WeightsError(str(e)) from None


DEVICES = ("cpu", "cuda")


def check_device(device: str) -> str:
    """``device`` if this machine has it; ValueError in one line otherwise."""
    if device not in DEVICES:
        raise ValueError(f"device {device!r}: expected one of {DEVICES}")
    if device == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda': no CUDA device here (torch.cuda.is_available() is False; this torch "
                         f"{torch.__version__} build {'has' if torch.backends.cuda.is_built() else 'lacks'} CUDA); "
                         "use cpu")
    return device


def frozen(model: Detector, input_size: int, device: str = "cpu"):
    """``model`` traced at its input size and frozen (weights inlined as constants).

    Same kernels, so the outputs are bit-for-bit those of ``model`` (checked in
    tests/test_detector.py), with less Python per call: 11-16 % faster per frame
    here, one thread. Falls back to ``model`` itself if tracing fails.
    """
    x = torch.zeros(1, 3, input_size, input_size, device=device).contiguous(memory_format=torch.channels_last)
    try:
        with torch.inference_mode(False), torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the tracer's notes on the decode's shape arithmetic
            return torch.jit.freeze(torch.jit.trace(model.eval(), x, check_trace=False))  # bit-equality: tested
    except Exception as exc:  # noqa: BLE001 - eager is always correct, only slower
        log.warning("could not trace the detector (%s); running it eagerly", _one_line(exc))
        return model
