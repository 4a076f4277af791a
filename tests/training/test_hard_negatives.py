"""Hard negatives: pad-free frames aimed at decoy roofs, and training crops aimed at the decoys.

``make_dataset --negative-fraction 1 --decoy-share 1`` writes frames with no
helipad label, most looking at a decoy; the manifest records the decoy boxes
in view (not labels), and ``train_expert``'s augmentation centres crops of
pad-free frames on them as it centres crops of pad frames on the pad.
"""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import yaml

from experiments.training.make_dataset import SPLIT_SEEDS, SampleSource, decoy_boxes, parse_args, write_dataset
from experiments.training.train_expert import Augment, load_splits
from world.camera import CameraModel
from world.scene import make_scene
from tests.conftest import ROOT

CAM = CameraModel()
N = 24  # frames of the hard-negative set (two scenes)
FIRST = SPLIT_SEEDS["train"] + 70_000  # inside the train split, away from the shipped sets' scenes


@pytest.fixture(scope="module")
def hard(tmp_path_factory):
    out = tmp_path_factory.mktemp("hard")
    write_dataset("near", N, out, "train", first_scene_seed=FIRST, altitude_m=(15.0, 40.0),
                  negative_fraction=1.0, decoy_share=1.0)
    rows = [json.loads(line) for line in (out / "manifest.jsonl").read_text().splitlines()]
    return out, rows


def test_hard_negative_set_is_pad_free_looks_at_decoys_and_records_its_options(hard):
    out, rows = hard
    assert len(rows) == N
    assert all((out / "labels" / (r["image"][7:-4] + ".txt")).read_text() == "" for r in rows)
    assert all(r["box_px"] is None and 15.0 - 1e-3 <= r["altitude_m"] <= 40.0 + 1e-3 for r in rows)
    with_decoy = sum(bool(r["decoy_boxes_px"]) for r in rows)
    assert with_decoy >= 0.75 * N, f"only {with_decoy} of {N} frames show a decoy"
    data = yaml.safe_load((out / "data.yaml").read_text())
    assert data["altitude_m"] == [15.0, 40.0] and data["negative_fraction"] == 1.0 and data["decoy_share"] == 1.0


def test_manifest_decoy_boxes_are_the_decoys_projected_at_the_frame_pose(hard):
    _, rows = hard
    for r in rows[:6]:
        scene = make_scene(r["scene_seed"], _pad_xy(r))
        want = [list(np.round(b, 2)) for b in decoy_boxes(scene, r["pose"], CAM)]
        assert np.allclose(r["decoy_boxes_px"], want, atol=0.02) if want else r["decoy_boxes_px"] == []


def _pad_xy(row):
    # The pad position is drawn per scene by SampleSource; replay its stream to get it back.
    src = SampleSource("near", FIRST, np.random.default_rng([0, FIRST]), CAM, (15.0, 40.0), 1.0, 1.0)
    while True:
        src.draw()
        if src.seed == row["scene_seed"]:
            return src.renderer.scene.pad.x, src.renderer.scene.pad.y


def test_loaded_decoys_steer_crops_onto_the_decoy(hard):
    out, _ = hard
    images, boxes, decoys = load_splits([out, out])
    assert len(images) == len(decoys) == 2 * N and not any(boxes)
    i = next(k for k, d in enumerate(decoys) if len(d) == 1 and d[0][2] < 120)  # one decoy: no pick drawn
    u, v, w, h = np.array(decoys[i][0]) * 512 / CAM.width
    aug, plain = Augment(512, 160, np.random.default_rng(0)), Augment(512, 160, np.random.default_rng(0))
    aimed = _covered(aug, images[i], decoys[i], (u, v, w, h))
    blind = _covered(plain, images[i], [], (u, v, w, h))
    assert aimed >= 0.7, f"crops aimed at the decoy covered it {aimed:.0%} of the time"
    assert aimed > blind + 0.2, (aimed, blind)


def _covered(aug, img, decoys, box, n=60):
    """Share of ``n`` augmented crops that contain the whole decoy box (crop origin replayed)."""
    hits = 0
    for _ in range(n):
        state = aug.rng.bit_generator.state
        scale = aug.s / img.shape[1]
        aim = np.array(decoys, np.float32).reshape(-1, 4) * scale
        x0, y0 = aug._crop_origin(aim[:1])
        aug.rng.bit_generator.state = state
        out, b = aug(img, [], decoys)
        assert out.shape == (aug.c, aug.c, 3) and len(b) == 0  # decoys never become labels
        u, v, w, h = box
        hits += x0 <= u - w / 2 and u + w / 2 <= x0 + aug.c and y0 <= v - h / 2 and v + h / 2 <= y0 + aug.c
    return hits / n


@pytest.mark.parametrize("argv,option", [
    (["--negative-fraction", "1.5"], "--negative-fraction"), (["--decoy-share", "-0.1"], "--decoy-share"),
    (["--altitude-m", "0,10"], "--altitude-m"), (["--altitude-m", "20,10"], "--altitude-m"),
    (["--first-scene-seed", "300000"], "--first-scene-seed"),
])
def test_cli_rejects_bad_hard_negative_options(argv, option, capsys):
    with pytest.raises(SystemExit) as e:
        parse_args(["--regime", "near", "--n", "5", "--out", "x", *argv])
    assert e.value.code == 2 and option in capsys.readouterr().err


def test_mining_keeps_exactly_the_frames_the_expert_fires_on(hard, tmp_path):
    from detector.expert import Expert
    from experiments.training.mine_negatives import mine

    out, rows = hard
    weights = ROOT / "weights" / "near.pt"
    everything = mine(weights, out, tmp_path / "all", min_score=0.0)
    assert len(everything) == len(rows)  # at score 0 every frame has some box
    kept = mine(weights, out, tmp_path / "hard", min_score=0.3)
    expert = Expert(weights, input_size=None, conf_threshold=0.3, threads=1)
    fired = {r["image"] for r in rows if len(expert.detect(cv2.imread(str(out / r["image"]))[..., ::-1].copy()))}
    assert {r["image"] for r in kept} == fired
    written = [json.loads(line) for line in (tmp_path / "hard" / "manifest.jsonl").read_text().splitlines()]
    assert written == kept and all(r["mined_score"] >= 0.3 for r in kept)
    for r in kept:
        assert (tmp_path / "hard" / r["image"]).is_file()
        assert (tmp_path / "hard" / "labels" / (r["image"][7:-4] + ".txt")).read_text() == ""


def test_mining_cli_rejects_a_pool_without_manifest(tmp_path, capsys):
    from experiments.training.mine_negatives import parse_args as mine_args

    with pytest.raises(SystemExit) as e:
        mine_args(["--weights", str(ROOT / "weights" / "near.pt"), "--pool", str(tmp_path), "--out", "x"])
    assert e.value.code == 2 and "--pool" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        mine_args(["--weights", "w.pt", "--pool", str(tmp_path), "--out", "x", "--min-score", "2"])
    assert "--min-score" in capsys.readouterr().err
