"""Write ``weights/MODEL_CARD.md`` from the shipped weights and their evaluations.

    python -m experiments.model_card [--weights-dir weights] [--metrics-dir docs/results/detectors]

Reads each expert's weights file (architecture, training history kept in its
``meta``) and the ``metrics.json`` files written by
``experiments.training.eval_detector`` (``<metrics-dir>/<expert>/metrics.json``), counts
parameters and FLOPs at the expert's input size, and writes the card.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from detector.expert import load_weights

BANDS = ("0-10", "10-30", "30-60", "60-90", "90-130")


def conv_flops(model, size: int) -> int:
    """Multiply-accumulates x 2 of every convolution for one size x size input."""
    total = 0

    def hook(mod, inp, out):
        nonlocal total
        k = mod.kernel_size[0] * mod.kernel_size[1]
        total += 2 * out.numel() * (mod.in_channels // mod.groups) * k

    hooks = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, torch.nn.Conv2d)]
    with torch.inference_mode():
        model(torch.zeros(1, 3, size, size))
    for h in hooks:
        h.remove()
    return total


def metrics_table(metrics: dict[str, dict]) -> list[str]:
    lines = ["| expert | overall mAP50 | mAP50-95 | " + " | ".join(f"{b} m" for b in BANDS) +
             " | P | R | decoy FP/100 |", "|---" * (6 + len(BANDS)) + "|"]
    for name, m in metrics.items():
        bands = " | ".join(_band_cell(m, b) for b in BANDS)
        lines.append(f"| {name} | {m['overall']['map50']:.3f} | {m['overall']['map50_95']:.3f} | {bands} | "
                     f"{m['precision']:.3f} | {m['recall']:.3f} | {m['decoy_fp_per_100']:.1f} |")
    return lines


def _band_cell(m: dict, band: str) -> str:
    """mAP50 on the band's own frames, and in brackets with the pad-free frames added."""
    cell = f"{m['bands'][band]['map50']:.3f}"
    if "bands_with_negatives" in m:
        cell += f" ({m['bands_with_negatives'][band]['map50']:.3f})"
    return cell


def expert_section(name: str, path: Path, calibration_dir: Path = Path("docs/results/calibration")) -> list[str]:
    model, cfg, size, meta = load_weights(path)
    params = sum(p.numel() for p in model.parameters())
    flops = conv_flops(model, size)
    hist = meta.get("history", [])
    last_val = next((h["val"] for h in reversed(hist) if "val" in h), None)
    lines = [f"## {name} expert (`{path.name}`, {path.stat().st_size / 1e6:.1f} MB)", "",
             f"- input {size}x{size}; YOLOv8 layout, width {cfg.width_multiple}, depth {cfg.depth_multiple}, "
             f"head box/cls channels {cfg.box_channels}/{cfg.cls_channels}, reg_max {cfg.reg_max}, 1 class",
             f"- {params:,} parameters (batch-norm folded), {flops / 1e9:.2f} GFLOPs per frame at {size}x{size}",
             f"- trained {_epochs(meta.get('epochs'))}, batch {meta.get('batch')}, {meta.get('optimizer')}, lr "
             f"{meta.get('lr')}, crops {meta.get('crop')} px, seed {meta.get('seed')}, on {meta.get('train_images')} "
             f"frames (`{meta.get('data')}`) in {meta.get('train_time_s', 0) / 60:.0f} min",
             f"- command recorded in the file: `{meta.get('command')}` (the exact commands are listed above)"]
    lines += [f"  - fine-tuned from `{p.get('weights')}`: {_epochs(p.get('epochs'))}, crops {p.get('crop')} px, lr "
              f"{p.get('lr')}, {p.get('train_images')} frames (`{p.get('data')}`) in {p.get('train_time_s', 0) / 60:.0f} min"
              for p in _parents(meta)]
    if last_val:
        lines.append(f"- last validation (`{meta.get('val')}`): mAP50 {last_val['map50']:.3f}, "
                     f"mAP50-95 {last_val['map50_95']:.3f}")
    return lines + calibration_lines(name, meta, calibration_dir) + exported_lines(path) + [""]


def calibration_lines(name: str, meta: dict, report_dir: Path = Path("docs/results/calibration")) -> list[str]:
    """The confidence calibration stored in the file (experiments.calibrate), with its numbers by box size."""
    cal = meta.get("calibration")
    if not cal:
        return ["- confidence: uncalibrated (no fit in the file; the experts publish no conf_cal)"]
    lines = [f"- confidence calibrated (Platt scaling per box-size bin, fit on validation scenes {cal.get('fit_seed')}+):"
             f" ECE on held-out validation frames ({cal.get('held_seed')}+) {cal.get('ece_before')} -> "
             f"{cal.get('ece_after')}; the DFL centre sigma against the real centre error: Spearman "
             f"{cal.get('spearman_sigma')}, RMS error per axis = {cal.get('sigma_scale')} x sigma "
             f"(reliability diagram and sigma plot: `{report_dir}/{name}_reliability.png`)"]
    report = report_dir / f"{name}.json"
    if report.is_file():
        rep = json.loads(report.read_text())
        lines += ["", "  | box side, px | held-out boxes | share correct | mean conf | mean conf_cal | a | b |",
                  "  |---|---|---|---|---|---|---|"]
        lines += [f"  | {b['side_px']} | {b['n']} | {_num(b['precision'])} | {_num(b['mean_conf'])} | "
                  f"{_num(b['mean_conf_cal'])} | {b['a']} | {b['b']} |" for b in rep["by_size"]]
        lines.append("")
    return lines


def _num(x) -> str:
    return "-" if x is None else f"{x:.3f}"


def exported_lines(path: Path) -> list[str]:
    """One line on the exported ONNX file beside weights file ``path``, if there is one: made from it, or stale."""
    import onnx

    from detector.errors import WeightsError
    from detector.exported import check_metadata, exported_path

    onnx_path = Path(exported_path(path))
    if not onnx_path.is_file():
        return []
    proto = onnx.load(str(onnx_path), load_external_data=False)
    props = {p.key: p.value for p in proto.metadata_props}
    try:
        check_metadata(onnx_path, props, path)
        state = f"exported from this file (sha256 {props['source_sha256'][:12]}...)"
    except WeightsError as e:
        state = f"STALE, the experts refuse it and run torch: {e}"
    return [f"- `{onnx_path.name}` ({onnx_path.stat().st_size / 1e6:.1f} MB, ONNX opset "
            f"{proto.opset_import[0].version}, for `EXPERT_BACKEND=openvino` or `onnxruntime`): {state}"]


def _epochs(n) -> str:
    return f"{n} epoch" if n == 1 else f"{n} epochs"


def _parents(meta: dict) -> list[dict]:
    """The runs a file was fine-tuned from, newest first (``meta["init"]`` chain)."""
    out, node = [], meta.get("init")
    while node:
        out.append(node)
        node = node.get("init")
    return out


def main(a=None) -> Path:
    a = a if isinstance(a, argparse.Namespace) else parse_args(a)
    metrics = {}
    for p in sorted(a.metrics_dir.glob("*/metrics.json")):
        metrics[p.parent.name] = json.loads(p.read_text())
    out = [*a.preamble.read_text().splitlines(), ""] if a.preamble and a.preamble.exists() else ["# Model card", ""]
    for name in ("far", "near"):
        path = a.weights_dir / f"{name}.pt"
        if path.exists():
            out += expert_section(name, path, a.calibration_dir)
    if metrics:
        out += ["## Held-out test set (rendered from unseen scene seeds; both experts on the same frames)", "",
                *metrics_table(metrics), "",
                "Bands are the camera's height above the pad; each band's mAP50 is on its own frames (as COCO's "
                "area ranges ignore what lies outside the range), and in brackets with the pad-free frames "
                "(decoy roofs and clutter) added, where every false positive on a decoy lowers every band. "
                "P and R at the services' operating threshold (0.5, chosen on validation scenes), IoU 0.5.", ""]
    out += gate_section(a.weights_dir / "gate.json")
    path = a.weights_dir / "MODEL_CARD.md"
    path.write_text("\n".join(out))
    return path


def gate_section(path: Path) -> list[str]:
    """The learned gate's file (experiments.train_gate), if there is one: how it was trained, what it learned."""
    if not path.is_file():
        return []
    from services.fusion.learned import FEATURES, GateModel

    model = GateModel.load(path)
    info = model.info or {}
    held = info.get("held_out", {})
    coef = ", ".join(f"{f} {c:+.2f}" for f, c in sorted(zip(FEATURES, model.coef), key=lambda fc: -abs(fc[1])))
    what = (f"standardised coefficients, largest first: {coef}" if not model.hidden_b else
            f"{len(model.hidden_b)} hidden tanh units (their weights are in the file)")
    return ["## Learned gate (`gate.json`, fusion `--gate learned`)", "",
            f"- a {model.kind} over {len(FEATURES)} features of every box (services/fusion/learned.py), "
            f"trained on {info.get('trials')} recorded flights over validation cities ({info.get('boxes')} boxes, "
            f"{info.get('boxes_on_pad')} on the pad); `{info.get('command')}`",
            f"- held out ({info.get('held_out_trials')} of the flights, {held.get('frames_pad_in_view')} frames with "
            f"the pad in view): a box on the pad in {held.get('learned_hit')} of them (the flown paper gate "
            f"{held.get('flown_hit')}, the oracle {held.get('oracle_hit')}); a box picked where none was on the pad: "
            f"{held.get('false_picks')} of {held.get('frames_without_pad_box')} frames"
            + (f" (the flown paper gate {held['flown_false_picks']})" if "flown_false_picks" in held else ""),
            f"- {what}; threshold min_p {model.min_p}", ""]


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m experiments.model_card", description=__doc__.splitlines()[0])
    p.add_argument("--weights-dir", type=Path, default=Path("weights"))
    p.add_argument("--metrics-dir", type=Path, default=Path("docs/results/detectors"))
    p.add_argument("--preamble", type=Path, default=Path("docs/model_card_preamble.md"))
    p.add_argument("--calibration-dir", type=Path, default=Path("docs/results/calibration"),
                   help="experiments.calibrate's reports (<expert>.json)")
    return p.parse_args(argv)


if __name__ == "__main__":
    print(main(parse_args()))
