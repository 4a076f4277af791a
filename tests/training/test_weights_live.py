"""The shipped weights (weights/far.pt, weights/near.pt) on frames rendered live.

The frames come from scene seeds below TRIAL_SEEDS_END, the landing trials'
range, which no dataset split ever renders: the experts have never seen
these cities. The camera is level over the pad (straight above it or a few
metres off), in clear weather, at the heights each expert is made for: far
at 80 and 110 m above the pad, near at 10 and 25 m. The top-confidence box
must overlap the true pad box with IoU >= 0.7 in every one of these frames.

The files themselves: each loads with its expert's input size (far 832,
near 512), is under 10 MB, and a missing, corrupt or mismatched file is a
one-line WeightsError.
"""
from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from detector.expert import EXPERT_INPUT_SIZE, Expert, WeightsError, load_weights
from experiments.training.coco import iou
from experiments.training.live_iou import main as live_iou_main
from experiments.training.live_iou import top_box
from experiments.training.make_dataset import TRIAL_SEEDS_END
from world.camera import CameraModel, Renderer
from world.scene import make_scene

ROOT = Path(__file__).resolve().parents[2]
WEIGHTS = {"far": ROOT / "weights" / "far.pt", "near": ROOT / "weights" / "near.pt"}
MAX_FILE_BYTES = 10 * 1024 * 1024
MIN_IOU = 0.7
SEEDS = (3, 11, 42)  # trial-range cities, never rendered for training
HEIGHTS_M = {"far": (80.0, 110.0), "near": (10.0, 25.0)}  # camera height above the pad's roof
OFFSETS_M = ((0.0, 0.0), (3.0, -2.0))  # camera straight above the pad, and a few metres off
PAD_XY = (-80.0, 75.0)
CAM = CameraModel()

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def experts():
    return {name: Expert(str(path), input_size=None, threads=1) for name, path in WEIGHTS.items()}


@pytest.fixture(scope="module")
def renderers():
    out = {}
    for seed in SEEDS:
        assert seed < TRIAL_SEEDS_END
        out[seed] = Renderer(make_scene(seed, PAD_XY), CAM, noise_seed=seed)
    return out


@pytest.mark.parametrize("expert,height", [("far", 80.0), ("far", 110.0), ("near", 10.0), ("near", 25.0)])
def test_weights_find_the_pad_in_unseen_cities(expert, height, experts, renderers):
    assert height in HEIGHTS_M[expert]
    det = experts[expert]
    misses, results = [], []
    for seed in SEEDS:
        r = renderers[seed]
        pad = r.scene.pad
        for dx, dy in OFFSETS_M:
            best, truth = top_box(det, r, (pad.x + dx, pad.y + dy, pad.z + height, 0.0, 0.0, 0.0), CAM, seed)
            assert truth is not None
            where = f"seed {seed} ({pad.style}) {height:.0f} m off ({dx:+.0f}, {dy:+.0f}) m"
            if best is None:
                misses.append(f"{where}: no box (pad at {np.round(truth, 1)})")
                continue
            score = iou(best[:4], truth)
            results.append(f"{where}: IoU {score:.2f} conf {best[4]:.2f}")
            if score < MIN_IOU:
                misses.append(f"{where}: top box {np.round(best, 2)} vs pad {np.round(truth, 1)}, IoU {score:.2f}")
    print(f"\n{expert} ({WEIGHTS[expert].name}, meta {det.meta.get('epochs')} epochs):\n  " + "\n  ".join(results))
    assert not misses, f"{expert} expert misses the pad (IoU < {MIN_IOU}) in:\n  " + "\n  ".join(misses)


@pytest.mark.parametrize("expert", ["far", "near"])
def test_shipped_files_input_size_and_size(expert):
    path = WEIGHTS[expert]
    assert path.is_file(), f"{path} is missing"
    assert path.stat().st_size < MAX_FILE_BYTES, f"{path}: {path.stat().st_size} bytes, want < 10 MB"
    _, _, input_size, _ = load_weights(path)
    assert input_size == EXPERT_INPUT_SIZE[expert] == {"far": 832, "near": 512}[expert]
    assert Expert(str(path), input_size=None, threads=1).input_size == input_size


def _payload(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)


def _save(payload: dict, path: Path) -> Path:
    buf = io.BytesIO()
    torch.save(payload, buf)
    path.write_bytes(buf.getvalue())
    return path


def bad_files(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    """kind -> (file, a phrase its WeightsError must contain)."""
    rng = np.random.default_rng(0)
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(rng.integers(0, 256, 4096, dtype=np.uint8).tobytes())
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(WEIGHTS["near"].read_bytes()[:20000])
    reshaped = _payload(WEIGHTS["near"])
    name = next(k for k, v in reshaped["state_dict"].items() if v.ndim == 4)
    v = reshaped["state_dict"][name]
    reshaped["state_dict"][name] = torch.zeros((v.shape[0] + 3, *v.shape[1:]), dtype=v.dtype)
    swapped = _payload(WEIGHTS["far"])  # far's architecture, near's tensors: another model's file
    swapped["state_dict"] = _payload(WEIGHTS["near"])["state_dict"]
    return {
        "missing": (tmp_path / "nope.pt", "not found"),
        "corrupt": (corrupt, "not a readable torch weights file"),
        "truncated": (truncated, "not a readable torch weights file"),
        "wrong shape": (_save(reshaped, tmp_path / "reshaped.pt"), "does not match the architecture"),
        "other architecture": (_save(swapped, tmp_path / "swapped.pt"), "does not match the architecture"),
        "not a weights dict": (_save({"format": "yolo", "version": 1}, tmp_path / "other.pt"), "wrong format"),
    }


@pytest.mark.parametrize("kind", ["missing", "corrupt", "truncated", "wrong shape", "other architecture",
                                  "not a weights dict"])
def test_bad_weight_files_raise_one_line_weights_error(kind, tmp_path):
    path, phrase = bad_files(tmp_path)[kind]
    for load in (lambda: load_weights(path), lambda: Expert(str(path), input_size=None, threads=1)):
        with pytest.raises(WeightsError) as err:
            load()
        text = str(err.value)
        assert "\n" not in text.strip(), f"{kind}: message spans lines: {text!r}"
        assert phrase in text and str(path) in text, f"{kind}: {text!r}"
        assert len(text) < 400, f"{kind}: message too long ({len(text)} chars): {text!r}"


def test_live_iou_measures_the_protocol_over_validation_cities(tmp_path):
    """experiments.training.live_iou, which chose the far file on validation cities: the same
    protocol, its numbers written out; the far expert boxes the pad at 80 m there too."""
    out = tmp_path / "live.json"
    res = live_iou_main(["--expert", "far", "--weights", str(WEIGHTS["far"]), "--cities", "2", "--heights", "80",
                "--out", str(out)])
    assert json.loads(out.read_text())["heights"] == res
    r = res["80"]
    assert r["frames"] == 4 and r["no_box"] == 0 and r["share_iou_0.7"] == 1.0
    assert 0.7 <= r["mean_iou"] <= 1.0 and 0.8 < r["size_ratio"] < 1.25
