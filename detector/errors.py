"""The detector's file errors, importable without torch (the exported backends never load it)."""
from __future__ import annotations


class WeightsError(ValueError):
    """A weights file is missing, unreadable, of another format, or does not fit the architecture."""


class ExportedFileError(WeightsError):
    """An exported network file (weights/<far|near>.onnx) is missing, unreadable, or not made from the
    weights file beside it; the service then runs that weights file with torch instead (and says so)."""


def one_line(exc: BaseException, *, first_sentence: bool = False, limit: int = 200) -> str:
    """``Type: first line`` (or its first sentence) of an exception, at most ``limit`` characters:
    torch's and the runtimes' messages run to many lines of advice."""
    text = str(exc).strip().splitlines()
    first = (text[0].split(". ")[0] if first_sentence else text[0])[:limit] if text else ""
    return f"{type(exc).__name__}: {first}" if first else type(exc).__name__
