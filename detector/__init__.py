"""Pure-PyTorch YOLOv8-style helipad detectors (near: 512 px input, far: 832 px).

Modules: ``model`` (architecture, BN fusion, decoding), ``loss`` (YOLOv8
training loss and task-aligned assigner), ``postprocess`` (threshold + NMS),
``expert`` (weights files, preprocessing, ``Expert.detect``).
"""
from detector.expert import Expert, WeightsError, default_config, load_weights, preprocess, save_weights
from detector.model import DetectorConfig, build_model, decode_outputs, fuse_for_inference

__all__ = [
    "DetectorConfig", "Expert", "WeightsError", "build_model", "decode_outputs", "default_config",
    "fuse_for_inference", "load_weights", "preprocess", "save_weights",
]
