"""Confidence calibration: the fit, the ECE it lowers, its storage in weights and exported files."""
from __future__ import annotations

import logging

import numpy as np
import pytest
import torch

from detector.calibration import Calibration, fit, fit_platt, reliability
from detector.exported import check_metadata, metadata
from detector.expert import Expert, default_config, save_weights
from detector.model import build_model


def draws(rng, n):
    """Boxes whose raw score says 0.9 where the truth is 0.6 for small ones, 0.97 for big ones."""
    side = rng.choice([16.0, 120.0], n)
    conf = rng.uniform(0.5, 1.0, n)
    truth = np.where(side < 24, 0.6 * conf, np.minimum(conf + 0.1, 0.99))
    return conf, side, rng.random(n) < truth


def test_the_fit_lowers_the_ece_on_held_out_boxes_bin_by_bin():
    rng = np.random.default_rng(0)
    conf, side, ok = draws(rng, 4000)
    cal = fit(conf, side, side, ok)
    conf2, side2, ok2 = draws(rng, 4000)
    before, after = reliability(conf2, ok2)["ece"], reliability(cal.apply(conf2, side2, side2), ok2)["ece"]
    assert after < before / 3, (before, after)
    small, big = side2 < 24, side2 >= 24
    assert cal.apply(conf2, side2, side2)[small].mean() < conf2[small].mean() - 0.15  # small boxes trusted less
    assert cal.apply(conf2, side2, side2)[big].mean() > conf2[big].mean()


def test_a_calibrated_score_stays_calibrated_and_a_few_boxes_stay_near_the_identity():
    rng = np.random.default_rng(1)
    conf = rng.uniform(0.5, 1.0, 20000)
    a, b = fit_platt(conf, rng.random(20000) < conf)
    assert a == pytest.approx(1.0, abs=0.08) and b == pytest.approx(0.0, abs=0.08)
    a, b = fit_platt(np.array([0.9, 0.8]), np.array([True, True]))
    assert 0.9 < a < 1.6 and 0 <= b < 0.6  # the prior keeps two boxes from claiming certainty


def test_the_ece_is_the_count_weighted_gap():
    rel = reliability(np.array([0.95, 0.95, 0.55, 0.55]), np.array([1, 0, 1, 1]))
    assert rel["ece"] == pytest.approx((2 * 0.45 + 2 * 0.45) / 4)
    assert rel["bins"][9]["n"] == 2 and rel["bins"][9]["acc"] == 0.5


def test_the_identity_returns_the_raw_score_and_a_malformed_entry_is_named():
    assert Calibration().apply([0.7], [10.0], [10.0]).tolist() == [0.7]
    with pytest.raises(ValueError, match="w.pt: malformed confidence calibration"):
        Calibration.from_meta({"method": "platt-by-size", "edges_px": [1.0], "a": [1.0]}, "w.pt")
    with pytest.raises(ValueError, match="slope"):
        Calibration((10.0,), (1.0, -1.0), (0.0, 0.0), identity=False)


def _weights(tmp_path, meta):
    cfg = default_config("near")
    torch.manual_seed(0)
    path = tmp_path / "near.pt"
    save_weights(path, build_model(cfg), cfg, 512, meta)
    return path


def test_the_calibration_round_trips_through_a_weights_file_and_its_export_metadata(tmp_path):
    cal = Calibration((24.0, 96.0), (1.2, 1.1, 0.8), (0.3, 0.0, -0.5), identity=False)
    path = _weights(tmp_path, {"calibration": cal.to_meta(ece_before=0.1)})
    assert Expert(str(path), input_size=None).calibration == cal
    props = metadata("near", path, 512, 16, 1, (8, 16, 32), calibration=cal.to_meta(ece_before=0.1))
    assert check_metadata("near.onnx", props, path).calibration == cal


def test_an_uncalibrated_weights_file_loads_with_the_identity_said_in_the_log(tmp_path, caplog):
    path = _weights(tmp_path, {})
    with caplog.at_level(logging.INFO, logger="detector.calibration"):
        ex = Expert(str(path), input_size=None)
    assert ex.calibration.identity and "no confidence calibration" in caplog.text
    props = metadata("near", path, 512, 16, 1, (8, 16, 32))
    assert "calibration" not in props and check_metadata("near.onnx", props, path).calibration.identity
