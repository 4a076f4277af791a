"""EXPERT_DEVICE=cpu|cuda (issue 14 §4): the option and its environment variable, a clear refusal where
there is no GPU, and, on a machine with one, the same boxes as on the CPU.

Exactly one of the last two tests runs on any machine: the GPU comparison
needs a CUDA device, the refusal needs its absence (this project's CI has
none; the device machines have one).
"""
from __future__ import annotations

import argparse
import logging

import numpy as np
import pytest
import torch

from detector.backends import load_expert
from detector.expert import Expert, check_device, save_weights
from detector.model import DetectorConfig, build_model

TINY = DetectorConfig(width_multiple=0.125, depth_multiple=0.33, box_channels=16, cls_channels=16)
HAS_CUDA = torch.cuda.is_available()


@pytest.fixture()
def tiny_weights(tmp_path):
    torch.manual_seed(0)
    path = tmp_path / "near.pt"
    save_weights(path, build_model(TINY), TINY, 128, {})
    return path


def test_the_service_takes_device_as_option_and_env(monkeypatch, capsys):
    from services.expert.node import parse_args

    assert parse_args("far", []).device == "cpu"
    assert parse_args("far", ["--device", "cuda"]).device == "cuda"
    monkeypatch.setenv("EXPERT_DEVICE", "cuda")
    assert parse_args("near", []).device == "cuda"
    monkeypatch.setenv("EXPERT_DEVICE", "tpu")
    with pytest.raises(SystemExit):
        parse_args("near", [])
    assert "EXPERT_DEVICE" in capsys.readouterr().err


def test_an_unknown_device_is_refused():
    with pytest.raises(ValueError, match="expected one of"):
        check_device("gpu0")


@pytest.mark.skipif(HAS_CUDA, reason="this machine has a CUDA device: the GPU comparison runs instead")
def test_cuda_without_a_gpu_is_refused_in_one_line_on_every_backend(tiny_weights, caplog):
    from services.expert.node import load_detector

    with pytest.raises(ValueError, match="no CUDA device here") as e:
        Expert(str(tiny_weights), input_size=None, device="cuda")
    assert "\n" not in str(e.value)
    with caplog.at_level(logging.WARNING), pytest.raises(ValueError, match="no CUDA device here"):
        load_expert(tiny_weights, "onnxruntime", device="cuda")  # no file beside it: refused, then torch refuses
    args = argparse.Namespace(weights=str(tiny_weights), backend="torch", conf=0.5, nms_iou=0.5, threads=1,
                              device="cuda", precision="f32", window_input=0)
    with pytest.raises(SystemExit, match=r"near_expert: --device \(env EXPERT_DEVICE\): device 'cuda'"):
        load_detector("near", args)


@pytest.mark.skipif(not HAS_CUDA, reason="no CUDA device on this machine; EXPERT_DEVICE=cuda is compared with the "
                                         "CPU on a GPU machine (issue 14 §4)")
def test_cuda_gives_the_cpus_boxes_within_a_thousandth_of_a_pixel(tiny_weights):
    img = np.random.default_rng(3).integers(0, 256, (448, 448, 3), dtype=np.uint8)
    cpu = Expert(str(tiny_weights), input_size=None, conf_threshold=0.0, device="cpu").detect(img, with_sigma=True)
    gpu = Expert(str(tiny_weights), input_size=None, conf_threshold=0.0, device="cuda").detect(img, with_sigma=True)
    assert gpu.shape == cpu.shape and len(cpu) > 0
    assert np.abs(gpu[:, :4] - cpu[:, :4]).max() <= 1e-3
