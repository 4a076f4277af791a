"""The exported backends (detector.backends, detector.exported, detector.inference), without rendering.

The numpy decoding equals the torch postprocess on the same raw outputs; the
numpy input equals torch's bit for bit. An exported file that is missing,
corrupt, truncated, of another format, or made from another weights file is
refused in one line naming it and why, and the expert then runs the weights
file with torch, said in the log (never silently). The shipped exported files
were made from the shipped weights. The torch-free modules, and the expert
service up to its backend choice, import no torch. (Parity on rendered
validation frames: tests/training/test_backend_parity.py.)
"""
from __future__ import annotations

import ast
import importlib.util
import logging
from pathlib import Path

import numpy as np
import pytest
import torch

from detector.backends import BACKENDS, EXPORTED_BACKENDS, ExportedExpert, NoDeviceError, check_precision, load_expert
from detector.errors import ExportedFileError, WeightsError
from detector.exported import check_metadata, exported_path, file_sha256, metadata
from detector.expert import EXPERT_INPUT_SIZE, Expert, preprocess, save_weights
from detector.inference import decode, preprocess_nchw
from detector.model import STRIDES, DetectorConfig, build_model
from detector.postprocess import postprocess

ROOT = Path(__file__).resolve().parents[2]
TINY = DetectorConfig(width_multiple=0.125, depth_multiple=0.33, box_channels=16, cls_channels=16)


def raw_levels(size: int, seed: int, nc: int = 1) -> list[torch.Tensor]:
    """Random raw head outputs of a ``size`` px input: logits spread enough that many anchors pass 0.3."""
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(1, 64 + nc, size // s, size // s, generator=g) * 3 for s in STRIDES]


@pytest.mark.parametrize("conf,max_candidates", [(0.3, 1000), (0.05, 40), (0.9, 1000)])
def test_numpy_decode_equals_the_torch_postprocess(conf, max_candidates):
    for seed in range(3):
        outs = raw_levels(128, seed)
        want = postprocess(outs, conf_threshold=conf, nms_iou=0.5, max_candidates=max_candidates)[0]
        got = decode([o.numpy() for o in outs], reg_max=16, conf_threshold=conf, nms_iou=0.5,
                     max_candidates=max_candidates)
        assert got.dtype == np.float32 and got.shape == want.shape and len(want) > 0
        # same boxes, same order: float rounding only (boxes of up to ~500 px whose float32 ulp is 3e-5 px; the
        # CPU's kernels sum the DFL bins in an order of their own, which differs between CPUs)
        assert np.abs(got - want).max() <= 5e-4


def test_numpy_input_is_torchs_bit_for_bit():
    img = np.random.default_rng(0).integers(0, 256, (448, 448, 3), dtype=np.uint8)
    for size in EXPERT_INPUT_SIZE.values():
        x = preprocess_nchw(img, size)
        assert x.flags["C_CONTIGUOUS"] and x.shape == (1, 3, size, size) and x.dtype == np.float32
        assert np.array_equal(x, preprocess(img, size).numpy())


# --------------------------------------------------------------------------- metadata


@pytest.fixture()
def tiny_weights(tmp_path) -> Path:
    """A valid weights file (a tiny random model, 128 px) that no shipped exported file was made from."""
    torch.manual_seed(0)
    path = tmp_path / "near.pt"
    save_weights(path, build_model(TINY), TINY, 128, {})
    return path


def test_metadata_round_trip_and_each_refusal(tiny_weights):
    good = metadata("near", tiny_weights, 128, 16, 1, STRIDES)
    info = check_metadata("x.onnx", good, tiny_weights)
    assert (info.input_size, info.reg_max, info.strides, info.output_names) == (128, 16, STRIDES, ["p8", "p16", "p32"])
    bad = {"format": ({**good, "format": "other"}, "not an exported detector"),
           "version": ({**good, "version": "9"}, "unsupported version"),
           "missing key": ({k: v for k, v in good.items() if k != "reg_max"}, "metadata incomplete"),
           "not a number": ({**good, "input_size": "big"}, "malformed"),
           "impossible": ({**good, "input_size": "100"}, "impossible metadata"),
           "quantization": ({**good, "quantization": "int4"}, "unknown quantization"),
           "other weights": ({**good, "source_sha256": "0" * 64}, "exported from another weights file")}
    for kind, (props, phrase) in bad.items():
        with pytest.raises(ExportedFileError, match=phrase) as e:
            check_metadata("x.onnx", props, tiny_weights)
        assert "\n" not in str(e.value) and str(e.value).startswith("x.onnx: "), kind
    with pytest.raises(WeightsError, match="not found") as e:
        check_metadata("x.onnx", good, tiny_weights.with_name("gone.pt"))
    assert not isinstance(e.value, ExportedFileError)  # no weights: nothing to fall back to either


def test_exported_path_sits_beside_the_weights():
    assert exported_path("weights/far.pt") == "weights/far.onnx"
    assert exported_path("weights/far.pt", "int8-static") == "weights/far.int8.onnx"


# --------------------------------------------------------------------------- refusal and fallback


SHIPPED_NEAR = ROOT / "weights" / "near.onnx"


def _stripped() -> bytes:
    import onnx

    proto = onnx.load(str(SHIPPED_NEAR))
    del proto.metadata_props[:]
    return proto.SerializeToString()


# kind -> (the bytes to put at near.onnx beside the tiny weights (None: no file), a phrase of the refusal)
REFUSED = {
    "missing": (lambda: None, "not found"),
    "corrupt": (lambda: np.random.default_rng(0).bytes(4096), "not a readable ONNX file"),
    "truncated": (lambda: SHIPPED_NEAR.read_bytes()[:50_000], "not a readable ONNX file"),
    "no metadata": (_stripped, "not an exported detector"),
    "other weights": (SHIPPED_NEAR.read_bytes, "exported from another weights file"),
}


def _place(tiny_weights: Path, kind: str) -> tuple[Path, str]:
    """Put the ``kind`` of refused file at near.onnx beside the tiny weights; returns it and its refusal's phrase."""
    make, phrase = REFUSED[kind]
    onnx_path, data = tiny_weights.with_suffix(".onnx"), make()
    if data is not None:
        onnx_path.write_bytes(data)
    return onnx_path, phrase


@pytest.mark.parametrize("backend", EXPORTED_BACKENDS)
@pytest.mark.parametrize("kind", list(REFUSED))
def test_a_bad_exported_file_is_refused_in_one_line_naming_it(tiny_weights, kind, backend):
    onnx_path, phrase = _place(tiny_weights, kind)
    with pytest.raises(ExportedFileError, match=phrase) as e:
        ExportedExpert(onnx_path, tiny_weights, backend=backend)
    assert "\n" not in str(e.value) and str(e.value).startswith(f"{onnx_path}: ")


# Three cases only: each fallback builds a torch expert (3-4 s of tracing in the unit lane).
@pytest.mark.parametrize("kind,backend", [("corrupt", "onnxruntime"), ("other weights", "onnxruntime"),
                                          ("other weights", "openvino")])
def test_a_refused_exported_file_falls_back_to_torch_and_says_so(tiny_weights, caplog, kind, backend):
    onnx_path, phrase = _place(tiny_weights, kind)
    with caplog.at_level(logging.WARNING, logger="detector.backends"):
        det = load_expert(tiny_weights, backend, precision="bf16" if backend == "openvino" else "f32")
    assert isinstance(det, Expert) and det.backend == "torch" and det.input_size == 128
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert all("\n" not in w for w in warnings), warnings
    # on a CPU without bf16 OpenVINO also says it runs f32 (its own line, before the file is checked)
    lines = [w for w in warnings if "no bf16 instructions" not in w]
    assert len(lines) == 1, warnings
    assert str(onnx_path) in lines[0] and f"falling back to {tiny_weights} with torch" in lines[0]
    assert phrase in lines[0]  # why, in the same line


def test_missing_weights_are_an_error_on_every_backend(tmp_path):
    for backend in BACKENDS:
        with pytest.raises(WeightsError, match="not found"):
            load_expert(tmp_path / "none.pt", backend)
    with pytest.raises(ValueError, match="backend 'tensorrt'"):
        load_expert(ROOT / "weights" / "near.pt", "tensorrt")


@pytest.mark.parametrize("backend,precision", [("onnxruntime", "f32"), ("openvino", "f32"), ("openvino", "bf16")])
@pytest.mark.parametrize("expert", ["far", "near"])
def test_the_shipped_exported_files_come_from_the_shipped_weights(expert, backend, precision):
    pt = ROOT / "weights" / f"{expert}.pt"
    det = load_expert(pt, backend, precision=precision)
    assert isinstance(det, ExportedExpert) and det.backend == backend
    assert det.precision in (precision, "f32")  # bf16 runs f32 on a CPU without it (said at WARNING)
    assert det.meta["backend"] == backend and det.meta["precision"] == det.precision
    assert det.input_size == EXPERT_INPUT_SIZE[expert] and det.info.expert == expert
    assert det.info.quantization == "none" and det.net.metadata["source_sha256"] == file_sha256(pt)
    boxes = det.detect(np.zeros((448, 448, 3), np.uint8))
    assert boxes.shape[1:] == (5,) and boxes.dtype == np.float32


def test_a_precision_the_backend_lacks_is_refused():
    check_precision("openvino", "bf16")
    for backend, precision, phrase in [("onnxruntime", "bf16", "only the openvino backend runs bf16"),
                                       ("torch", "bf16", "only the openvino backend"),
                                       ("openvino", "fp8", "precision 'fp8'"), ("tensorrt", "f32", "backend")]:
        with pytest.raises(ValueError, match=phrase):
            check_precision(backend, precision)
    with pytest.raises(ValueError, match="only the openvino backend runs bf16"):
        load_expert(ROOT / "weights" / "near.pt", "onnxruntime", precision="bf16")


def test_openvino_cannot_run_on_cuda_here():
    with pytest.raises(NoDeviceError, match="openvino"):
        ExportedExpert(SHIPPED_NEAR, ROOT / "weights" / "near.pt", backend="openvino", device="cuda")


def test_the_expert_service_takes_the_backend_option_and_env(monkeypatch, capsys):
    from services.expert.node import parse_args

    assert parse_args("far", []).backend == "torch"
    assert parse_args("far", ["--backend", "onnxruntime"]).backend == "onnxruntime"
    assert parse_args("far", ["--backend", "openvino", "--precision", "bf16"]).precision == "bf16"
    monkeypatch.setenv("EXPERT_BACKEND", "onnxruntime")
    assert parse_args("near", []).backend == "onnxruntime"
    monkeypatch.setenv("EXPERT_PRECISION", "bf16")
    with pytest.raises(SystemExit):
        parse_args("near", [])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "EXPERT_PRECISION" in err and "only --backend openvino runs bf16, not onnxruntime" in err


# --------------------------------------------------------------------------- no torch


def module_imports(name: str) -> set[str]:
    """Modules imported when ``name`` is imported: module-level statements only (not function bodies)."""
    tree = ast.parse(Path(importlib.util.find_spec(name).origin).read_text())
    found: set[str] = set()

    def visit(node):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            return  # runs when called, not on import
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            found.add(node.module)
            found.update(f"{node.module}.{a.name}" for a in node.names
                         if importlib.util.find_spec(node.module).submodule_search_locations is not None
                         and importlib.util.find_spec(f"{node.module}.{a.name}") is not None)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    return found


def import_closure(start: str) -> set[str]:
    """Every module that importing ``start`` imports, following the project's own modules (and their packages)."""
    project = ("common", "detector", "world", "recording", "services", "experiments", "bench")
    seen, todo, outside = set(), [start], set()
    while todo:
        name = todo.pop()
        parts = name.split(".")
        for i in range(1, len(parts) + 1):  # a module's packages run their __init__ first
            mod = ".".join(parts[:i])
            if mod in seen:
                continue
            if parts[0] not in project:
                outside.add(parts[0])
                break
            seen.add(mod)
            todo.extend(module_imports(mod))
    return outside


@pytest.mark.parametrize("module", ["detector.backends", "services.expert.node", "bench.detector"])
def test_the_exported_path_imports_no_torch(module):
    outside = import_closure(module)
    assert "numpy" in outside and "cv2" in outside  # the walk reaches the helpers
    assert not {"torch", "onnxruntime", "openvino"} & outside  # each runtime loads when an expert of it is built


def test_the_model_card_says_whether_each_exported_file_is_current(tiny_weights):
    from experiments.training.model_card import exported_lines

    (line,) = exported_lines(ROOT / "weights" / "near.pt")
    assert "`near.onnx`" in line and "exported from this file" in line
    tiny_weights.with_suffix(".onnx").write_bytes(SHIPPED_NEAR.read_bytes())
    (line,) = exported_lines(tiny_weights)
    assert "STALE" in line and "exported from another weights file" in line
    assert exported_lines(tiny_weights.with_name("none.pt")) == []


@pytest.mark.parametrize("backend", EXPORTED_BACKENDS)
def test_a_file_of_the_right_weights_but_another_input_shape_is_refused(tmp_path, backend):
    """The shipped near.onnx with a free batch dimension (its metadata still that of near.pt): the graph is
    not what the metadata says, refused in one line before any frame runs."""
    import onnx

    proto = onnx.load(str(SHIPPED_NEAR))
    proto.graph.input[0].type.tensor_type.shape.dim[0].dim_param = "batch"
    path = tmp_path / "near.onnx"
    onnx.save(proto, str(path))
    with pytest.raises(ExportedFileError, match="input shape") as e:
        ExportedExpert(path, ROOT / "weights" / "near.pt", backend=backend)
    assert "\n" not in str(e.value) and str(e.value).startswith(f"{path}: ")
