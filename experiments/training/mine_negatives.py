"""Hard-negative mining: keep the pad-free frames an expert still fires on.

    python -m experiments.mine_negatives --weights PATH --pool DIR --out DIR [--min-score S]

Runs the expert of ``--weights`` on every pad-free frame of a pool dataset
(``make_dataset`` output, e.g. ``--negative-fraction 1 --decoy-share 0.9``)
and copies the frames whose best detection scores at least ``--min-score``
(images, empty labels, manifest rows with that score added) into ``--out``, a
dataset ``train_expert --data`` reads beside the others. The pool must come
from training scene seeds: mining on validation or test scenes would leak
them into training.
"""
from __future__ import annotations

import argparse
import json
import logging
import shutil
from pathlib import Path

import cv2
from tqdm import tqdm

from common.argtypes import unit_interval

log = logging.getLogger("mine_negatives")


def mine(weights: Path, pool: Path, out: Path, min_score: float, threads: int = 1) -> list[dict]:
    """Copy the pool's pad-free frames scored >= ``min_score`` into ``out``; returns their manifest rows."""
    from detector.expert import Expert  # torch is imported only here

    rows = [json.loads(line) for line in (pool / "manifest.jsonl").read_text().splitlines() if line.strip()]
    expert = Expert(weights, input_size=None, conf_threshold=min_score, threads=threads)
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "labels").mkdir(parents=True, exist_ok=True)
    kept = []
    for row in tqdm(rows, desc=f"mining {pool.name}", unit="img"):
        if row.get("box_px") is not None:
            continue  # a pad frame is no negative
        img = cv2.imread(str(pool / row["image"]), cv2.IMREAD_COLOR)
        if img is None:
            raise SystemExit(f"{pool / row['image']}: not a readable image")
        det = expert.detect(img[..., ::-1].copy())
        if len(det):
            name = Path(row["image"]).stem
            shutil.copyfile(pool / row["image"], out / "images" / f"{name}.png")
            (out / "labels" / f"{name}.txt").write_text("")
            kept.append({**row, "mined_score": round(float(det[0, 4]), 4)})
    with open(out / "manifest.jsonl", "w") as f:
        f.writelines(json.dumps(r) + "\n" for r in kept)
    (out / "data.yaml").write_text(
        f"# hard negatives mined from {pool} by {weights} (score >= {min_score})\n"
        f"path: {out.resolve()}\ntrain: images\nnames:\n  0: helipad\nnc: 1\n")
    log.info("kept %d of %d pad-free frames (best score >= %.2f) in %s", len(kept), len(rows), min_score, out)
    return kept


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m experiments.mine_negatives", description=__doc__.splitlines()[0])
    p.add_argument("--weights", required=True, type=Path, help="the expert's weights file")
    p.add_argument("--pool", required=True, type=Path, help="dataset to mine (make_dataset output, training seeds)")
    p.add_argument("--out", required=True, type=Path, help="output dataset directory")
    p.add_argument("--min-score", type=unit_interval("--min-score"), default=0.1,
                   help="keep frames whose best detection scores at least this, 0..1 (default %(default)s)")
    a = p.parse_args(argv)
    if not (a.pool / "manifest.jsonl").is_file():
        p.error(f"--pool: no manifest.jsonl in {a.pool} (not a make_dataset output)")
    if not a.weights.is_file():
        p.error(f"--weights: no such file {a.weights}")
    return a


def main(argv=None) -> list[dict]:
    a = parse_args(argv)
    return mine(a.weights, a.pool, a.out, a.min_score)


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    main()
