"""The detector's file errors, importable without torch (the exported backends never load it)."""
from __future__ import annotations


class WeightsError(ValueError):
    """A weights file is missing, unreadable, of another format, or does not fit the architecture."""


class ExportedFileError(WeightsError):
    """An exported network file (weights/<far|near>.onnx) is missing, unreadable, or not made from the
    weights file beside it; the service then runs that weights file with torch instead (and says so)."""
