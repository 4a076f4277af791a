#!/usr/bin/env bash
# Ship round 2's candidates once compare.py says they meet the criterion (README.md here):
#   bash docs/results/weather/ship.sh NEAR FAR     # each a candidate .pt (e.g. ckpt/near_w2.pt) or "shipped"
# The shipped chain's last steps (experiments/training/pipeline.py) on the chosen files: calibrate the changed
# experts on validation frames into weights/, export their ONNX files (the experts' default backend refuses a
# stale one by its sha256), evaluate both on the test frames into docs/results/detectors/, and write the model card.
# Everything flown with the old files (paper10, paper100, the benchmark) stays as published until flown again.
set -euo pipefail
PY=${PY:-.venv/bin/python}
near=${1:?usage: ship.sh NEAR FAR (each a candidate .pt or shipped)}
far=${2:?usage: ship.sh NEAR FAR (each a candidate .pt or shipped)}
OUT=runs/weather_round2/ship
# the pipeline's own sizes (experiments/training/pipeline.py FULL), so a shipped round is evaluated as the chain is
read -r fit held band neg < <("$PY" -c "from experiments.training.pipeline import FULL; print(*FULL.calib, *FULL.eval)")
rm -rf "$OUT" && mkdir -p "$OUT"
changed=()
for e in near far; do
  src=${!e}
  [ "$src" = shipped ] && continue
  [ -f "$src" ] || { echo "ship.sh: $e: $src: no such file" >&2; exit 2; }
  cp "$src" "$OUT/$e.pt" && changed+=("$e")
done
[ ${#changed[@]} -gt 0 ] || { echo "ship.sh: both experts 'shipped': nothing to do" >&2; exit 2; }
which=${changed[0]}; [ ${#changed[@]} -eq 2 ] && which=both
"$PY" -m experiments.calibrate --expert "$which" --weights-dir "$OUT" --backend torch --write-to weights \
  --n-fit "$fit" --n-held "$held" --out docs/results/calibration
for e in "${changed[@]}"; do
  "$PY" -m experiments.export --expert "$e" --weights "weights/$e.pt" --out "weights/$e.onnx"
done
for e in far near; do
  "$PY" -m experiments.eval_detector --expert "$e" --weights "weights/$e.pt" --out "docs/results/detectors/$e" \
    --n-per-band "$band" --n-negative "$neg"
done
"$PY" -m experiments.model_card --weights-dir weights --metrics-dir docs/results/detectors \
  --calibration-dir docs/results/calibration
