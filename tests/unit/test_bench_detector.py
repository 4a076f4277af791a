"""bench.detector's pure parts: the summary line, the choice of the best backend, the RSS reading, and
which backends it can time (the timing itself and its child processes run only from its command line)."""
from __future__ import annotations

import argparse
import re
from pathlib import Path

import pytest

from bench.detector import BF16, INT8, available, backend_list, best_backend, runtime_of, summary_line, vm_rss_mb

ROOT = Path(__file__).resolve().parents[2]
MS = {"torch": {"near": 60.0, "far": 150.0}, "onnxruntime": {"near": 40.0, "far": 120.0},
      INT8: {"near": 30.0, "far": 100.0}}


def test_the_summary_line_names_the_best_backend_and_torchs_times():
    line = summary_line(MS)
    assert line == "near_ms=40.0 far_ms=120.0 backend=onnxruntime torch_near_ms=60.0 torch_far_ms=150.0"
    assert re.fullmatch(r"near_ms=\S+ far_ms=\S+ backend=\S+ torch_near_ms=\S+ torch_far_ms=\S+", line)


def test_int8_is_never_the_best_its_boxes_are_not_torchs():
    assert best_backend(MS) == "onnxruntime"
    assert best_backend({"torch": MS["torch"], INT8: MS[INT8]}) == "torch"


def test_bf16_may_be_the_best_and_the_line_names_its_runtime():
    ms = {**MS, BF16: {"near": 32.0, "far": 90.0}, "openvino": {"near": 45.0, "far": 125.0}}
    assert best_backend(ms) == BF16  # within the test-set bound (tests/training/test_backend_parity.py)
    assert summary_line(ms) == "near_ms=32.0 far_ms=90.0 backend=openvino torch_near_ms=60.0 torch_far_ms=150.0"
    assert runtime_of(BF16) == ("openvino", "bf16") and runtime_of(INT8) == ("onnxruntime", "f32")
    assert runtime_of("openvino") == ("openvino", "f32")


def test_vm_rss_is_read_from_the_status_file(tmp_path):
    status = tmp_path / "status"
    status.write_text("Name:\tpython\nVmPeak:\t  900000 kB\nVmRSS:\t  153600 kB\n")
    assert vm_rss_mb(str(status)) == pytest.approx(150.0)
    status.write_text("Name:\tpython\n")
    with pytest.raises(RuntimeError, match="no VmRSS"):
        vm_rss_mb(str(status))


def test_backends_list_and_what_can_be_timed(tmp_path):
    assert backend_list("torch, onnxruntime") == ("torch", "onnxruntime")
    assert backend_list("torch,openvino,openvino-bf16") == ("torch", "openvino", BF16)
    for bad in ("tensorrt", ",", "torch,openvino-int8"):
        with pytest.raises(argparse.ArgumentTypeError, match="--backends"):
            backend_list(bad)
    assert available("torch", str(tmp_path)) is None
    assert "missing (python -m experiments.export)" in available("onnxruntime", str(tmp_path))
    assert "--int8" in available(INT8, str(tmp_path))
    assert "missing (python -m experiments.export)" in available(BF16, str(tmp_path))
    for backend in ("onnxruntime", "openvino", BF16):
        assert available(backend, str(ROOT / "weights")) is None  # the shipped exported files
