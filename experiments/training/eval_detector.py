"""COCO evaluation of one expert on a held-out test set, by altitude band.

    python -m experiments.eval_detector --expert far|near --weights PATH --out DIR [--test-seed S] [--n-per-band N]
        [--backend torch|onnxruntime|openvino] [--precision f32|bf16] [--exported FILE]

The test set is rendered on the spot from scene seeds no training or
validation split uses (``--test-seed``, default the test split's first
seed): for every altitude band (height of the camera above the pad,
0-10, 10-30, 30-60, 60-90, 90-130 m) ``--n-per-band`` frames with the pad in
view, plus ``--n-negative`` pad-free frames (decoy roofs and clutter). Both
experts are scored on the same frames (pass the same seed), so the table
shows how each does outside its own regime.

Writes ``DIR/metrics.json`` (overall and per-band COCO mAP50 / mAP50-95 by
pycocotools, each band on its own frames (``bands``) and also with the
pad-free frames added (``bands_with_negatives``); precision and recall at the operating threshold; decoy false
positives per 100 pad-free frames; inference ms) and ``DIR/pr_curve.png``.

``--backend onnxruntime|openvino`` scores the exported file of the weights (``weights/far.onnx``; or
``--exported FILE``, e.g. the int8 ``weights/far.int8.onnx`` of ``python -m experiments.export --int8``,
on ONNX Runtime unless ``--backend`` says otherwise) instead of the weights on torch, ``--precision bf16``
in OpenVINO's bfloat16: the same frames, so two runs' ``metrics.json`` compare band by band (issue 14's
reduced-precision bound: no band's mAP50 lower by more than 0.01, no more decoy false positives). A file
that is refused (made from other weights, unreadable) ends the run with its one-line reason: never a
fallback to torch.
"""
from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from common.argtypes import non_negative_int, positive_int
from detector.backends import BACKENDS, PRECISIONS
from detector.errors import ExportedFileError, WeightsError
from experiments.training.coco import coco_map, iou
from experiments.training.make_dataset import (DEFAULT_WEATHERS, MAX_OCCLUSION, SPLIT_SEEDS, WEATHER_KINDS,
                                               SampleSource, occlusion_range, weather_kinds)

log = logging.getLogger("eval_detector")

BANDS = {"0-10": (3.0, 10.0), "10-30": (10.0, 30.0), "30-60": (30.0, 60.0), "60-90": (60.0, 90.0),
         "90-130": (90.0, 130.0)}  # height above the pad, m (the lowest band starts at 3 m)
IOU_MATCH = 0.5


def render_test_set(seed: int, n_per_band: int, n_negative: int, weathers=DEFAULT_WEATHERS,
                    occlusion=None) -> list[dict]:
    """Frames with their boxes and bands, drawn from scene seeds ``seed...`` in the conditions ``weathers``
    (:func:`experiments.training.make_dataset.random_weather`), the pads partly covered by ``occlusion``
    (lo, hi share; None: uncovered)."""
    items = []
    for b, (name, rng_m) in enumerate(BANDS.items()):
        src = SampleSource("test", seed + 1000 * b, np.random.default_rng([seed, b]), altitude_m=rng_m,
                           weathers=weathers, occlusion=occlusion)
        for _ in range(n_per_band):
            s = src.draw(negative=False)
            items.append({"image": s.image, "gt": [s.box], "band": name, "meta": s.meta})
    src = SampleSource("test", seed + 9000, np.random.default_rng([seed, 99]), altitude_m=(3.0, 130.0),
                       weathers=weathers, occlusion=occlusion)
    for _ in range(n_negative):
        s = src.draw(negative=True)
        items.append({"image": s.image, "gt": [], "band": "negative", "meta": s.meta})
    return items


def precision_recall(items, dets, thr: float) -> tuple[float, float, float]:
    """Precision, recall and decoy false positives per 100 pad-free frames at ``thr``."""
    tp = fp = fn = neg_fp = n_neg = 0
    for it, d in zip(items, dets):
        d = d[d[:, 4] >= thr] if len(d) else d
        matched = False
        for row in d:
            if it["gt"] and not matched and iou(row[:4], it["gt"][0]) >= IOU_MATCH:
                tp, matched = tp + 1, True
            else:
                fp += 1
        fn += bool(it["gt"]) and not matched
        if not it["gt"]:
            n_neg += 1
            neg_fp += len(d)
    prec = tp / (tp + fp) if tp + fp else 1.0
    rec = tp / (tp + fn) if tp + fn else 0.0
    return prec, rec, 100.0 * neg_fp / max(n_neg, 1)


def band_maps(items, dets, extra: list[int]) -> dict:
    """mAP per altitude band on that band's frames, plus the frames ``extra``.

    ``bands`` (extra = none) is the analogue of COCO's area ranges, which
    ignore what lies outside the range; ``bands_with_negatives`` (extra = the
    pad-free frames) also charges every band with the decoys' false positives,
    which ``decoy_fp_per_100`` reports on their own.
    """
    out = {}
    for name in BANDS:
        own = [i for i, it in enumerate(items) if it["band"] == name]
        m = coco_map([items[i]["gt"] for i in own + extra], [dets[i] for i in own + extra])
        out[name] = {"map50": m["map50"], "map50_95": m["map50_95"], "n": len(own)}
    return out


def evaluate(expert_name: str, weights: Path, items: list[dict], thr: float, ex=None) -> tuple[dict, dict]:
    """Metrics and the overall PR curve of the detector ``ex`` (default: ``weights`` on torch, :func:`_detector`)."""
    ex = ex or _detector(weights, None)
    t0 = time.perf_counter()
    dets = [ex.detect(it["image"]) for it in tqdm(items, desc=f"{expert_name} on test", unit="img")]
    ms = (time.perf_counter() - t0) * 1000 / max(len(items), 1)
    neg = [i for i, it in enumerate(items) if not it["gt"]]
    overall = coco_map([it["gt"] for it in items], dets)
    curve = overall.pop("precision_curve", None)
    prec, rec, fp100 = precision_recall(items, dets, thr)
    metrics = {"expert": expert_name, "weights": str(weights), "input_size": ex.input_size, "threshold": thr,
               **({"exported": ex.path, "quantization": ex.info.quantization, "backend": ex.backend,
                   "arithmetic": ex.precision} if ex.backend != "torch" else {}),  # f32 or bf16
               "overall": {"map50": overall["map50"], "map50_95": overall["map50_95"]},
               "bands": band_maps(items, dets, []), "bands_with_negatives": band_maps(items, dets, neg),
               "precision": prec, "recall": rec, "decoy_fp_per_100": fp100, "n_images": len(items),
               "n_negative": len(neg), "ms_per_frame_1_thread": round(ms, 1)}
    return metrics, curve


def _detector(weights: Path, exported: Path | None, backend: str = "torch", precision: str = "f32"):
    """The weights on torch, or ``exported`` (default: beside the weights) on ``backend``; every box kept
    (conf >= 0.001) for the curves."""
    if backend == "torch" and exported is None:
        from detector.expert import Expert

        return Expert(weights, input_size=None, conf_threshold=0.001, threads=1)
    from detector.backends import ExportedExpert
    from detector.exported import exported_path

    return ExportedExpert(exported or exported_path(weights), weights, conf_threshold=0.001, threads=1,
                          backend="onnxruntime" if backend == "torch" else backend, precision=precision)


def plot_pr(curve: dict, metrics: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 4), dpi=120)
    ax.plot(curve["recall"], curve["precision"], lw=2)
    ax.set(xlabel="recall", ylabel="precision", xlim=(0, 1), ylim=(0, 1.02),
           title=f"{metrics['expert']} expert, IoU 0.5: mAP50 {metrics['overall']['map50']:.3f}")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m experiments.eval_detector", description=__doc__.splitlines()[0])
    p.add_argument("--expert", required=True, choices=("far", "near"))
    p.add_argument("--weights", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--test-seed", type=non_negative_int("--test-seed"), default=SPLIT_SEEDS["test"], help="first scene seed of the test set")
    p.add_argument("--n-per-band", type=positive_int("--n-per-band"), default=60, help="frames with the pad per band")
    p.add_argument("--n-negative", type=positive_int("--n-negative"), default=100, help="pad-free frames")
    p.add_argument("--conf", type=float, default=0.5, help="operating confidence threshold (the services' default)")
    p.add_argument("--weathers", default=",".join(DEFAULT_WEATHERS), metavar="LIST",
                   help=f"conditions of the test frames, of {', '.join(WEATHER_KINDS)} (default: the training mix)")
    p.add_argument("--occlusion", type=occlusion_range("--occlusion"), default=None, metavar="LO,HI",
                   help=f"share of each test city's pad covered, 0..{MAX_OCCLUSION} (default: none)")
    p.add_argument("--backend", choices=BACKENDS, default="torch",
                   help="what runs the network: torch (the weights file), or onnxruntime / openvino (the exported "
                        "file beside it, or --exported)")
    p.add_argument("--precision", choices=PRECISIONS, default="f32",
                   help="the network's arithmetic: f32, or bf16 (--backend openvino only)")
    p.add_argument("--exported", type=Path, default=None, metavar="FILE",
                   help="score this exported file of --weights (float or int8) instead of the weights on torch "
                        "(on ONNX Runtime unless --backend openvino)")
    a = p.parse_args(argv)
    try:
        a.weathers = weather_kinds(a.weathers)
    except ValueError as e:
        p.error(f"--weathers: {e}")
    if not a.weights.is_file():
        p.error(f"--weights: {a.weights} not found")
    if a.exported is not None and not a.exported.is_file():
        p.error(f"--exported: {a.exported} not found (write it with python -m experiments.export)")
    if not 0 < a.conf < 1:
        p.error(f"--conf: {a.conf} outside (0, 1)")
    if a.precision == "bf16" and a.backend != "openvino":
        p.error(f"--precision bf16: only --backend openvino runs bf16 (got --backend {a.backend})")
    return a


def main(a=None) -> dict:
    a = a if isinstance(a, argparse.Namespace) else parse_args(a)
    try:
        detector = _detector(a.weights, a.exported, a.backend, a.precision)  # a refused file stops here, before
    except (ExportedFileError, WeightsError, ImportError) as e:  # the frames are rendered
        raise SystemExit(f"eval_detector: {e}") from None
    items = render_test_set(a.test_seed, a.n_per_band, a.n_negative, a.weathers, a.occlusion)
    metrics, curve = evaluate(a.expert, a.weights, items, a.conf, detector)
    metrics["test_seed"] = a.test_seed
    if a.weathers != DEFAULT_WEATHERS:
        metrics["weathers"] = list(a.weathers)
    if a.occlusion:
        metrics["occlusion"] = list(a.occlusion)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    if curve:
        plot_pr(curve, metrics, a.out / "pr_curve.png")
    print(f"{a.expert}: mAP50 {metrics['overall']['map50']:.3f} mAP50-95 {metrics['overall']['map50_95']:.3f} "
          f"P {metrics['precision']:.3f} R {metrics['recall']:.3f} decoy FP/100 {metrics['decoy_fp_per_100']:.1f}")
    for name, b in metrics["bands"].items():
        print(f"  {name:>7} m: mAP50 {b['map50']:.3f} mAP50-95 {b['map50_95']:.3f} (n={b['n']})")
    return metrics


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    main(parse_args())
