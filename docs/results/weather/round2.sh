#!/usr/bin/env bash
# The experts' second night/rain/glare round, with partly covered pads (docs/model_card_preamble.md, "round 2"), as one resumable script:
#   bash docs/results/weather/round2.sh            # from the repository root; logs to runs/weather_round2/log.txt
#   bash docs/results/weather/round2.sh sets       # only the datasets (rendering: about 1 core for 15-30 min)
# Each step is skipped when its output is complete (a .done file beside it); a killed training step goes on from
# its own checkpoint (--resume). Round 1's files (session 12) were lost with that session's machine, so the chain
# starts again from the shipped weights:
#   near: one weather epoch (night, rain, glare) -> mine both pools with it -> one epoch with the mined frames
#         (round 1's near expert fired on 12 of 100 decoy roofs: its epoch lacked the mined negatives);
#   far:  one weather epoch (round 1 met the criterion for far), glare added;
#   both: pads partly covered by parked vehicles and equipment (make_dataset --occlusion) in every epoch.
# Then every candidate and the shipped files on the same test frames (clear mix and each weather), and
# compare.py prints the criterion set before round 1: in-regime mAP50 on the clear test set within 0.02 of the
# shipped file, decoy false positives at most 2 per 100. Nothing here touches weights/.
set -euo pipefail
PY=${PY:-.venv/bin/python}
OUT=runs/weather_round2
mkdir -p "$OUT" data ckpt
LOG="$OUT/log.txt"

step() {  # step NAME OUTPUT COMMAND...: run COMMAND unless OUTPUT.done exists
  local name=$1 out=$2; shift 2
  if [ -e "$out.done" ]; then echo "$(date -u +%FT%TZ) skip $name (done)" | tee -a "$LOG"; return; fi
  echo "$(date -u +%FT%TZ) start $name: $*" | tee -a "$LOG"
  local t0=$SECONDS
  "$@" >> "$LOG" 2>&1
  mkdir -p "$(dirname "$out")" && touch "$out.done"
  echo "$(date -u +%FT%TZ) done $name in $((SECONDS - t0)) s" | tee -a "$LOG"
}

dataset() {  # dataset NAME ARGS...: a make_dataset run into data/NAME, from scratch if it was cut short
  local name=$1; shift
  [ -e "data/$name.done" ] || rm -rf "data/$name"
  step "$name" "data/$name" "$PY" -m experiments.make_dataset --out "data/$name" "$@"
}

mine() {  # mine NAME WEIGHTS POOL: the pool's frames WEIGHTS fires on, into data/NAME
  local name=$1 weights=$2 pool=$3
  [ -e "data/$name.done" ] || rm -rf "data/$name"
  step "$name" "data/$name" "$PY" -m experiments.mine_negatives --weights "$weights" --pool "$pool" \
    --out "data/$name" --min-score 0.1
}

train() {  # train OUT ARGS...: a train_expert run to OUT, resumed from OUT.ckpt when it was cut short
  local out=$1; shift
  local resume=(); [ -e "$out.ckpt" ] && resume=(--resume)
  step "$(basename "$out")" "$out" "$PY" -m experiments.train_expert "$@" --out "$out" "${resume[@]}"
}

# the shipped chain's sets (the pipeline's commands, experiments/training/pipeline.py)
dataset near_train --regime near --n 3000 --split train
dataset near_val   --regime near --n 300 --split val
dataset near_hard  --regime near --n 1500 --negative-fraction 1 --decoy-share 0.9 --first-scene-seed 170000
dataset near_pool  --regime near --n 4000 --negative-fraction 1 --decoy-share 0.9 --first-scene-seed 171000
dataset near_pool2 --regime near --n 4000 --negative-fraction 1 --decoy-share 0.9 --first-scene-seed 172000
dataset far_train  --regime far --n 3000 --split train
dataset far_val    --regime far --n 300 --split val
dataset far_hard   --regime far --n 1500 --negative-fraction 1 --decoy-share 0.9 --first-scene-seed 120000 --altitude-m 10,130
dataset far_high   --regime far --n 1500 --first-scene-seed 123000 --altitude-m 90,135
# the weather sets: drawn around the benchmark's presets, from training cities no other set uses
dataset near_weather --regime near --n 1500 --first-scene-seed 173000 --weathers night,rain
dataset near_glare   --regime near --n 750 --first-scene-seed 175000 --weathers glare
dataset far_weather  --regime far --n 1500 --first-scene-seed 125000 --weathers night,rain
dataset far_glare    --regime far --n 750 --first-scene-seed 127000 --weathers glare
# pads partly covered by parked vehicles and equipment (the benchmark's occlusion: 1 of 10 landed, every failure a
# detector miss), around its 10-30 % share
dataset near_occluded --regime near --n 750 --first-scene-seed 176000 --occlusion 0.05,0.4
dataset far_occluded  --regime far --n 750 --first-scene-seed 128000 --occlusion 0.05,0.4

[ "${1:-}" = sets ] && { echo "$(date -u +%FT%TZ) sets done" | tee -a "$LOG"; exit 0; }

W=(--val-n 100 --lr 0.001 --warmup-iters 50 --threads 2 --epochs 1)
train ckpt/near_w1.pt --expert near --data data/near_train data/near_hard data/near_weather data/near_weather \
  data/near_glare data/near_occluded --val data/near_val "${W[@]}" --crop 512 --init weights/near.pt
mine near_w1_mined_a ckpt/near_w1.pt data/near_pool
mine near_w1_mined_b ckpt/near_w1.pt data/near_pool2
M=(data/near_w1_mined_a data/near_w1_mined_b)
train ckpt/near_w2.pt --expert near --data data/near_train data/near_hard "${M[@]}" "${M[@]}" data/near_weather \
  data/near_glare data/near_occluded --val data/near_val "${W[@]}" --crop 512 --init ckpt/near_w1.pt
train ckpt/far_w2.pt --expert far --data data/far_train data/far_hard data/far_high data/far_weather \
  data/far_weather data/far_glare data/far_occluded --val data/far_val "${W[@]}" --crop 384 --init weights/far.pt

# the same test frames for the shipped files and the candidates
evaluate() {  # evaluate EXPERT WEIGHTS TAG
  local e=$1 w=$2 tag=$3
  step "eval $tag clear" "$OUT/$tag/clear" "$PY" -m experiments.eval_detector --expert "$e" --weights "$w" \
    --out "$OUT/$tag/clear" --n-per-band 60 --n-negative 100
  for weather in night rain glare; do
    step "eval $tag $weather" "$OUT/$tag/$weather" "$PY" -m experiments.eval_detector --expert "$e" --weights "$w" \
      --out "$OUT/$tag/$weather" --n-per-band 20 --n-negative 20 --weathers "$weather"
  done
  step "eval $tag occluded" "$OUT/$tag/occluded" "$PY" -m experiments.eval_detector --expert "$e" --weights "$w" \
    --out "$OUT/$tag/occluded" --n-per-band 20 --n-negative 20 --occlusion 0.1,0.3
}
evaluate near weights/near.pt near_shipped
evaluate near ckpt/near_w1.pt near_w1
evaluate near ckpt/near_w2.pt near_w2
evaluate far weights/far.pt far_shipped
evaluate far ckpt/far_w2.pt far_w2
"$PY" docs/results/weather/compare.py "$OUT" | tee -a "$LOG"

# Round 2b (session 15): near_w2 and far_w2 met the clear-mAP50 half of the criterion but fired on 6 and 3 of 100
# decoy roofs (at most 2 allowed): one more mining round each, with the candidate itself, as the shipped chain did
# until its false positives were 0 (far's pool is the shipped chain's: pad-free, 3-130 m).
dataset far_pool --regime far --n 4000 --negative-fraction 1 --decoy-share 0.9 --first-scene-seed 122000 \
  --altitude-m 3,130
mine near_w2_mined_a ckpt/near_w2.pt data/near_pool
mine near_w2_mined_b ckpt/near_w2.pt data/near_pool2
mine far_w2_mined ckpt/far_w2.pt data/far_pool
M2=(data/near_w2_mined_a data/near_w2_mined_b)
train ckpt/near_w3.pt --expert near --data data/near_train data/near_hard "${M[@]}" "${M2[@]}" "${M2[@]}" \
  data/near_weather data/near_glare data/near_occluded --val data/near_val "${W[@]}" --crop 512 --init ckpt/near_w2.pt
train ckpt/far_w3.pt --expert far --data data/far_train data/far_hard data/far_high data/far_w2_mined \
  data/far_w2_mined data/far_weather data/far_weather data/far_glare data/far_occluded --val data/far_val "${W[@]}" \
  --crop 384 --init ckpt/far_w2.pt
evaluate near ckpt/near_w3.pt near_w3
evaluate far ckpt/far_w3.pt far_w3
"$PY" docs/results/weather/compare.py "$OUT" | tee -a "$LOG"
