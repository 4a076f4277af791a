#!/usr/bin/env bash
# The gating run (issue 13) with the experts now in weights/, as one resumable script:
#   bash docs/results/gating/run.sh          # from the repository root; logs to runs/gating_chain/log.txt
#   bash docs/results/gating/run.sh gate     # only step 1 (the flights and weights/gate.json)
#   PARALLEL=3 bash docs/results/gating/run.sh   # three vehicles at once (default 2; lock-step: same rows)
# 1. the learned gate's flights (dual, the paper's gate, over validation cities: docs/model_card_preamble.md) and
#    weights/gate.json trained on them, so the learned gate is fitted to the experts it gates;
# 2. the gating suite (experiments/suites/gating.yaml) into runs/gating, with --resume: a killed run (or a new
#    session on the same machine) goes on where it stopped and never flies a trial twice.
# A flight set or the gate file is redone only when it is missing or cut short (no .done file beside it).
set -euo pipefail
PY=${PY:-.venv/bin/python}
OUT=runs/gating_chain
mkdir -p "$OUT"
LOG="$OUT/log.txt"

step() {  # step NAME DONE_FILE COMMAND...: run COMMAND unless DONE_FILE exists
  local name=$1 done=$2; shift 2
  if [ -e "$done" ]; then echo "$(date -u +%FT%TZ) skip $name (done)" | tee -a "$LOG"; return; fi
  echo "$(date -u +%FT%TZ) start $name: $*" | tee -a "$LOG"
  local t0=$SECONDS
  "$@" >> "$LOG" 2>&1
  touch "$done"
  echo "$(date -u +%FT%TZ) done $name in $((SECONDS - t0)) s" | tee -a "$LOG"
}

F=runs/gate_flights
C=(--models dual --trials 6 --scene-seeds 200000,299999 --time-limit-s 150 --parallel 2 --resume)
step "flights clear" "$F/clear.done" "$PY" -m experiments.trials "${C[@]}" --seed 101 --out "$F/clear"
step "flights night" "$F/night.done" "$PY" -m experiments.trials "${C[@]}" --seed 102 --weather night --out "$F/night"
step "flights twin" "$F/twin.done" "$PY" -m experiments.trials "${C[@]}" --seed 103 --twin-pad --out "$F/twin"
step "flights rain_wind" "$F/rain_wind.done" "$PY" -m experiments.trials "${C[@]}" --seed 104 --weather rain \
  --wind 6 --gust 1.5 --out "$F/rain_wind"
step "train_gate" "$OUT/gate.done" "$PY" -m experiments.train_gate --flights "$F/clear" "$F/night" "$F/twin" \
  "$F/rain_wind" --out weights/gate.json --min-p 0.3
[ "${1:-}" = gate ] && { echo "$(date -u +%FT%TZ) gate done" | tee -a "$LOG"; exit 0; }
step "gating suite" "$OUT/suite.done" "$PY" -m experiments.benchmark --suite experiments/suites/gating.yaml \
  --out runs/gating --parallel "${PARALLEL:-2}" --resume
