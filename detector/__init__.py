"""YOLOv8-style helipad detectors (near: 512 px input, far: 832 px), trained and run in PyTorch,
also run from their exported ONNX files by ONNX Runtime without torch.

Modules: ``model`` (architecture, BN fusion, decoding), ``loss`` (YOLOv8
training loss and task-aligned assigner), ``postprocess`` (threshold + NMS),
``expert`` (weights files, preprocessing, ``Expert.detect``); torch-free:
``inference`` (frame checks, resize, numpy decoding, NMS), ``exported`` (the
exported file's metadata and checks), ``backends`` (the exported experts and
:func:`~detector.backends.load_expert`), ``errors``.

The names below are imported on first use (PEP 562), so that importing a
torch-free module of this package does not load torch through this file.
"""
from __future__ import annotations

import importlib

_LAZY = {
    "Expert": "detector.expert", "WeightsError": "detector.errors", "default_config": "detector.expert",
    "load_weights": "detector.expert", "preprocess": "detector.expert", "save_weights": "detector.expert",
    "DetectorConfig": "detector.model", "build_model": "detector.model", "decode_outputs": "detector.model",
    "fuse_for_inference": "detector.model",
}
__all__ = sorted(_LAZY)


def __getattr__(name: str):
    if name not in _LAZY:
        raise AttributeError(f"module 'detector' has no attribute {name!r}")
    return getattr(importlib.import_module(_LAZY[name]), name)
