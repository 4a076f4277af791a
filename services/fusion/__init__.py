"""Fusion service: pair the experts' detections per frame, gate (paper: argmin L1 distance to the image centre), smooth -> Target."""
from services.fusion.core import MODES, SMOOTHINGS, Fusion, FusionConfig
from services.fusion.gates import GATES, TrackParams

__all__ = ["GATES", "MODES", "SMOOTHINGS", "Fusion", "FusionConfig", "TrackParams"]
