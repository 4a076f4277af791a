"""The model card generator: every expert's section, its fine-tuning lineage, the metrics table."""
from __future__ import annotations

import json

from detector.expert import default_config, save_weights
from detector.model import build_model
from experiments.training.model_card import main, parse_args


def test_card_lists_each_file_its_parents_and_the_metrics(tmp_path):
    cfg = default_config("near")
    base = {"epochs": 20, "crop": 352, "lr": 0.01, "train_images": 3000, "data": "data/near_train",
            "train_time_s": 4200.0, "command": "python -m experiments.train_expert --epochs 20"}
    meta = {"epochs": 2, "batch": 16, "crop": 512, "lr": 0.002, "train_images": 6088, "data": "d1 d2",
            "train_time_s": 600.0, "command": "python -m experiments.train_expert --init a.pt",
            "init": {"weights": "ckpt/mid.pt", "epochs": 3, "crop": 512, "lr": 0.002, "train_images": 4500,
                     "data": "d1", "train_time_s": 1320.0, "init": {"weights": "ckpt/base.pt", **base}},
            "history": [{"epoch": 2, "val": {"map50": 0.987, "map50_95": 0.853}}]}
    save_weights(tmp_path / "near.pt", build_model(cfg), cfg, 512, meta)
    (tmp_path / "m" / "near").mkdir(parents=True)
    bands = {b: {"map50": 0.5, "map50_95": 0.25, "n": 60} for b in ("0-10", "10-30", "30-60", "60-90", "90-130")}
    (tmp_path / "m" / "near" / "metrics.json").write_text(json.dumps(
        {"overall": {"map50": 0.68, "map50_95": 0.57}, "bands": bands, "bands_with_negatives": bands,
         "precision": 0.97, "recall": 0.56, "decoy_fp_per_100": 4.0}))
    card = main(parse_args(["--weights-dir", str(tmp_path), "--metrics-dir", str(tmp_path / "m"),
                            "--preamble", str(tmp_path / "none.md")])).read_text()
    assert "## near expert" in card and "## far expert" not in card  # only the files that exist
    lines = card.splitlines()
    mid = next(i for i, ln in enumerate(lines) if "fine-tuned from `ckpt/mid.pt`" in ln)
    assert "3 epochs" in lines[mid] and "4500 frames" in lines[mid] and "22 min" in lines[mid]
    assert "fine-tuned from `ckpt/base.pt`: 20 epochs" in lines[mid + 1] and "70 min" in lines[mid + 1]
    assert "mAP50 0.987" in card
    row = next(ln for ln in lines if ln.startswith("| near |"))
    assert "0.680" in row and "| 4.0 |" in row
