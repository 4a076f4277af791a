"""Calibrate each expert's confidence, and check its DFL uncertainty, on validation frames.

    python -m experiments.calibrate [--expert far|near|both] [--n-fit N] [--n-held N] [--write | --write-to DIR] [--out DIR]

Renders frames as the experts meet them in flight (camera 3-130 m above the
pad, log-uniform; a quarter pad-free over decoy roofs and clutter) from
validation scene seeds only: the fit from seeds 260000+, the held-out check
from 280000+ (no training, test or landing scene). Both experts see the same
frames, at the services' operating threshold. A box is correct when its IoU
with the pad's true box is >= 0.5 (the first such box of a frame, by
confidence; the rest are duplicates).

Per expert it fits :mod:`detector.calibration` (Platt scaling per box-size
bin), measures the expected calibration error (ECE) before and after on the
held-out frames, and checks the localisation uncertainty: on the correct
held-out boxes, the predicted centre sigma against the real centre error
(Spearman rank correlation, and the error per sigma bin: a sigma that means
what it says has RMS error per axis = sigma). It writes ``DIR/<expert>.json``
and ``DIR/<expert>_reliability.png`` (default DIR: docs/results/calibration);
``--write`` stores the calibration (with these numbers) in the weights file's
``meta["calibration"]``; re-export the ONNX file afterwards (python -m
experiments.export), whose sha256 check refuses the old one. Ends with one
line per expert: ``<expert> ece_before=<x> ece_after=<y> spearman_sigma=<r> sigma_scale=<k>``.
"""
from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np
from tqdm import tqdm

from common.argtypes import positive_int
from detector.calibration import Calibration, fit, reliability
from experiments.training.coco import iou

log = logging.getLogger("calibrate")

FIT_SEED, HELD_SEED = 260_000, 280_000  # first validation scene seeds of the fit and the held-out frames
ALTITUDE_M = (3.0, 130.0)  # camera height above the pad, m: the whole descent, both experts
IOU_CORRECT = 0.5
OPERATING_CONF = 0.5  # the services' threshold (services/expert/node.py): only these boxes are published
SIGMA_BINS = 6


def render_frames(first_seed: int, n: int) -> list[dict]:
    """``n`` frames with their true pad box (None when pad-free), from scene seeds ``first_seed...``."""
    from experiments.training.make_dataset import SampleSource

    src = SampleSource("val", first_seed, np.random.default_rng([first_seed, 1]), altitude_m=ALTITUDE_M)
    return [{"image": s.image, "gt": s.box} for s in (src.draw() for _ in tqdm(range(n), desc=f"render {first_seed}"))]


def label_boxes(expert, frames: list[dict]) -> dict[str, np.ndarray]:
    """Every published box of ``expert`` on ``frames``: conf, w, h, sigma, correct, centre error (px, NaN if
    wrong)."""
    cols: dict[str, list] = {k: [] for k in ("conf", "w", "h", "sigma", "correct", "err")}
    for f in tqdm(frames, desc="detect"):
        found = False
        for b in expert.detect(f["image"], with_sigma=True):
            ok = f["gt"] is not None and not found and iou(b, f["gt"]) >= IOU_CORRECT
            found |= ok
            err = float(np.hypot(b[0] - f["gt"][0], b[1] - f["gt"][1])) if ok else np.nan
            for k, v in zip(cols, (b[4], b[2], b[3], b[5], ok, err)):
                cols[k].append(float(v))
    return {k: np.asarray(v) for k, v in cols.items()}


def sigma_check(boxes: dict[str, np.ndarray]) -> dict:
    """Predicted centre sigma against the real centre error of the correct boxes."""
    from scipy.stats import spearmanr

    ok = boxes["correct"] > 0
    sig, err = boxes["sigma"][ok], boxes["err"][ok]
    if len(sig) < 10:
        return {"n": int(len(sig))}
    per_axis = err / np.sqrt(2.0)  # a 2-D error of per-axis sigma s has RMS s * sqrt(2)
    edges = np.quantile(sig, np.linspace(0, 1, SIGMA_BINS + 1))
    idx = np.clip(np.searchsorted(edges, sig, side="right") - 1, 0, SIGMA_BINS - 1)
    bins = [{"sigma_px": round(float(sig[idx == i].mean()), 3), "rms_err_px": round(float(
        np.sqrt(np.mean(per_axis[idx == i] ** 2))), 3), "n": int((idx == i).sum())} for i in range(SIGMA_BINS)
        if (idx == i).any()]
    rho = spearmanr(sig, err)
    return {"n": int(len(sig)), "spearman": round(float(rho.statistic), 3), "p_value": float(rho.pvalue),
            # k with RMS(error per axis) = k * sigma over all boxes: the gates scale sigma by it
            "sigma_scale": round(float(np.sqrt(np.mean(per_axis ** 2) / np.mean(sig ** 2))), 3), "bins": bins}


def calibrate(expert, fit_frames: list[dict], held_frames: list[dict]) -> tuple[Calibration, dict]:
    """The fitted calibration and its report (ECE before/after on the held-out frames, sigma check)."""
    tr, te = label_boxes(expert, fit_frames), label_boxes(expert, held_frames)
    cal = fit(tr["conf"], tr["w"], tr["h"], tr["correct"])
    after = cal.apply(te["conf"], te["w"], te["h"])
    k = cal.bin_of(te["w"], te["h"])
    per_bin = [{"side_px": _bin_name(cal, i), "n": int((k == i).sum()), "precision": _mean(te["correct"][k == i]),
                "mean_conf": _mean(te["conf"][k == i]), "mean_conf_cal": _mean(after[k == i]),
                "a": round(cal.a[i], 4), "b": round(cal.b[i], 4)} for i in range(len(cal.a))]
    report = {"fit_boxes": int(len(tr["conf"])), "held_boxes": int(len(te["conf"])),
              "before": reliability(te["conf"], te["correct"]), "after": reliability(after, te["correct"]),
              "by_size": per_bin, "sigma": sigma_check(te)}
    return cal, report


def _mean(x: np.ndarray) -> float | None:
    return round(float(x.mean()), 4) if len(x) else None


def _bin_name(cal: Calibration, i: int) -> str:
    lo = cal.edges_px[i - 1] if i > 0 else 0
    return f"{lo:g}-{cal.edges_px[i]:g}" if i < len(cal.edges_px) else f">{lo:g}"


def plot(name: str, report: dict, path: Path) -> None:
    """Reliability diagram before/after, and the sigma check."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(9, 4))
    for key, style in (("before", "o-"), ("after", "s-")):
        rel = report[key]
        pts = [(b["conf"], b["acc"]) for b in rel["bins"] if b["n"]]
        ax.plot(*zip(*pts), style, label=f"{key}: ECE {rel['ece']:.3f}")
    ax.plot([0, 1], [0, 1], "k:", lw=1)
    ax.set(xlabel="confidence", ylabel="share correct (IoU >= 0.5)", xlim=(0.45, 1.0), ylim=(0, 1.02),
           title=f"{name} expert: reliability (held-out)")
    ax.legend(loc="upper left")
    sig = report["sigma"]
    if sig.get("bins"):
        xs = [b["sigma_px"] for b in sig["bins"]]
        bx.plot(xs, [b["rms_err_px"] for b in sig["bins"]], "o-", label=f"Spearman {sig['spearman']:.2f}")
        top = max(xs + [b["rms_err_px"] for b in sig["bins"]])
        bx.plot([0, top], [0, top], "k:", lw=1)
        bx.legend(loc="upper left")
    bx.set(xlabel="predicted centre sigma, px", ylabel="RMS centre error per axis, px", title="DFL uncertainty")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_into_weights(path: Path, cal: Calibration, report: dict, target: Path | None = None) -> None:
    """Store ``cal`` (and its measured numbers) in the meta of weights file ``path`` (or of a copy at
    ``target``); the tensors are untouched."""
    import torch

    payload = torch.load(path, map_location="cpu", weights_only=True)
    payload["meta"] = {**payload.get("meta", {}), "calibration": cal.to_meta(
        fit_seed=FIT_SEED, held_seed=HELD_SEED, ece_before=report["before"]["ece"],
        ece_after=report["after"]["ece"], spearman_sigma=report["sigma"].get("spearman"),
        sigma_scale=report["sigma"].get("sigma_scale"))}
    target = target or path
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(target.name + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(target)


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m experiments.calibrate", description=__doc__.splitlines()[0])
    p.add_argument("--expert", choices=("far", "near", "both"), default="both")
    p.add_argument("--weights-dir", type=Path, default=Path("weights"), help="where <expert>.pt lies")
    p.add_argument("--n-fit", type=positive_int("--n-fit"), default=1200, help="fit frames (default 1200)")
    p.add_argument("--n-held", type=positive_int("--n-held"), default=800, help="held-out frames (default 800)")
    p.add_argument("--backend", choices=("torch", "onnxruntime"), default="onnxruntime",
                   help="what runs the network (the same boxes within 1e-3 px)")
    p.add_argument("--out", type=Path, default=Path("docs/results/calibration"))
    p.add_argument("--write", action="store_true", help="store the calibration in the weights files")
    p.add_argument("--write-to", type=Path, default=None, metavar="DIR",
                   help="store it in calibrated copies DIR/<expert>.pt instead (the files read stay as they are)")
    return p.parse_args(argv)


def main(argv=None) -> dict:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    a = parse_args(argv)
    from detector.backends import load_expert

    names = ("far", "near") if a.expert == "both" else (a.expert,)
    fit_frames, held_frames = render_frames(FIT_SEED, a.n_fit), render_frames(HELD_SEED, a.n_held)
    a.out.mkdir(parents=True, exist_ok=True)
    reports = {}
    for name in names:
        weights = a.weights_dir / f"{name}.pt"
        expert = load_expert(weights, a.backend, conf_threshold=OPERATING_CONF)
        cal, rep = calibrate(expert, fit_frames, held_frames)
        rep["calibration"] = cal.to_meta()
        (a.out / f"{name}.json").write_text(json.dumps(rep, indent=1) + "\n")
        plot(name, rep, a.out / f"{name}_reliability.png")
        if a.write or a.write_to:
            target = a.write_to / f"{name}.pt" if a.write_to else weights
            write_into_weights(weights, cal, rep, target)
            log.info("%s: calibration stored; re-export with python -m experiments.export --expert %s", target, name)
        reports[name] = rep
        print(f"{name} ece_before={rep['before']['ece']:.4f} ece_after={rep['after']['ece']:.4f} "
              f"spearman_sigma={rep['sigma'].get('spearman')} sigma_scale={rep['sigma'].get('sigma_scale')}")
    return reports


if __name__ == "__main__":
    main()
