"""The exported network file (``weights/<far|near>.onnx``): what its metadata says, and its checks.

``python -m experiments.export`` writes the fused inference network of a
weights file as ONNX, input ``images`` ``(1, 3, S, S)`` float32 RGB 0..1
(NCHW), outputs the raw head levels ``p8, p16, p32`` (detector.model's
layout). Its ONNX metadata (``metadata_props``, all strings):

| key           | meaning                                                             |
|---------------|---------------------------------------------------------------------|
| format        | always ``"dual-expert-landing/detector-onnx"``                      |
| version       | ``"1"``                                                             |
| expert        | ``"far"`` or ``"near"``                                             |
| source_file   | the weights file's name, e.g. ``far.pt``                            |
| source_sha256 | sha256 of that weights file: a file exported from other weights is refused |
| input_size    | side of the square input, px                                        |
| reg_max       | DFL bins per box side                                               |
| num_classes   | class logits per anchor                                             |
| strides       | px per head cell of each output, comma-separated (``8,16,32``)      |
| quantization  | ``none``, or ``int8-static`` (calibrated on validation frames)      |
| calibration   | optional: JSON of the weights file's ``meta["calibration"]`` (the   |
|               | confidence calibration, :mod:`detector.calibration`); absent = none |

No torch here: the exported backends must not load it.
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field

from detector.calibration import Calibration
from detector.errors import ExportedFileError, WeightsError

EXPORT_FORMAT = "dual-expert-landing/detector-onnx"
EXPORT_VERSION = 1
INPUT_NAME = "images"
QUANTIZATIONS = ("none", "int8-static")


@dataclass(frozen=True)
class ExportInfo:
    """What an exported file's metadata promises, parsed."""

    expert: str
    input_size: int
    reg_max: int
    num_classes: int
    strides: tuple[int, ...]
    quantization: str
    calibration: Calibration = field(default_factory=Calibration)  # identity when the file carries none

    @property
    def output_names(self) -> list[str]:
        return [f"p{s}" for s in self.strides]


def exported_path(weights, quantization: str = "none") -> str:
    """The exported file beside a weights file: ``weights/far.pt`` -> ``weights/far.onnx`` (int8: ``far.int8.onnx``)."""
    stem = os.path.splitext(str(weights))[0]
    return f"{stem}.int8.onnx" if quantization == "int8-static" else f"{stem}.onnx"


def file_sha256(path) -> str:
    """Hex sha256 of a file's bytes (WeightsError if it is missing)."""
    if not os.path.isfile(path):
        raise WeightsError(f"weights file not found: {path}")
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def metadata(expert: str, weights, input_size: int, reg_max: int, num_classes: int, strides: tuple[int, ...],
             quantization: str = "none", calibration: dict | None = None) -> dict[str, str]:
    """The metadata an exported file carries (see the module docstring)."""
    extra = {"calibration": json.dumps(calibration, sort_keys=True)} if calibration else {}
    return {**extra, "format": EXPORT_FORMAT, "version": str(EXPORT_VERSION), "expert": expert,
            "source_file": os.path.basename(str(weights)), "source_sha256": file_sha256(weights),
            "input_size": str(int(input_size)), "reg_max": str(int(reg_max)), "num_classes": str(int(num_classes)),
            "strides": ",".join(str(int(s)) for s in strides), "quantization": quantization}


def check_metadata(path, props: dict[str, str], weights) -> ExportInfo:
    """Parse ``props`` (the metadata of exported file ``path``) and check it was made from ``weights``.

    Raises:
        ExportedFileError: one line naming ``path`` and the reason (another format, bad values,
            or made from another weights file than ``weights``).
        WeightsError: ``weights`` itself is missing (nothing to check against, nothing to fall back to).
    """
    if props.get("format") != EXPORT_FORMAT:
        raise ExportedFileError(f"{path}: not an exported detector (format {props.get('format')!r}, "
                                f"expected {EXPORT_FORMAT!r})")
    if props.get("version") != str(EXPORT_VERSION):
        raise ExportedFileError(f"{path}: unsupported version {props.get('version')!r}, expected {EXPORT_VERSION}")
    info = _parse(path, props)
    want, have = props.get("source_sha256", ""), file_sha256(weights)
    if want != have:
        raise ExportedFileError(
            f"{path}: exported from another weights file (source sha256 {want[:12] or 'none'}..., {weights} is "
            f"{have[:12]}...): re-export it with python -m experiments.export --expert {info.expert}")
    return info


def _parse(path, props: dict[str, str]) -> ExportInfo:
    try:
        info = ExportInfo(expert=props["expert"], input_size=int(props["input_size"]), reg_max=int(props["reg_max"]),
                          num_classes=int(props["num_classes"]),
                          strides=tuple(int(s) for s in props["strides"].split(",")),
                          quantization=props.get("quantization", "none"),
                          calibration=Calibration.from_meta(json.loads(props["calibration"]) if "calibration" in
                                                            props else None, str(path)))
    except (KeyError, ValueError) as exc:
        raise ExportedFileError(f"{path}: metadata incomplete or malformed ({type(exc).__name__}: {exc})") from None
    if info.input_size <= 0 or info.input_size % 32 or info.reg_max < 1 or info.num_classes < 1 or not info.strides:
        raise ExportedFileError(f"{path}: impossible metadata {info}")
    if info.quantization not in QUANTIZATIONS:
        raise ExportedFileError(f"{path}: unknown quantization {info.quantization!r}, expected one of {QUANTIZATIONS}")
    return info
