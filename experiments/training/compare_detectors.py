"""Two evaluations of the experts side by side: a reproduction's against the shipped ones.

    python -m experiments.compare_detectors --ours runs/repro/docs/results/detectors
        [--shipped docs/results/detectors] [--tolerance 0.01] [--out compare.md]
    python -m experiments.compare_detectors --curves A.pt B.pt.ckpt

Each folder holds ``far/metrics.json`` and ``near/metrics.json`` as
:mod:`experiments.training.eval_detector` writes them (the same test frames:
their seed and counts must agree). Every band's test-set mAP50 is judged:
within ``--tolerance`` of the shipped one or not (issue 18: a full pipeline
run must meet the shipped experts' numbers within 0.01 mAP50 per band, or
the difference be explained). The bands with the pad-free frames added, the
overall mAP50 and the decoy false positives are shown beside, not judged.
Ends with ``within=<n>/<m> max_abs_diff=<x>``; exits 1 when a band is outside.

``--curves`` prints instead two trainings' validation mAP50 epoch by epoch,
from weights files or training checkpoints (``OUT.ckpt``, a run still going).
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from common.argtypes import number

log = logging.getLogger("compare_detectors")

EXPERTS = ("far", "near")
SAME_TEST_SET = ("test_seed", "n_images", "n_negative", "input_size", "threshold")  # must agree to compare at all


def load(folder: Path, expert: str) -> dict:
    path = folder / expert / "metrics.json"
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise SystemExit(f"compare_detectors: {path}: no such file (run experiments.eval_detector first)") from None
    except (OSError, ValueError) as e:
        raise SystemExit(f"compare_detectors: {path}: not a readable metrics file ({e})") from None


def _check_comparable(expert: str, ours: dict, shipped: dict) -> None:
    differ = [k for k in SAME_TEST_SET if ours.get(k) != shipped.get(k)]
    if differ:
        what = ", ".join(f"{k} {ours.get(k)!r} vs {shipped.get(k)!r}" for k in differ)
        raise SystemExit(f"compare_detectors: {expert}: not the same test set ({what})")
    if set(ours["bands"]) != set(shipped["bands"]):
        raise SystemExit(f"compare_detectors: {expert}: other bands ({sorted(ours['bands'])} vs "
                         f"{sorted(shipped['bands'])})")


def compare(ours: dict, shipped: dict, tolerance: float) -> list[dict]:
    """One row per expert and band: both mAP50s (alone and with the pad-free frames), the difference and
    whether it is within ``tolerance``."""
    rows = []
    for expert in EXPERTS:
        o, s = ours[expert], shipped[expert]
        _check_comparable(expert, o, s)
        for band in s["bands"]:
            diff = o["bands"][band]["map50"] - s["bands"][band]["map50"]
            rows.append({"expert": expert, "band": band, "shipped": s["bands"][band]["map50"],
                         "ours": o["bands"][band]["map50"], "diff": diff, "within": abs(diff) <= tolerance,
                         "shipped_neg": s["bands_with_negatives"][band]["map50"],
                         "ours_neg": o["bands_with_negatives"][band]["map50"]})
    return rows


def table(ours: dict, shipped: dict, rows: list[dict], tolerance: float) -> str:
    lines = [f"| expert | band (m) | shipped mAP50 | ours | diff | within {tolerance:g} | with pad-free frames: "
             "shipped / ours |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['expert']} | {r['band']} | {r['shipped']:.4f} | {r['ours']:.4f} | {r['diff']:+.4f} | "
                     f"{'yes' if r['within'] else '**no**'} | {r['shipped_neg']:.4f} / {r['ours_neg']:.4f} |")
    lines.append("")
    for e in EXPERTS:
        o, s = ours[e], shipped[e]
        lines.append(f"- {e}: overall mAP50 {s['overall']['map50']:.4f} shipped, {o['overall']['map50']:.4f} ours; "
                     f"decoy false positives per 100 pad-free frames {s['decoy_fp_per_100']:g} / "
                     f"{o['decoy_fp_per_100']:g}; P {s['precision']:.3f} / {o['precision']:.3f}, "
                     f"R {s['recall']:.3f} / {o['recall']:.3f}")
    return "\n".join(lines) + "\n"


def summary(rows: list[dict]) -> str:
    within = sum(r["within"] for r in rows)
    return f"within={within}/{len(rows)} max_abs_diff={max(abs(r['diff']) for r in rows):.4f}"


def history(path: Path) -> dict[int, float]:
    """Validation mAP50 by epoch of a weights file (its meta) or a training checkpoint (its top level)."""
    import torch

    try:
        saved = torch.load(path, map_location="cpu", weights_only=False)
        entries = saved["history"] if "history" in saved else saved["meta"]["history"]
        return {h["epoch"]: h["val"]["map50"] for h in entries if "val" in h}
    except FileNotFoundError:
        raise SystemExit(f"compare_detectors: {path}: no such file") from None
    except Exception as e:  # noqa: BLE001 - whatever torch or the layout raise, it is one line naming the file
        raise SystemExit(f"compare_detectors: {path}: no training history in it ({type(e).__name__}: {e})") from None


def curves(a: Path, b: Path) -> str:
    ha, hb = history(a), history(b)
    lines = [f"| epoch | {a} | {b} | diff |", "|---|---|---|---|"]
    for ep in sorted(set(ha) | set(hb)):
        va, vb = ha.get(ep), hb.get(ep)
        diff = f"{vb - va:+.3f}" if va is not None and vb is not None else "-"
        lines.append(f"| {ep} | {'-' if va is None else f'{va:.3f}'} | {'-' if vb is None else f'{vb:.3f}'} | {diff} |")
    return "\n".join(lines) + "\n"


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m experiments.compare_detectors", description=__doc__.splitlines()[0])
    p.add_argument("--ours", type=Path, help="folder with far/ and near/metrics.json to judge")
    p.add_argument("--curves", type=Path, nargs=2, metavar=("A", "B"),
                   help="instead: two weights files or training checkpoints, validation mAP50 per epoch")
    p.add_argument("--shipped", type=Path, default=Path("docs/results/detectors"),
                   help="the reference folder (default %(default)s: the shipped experts' evaluation)")
    p.add_argument("--tolerance", type=number("--tolerance", float, 0.0, 1.0), default=0.01,
                   help="largest |difference| of a band's mAP50 counted as the same, 0..1 (default %(default)s)")
    p.add_argument("--out", type=Path, default=None, help="also write the table (markdown) here")
    a = p.parse_args(argv)
    if (a.ours is None) == (a.curves is None):
        p.error("give --ours DIR (test-set bands against --shipped) or --curves A B (validation per epoch)")
    return a


def main(a: argparse.Namespace) -> int:
    """Print the comparison (and write it to ``--out``); 1 when a band is outside the tolerance."""
    if a.curves:
        text, ok = curves(*a.curves), True
    else:
        ours = {e: load(a.ours, e) for e in EXPERTS}
        shipped = {e: load(a.shipped, e) for e in EXPERTS}
        rows = compare(ours, shipped, a.tolerance)
        text, ok = table(ours, shipped, rows, a.tolerance) + summary(rows) + "\n", all(r["within"] for r in rows)
    if a.out:
        a.out.write_text(text)
    print(text, end="")
    return 0 if ok else 1


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING)
    sys.exit(main(parse_args()))
