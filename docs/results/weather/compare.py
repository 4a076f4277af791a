"""The weather round's verdict: each candidate against its shipped file on the same test frames.

    python docs/results/weather/compare.py runs/weather_round2 [--json OUT.json]

Reads ``DIR/TAG/CONDITION/metrics.json`` (experiments.eval_detector) for TAG in near_shipped, near_w1, near_w2,
near_w3, far_shipped, far_w2, far_w3 and CONDITION in clear, night, rain, glare, occluded; prints one table per
expert and the criterion set before round 1 (docs/results/README.md, session 12): on the clear test set the mAP50
of every band in the expert's regime within 0.02 of the shipped file's, and decoy false positives at most 2 per 100
frames.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REGIME = {"near": ("0-10", "10-30", "30-60"), "far": ("30-60", "60-90", "90-130")}  # the bands each expert is for
CANDIDATES = {"near": ("near_w1", "near_w2", "near_w3"), "far": ("far_w2", "far_w3")}  # w3: round 2b
CONDITIONS = ("clear", "night", "rain", "glare", "occluded")
MAP_DROP = 0.02  # largest allowed fall of a regime band's clear mAP50
DECOY_FP = 2.0  # most decoy false positives per 100 pad-free frames


def metrics(root: Path, tag: str, condition: str) -> dict | None:
    f = root / tag / condition / "metrics.json"
    return json.loads(f.read_text()) if f.is_file() else None


def row(m: dict | None, bands) -> str:
    if m is None:
        return "not run"
    maps = "/".join(f"{m['bands'][b]['map50']:.3f}" for b in bands)
    return f"{maps} (recall {m['recall']:.2f}, decoy FP {m['decoy_fp_per_100']:.0f})"


def verdict(shipped: dict | None, cand: dict | None, bands) -> tuple[bool | None, str]:
    if shipped is None or cand is None:
        return None, "incomplete"
    drops = {b: shipped["bands"][b]["map50"] - cand["bands"][b]["map50"] for b in bands}
    worst = max(drops, key=drops.get)
    ok = drops[worst] <= MAP_DROP and cand["decoy_fp_per_100"] <= DECOY_FP
    return ok, (f"largest clear mAP50 fall {drops[worst]:+.3f} ({worst} m), decoy FP "
                f"{cand['decoy_fp_per_100']:.0f}/100: {'meets' if ok else 'FAILS'} the criterion")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python docs/results/weather/compare.py", description=__doc__.splitlines()[0])
    p.add_argument("root", type=Path, help="the round's output folder (runs/weather_round2)")
    p.add_argument("--json", type=Path, default=None, help="also write the verdicts here")
    a = p.parse_args(argv)
    if not a.root.is_dir():
        p.error(f"{a.root}: no such folder")
    out = {}
    for expert, cands in CANDIDATES.items():
        bands = REGIME[expert]
        print(f"\n{expert} (mAP50 of bands {', '.join(bands)} m)")
        print("| file | " + " | ".join(CONDITIONS) + " |")
        print("|---|" + "---|" * len(CONDITIONS))
        for tag in (f"{expert}_shipped", *cands):
            print(f"| {tag} | " + " | ".join(row(metrics(a.root, tag, c), bands) for c in CONDITIONS) + " |")
        for tag in cands:
            ok, why = verdict(metrics(a.root, f"{expert}_shipped", "clear"), metrics(a.root, tag, "clear"), bands)
            out[tag] = {"meets": ok, "why": why}
            print(f"{tag}: {why}")
    if a.json:
        a.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
