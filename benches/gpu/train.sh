#!/usr/bin/env bash
# GPU machine: one stage of the tiny model (`TrainConfig::shipped_stage(STAGE)`) in one
# `run` call (ship the binaries with `carry: [".gpu", ".gpu-train"]`):
#   STAGE=4 RECIPE_STEPS=2000 TRAIN_BUDGET=560 bash .gpu/train.sh
#   1. a 60-step smoke run of the stage's recipe measures the seconds per step on this card;
#   2. the stage runs from models/tiny with the recipe's steps, or fewer (a multiple of 500) when
#      they do not fit the budget — the step count actually run is printed and lands in
#      train.json; max_seconds stops it (and the report says so) if the estimate was wrong.
# Output: $OUT/stageK/{weights.safetensors,config.json,train.json} and $OUT/train-log.txt. Stage 4
# of the shipped model was made this way (an H100, 2026-12-13, 0.147 s per step at batch 128).
set -uo pipefail
OUT="${OUT:-/tmp/wam-out}"; mkdir -p "$OUT"
exec > >(tee -a "$OUT/train-log.txt") 2>&1
cd "$(dirname "$0")/.."
T0=$(date +%s); BUDGET="${TRAIN_BUDGET:-560}"; STAGE="${STAGE:-4}"; RECIPE_STEPS="${RECIPE_STEPS:-2000}"
bash .gpu/unpack.sh
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv
echo "git: $(git rev-parse --short HEAD 2>/dev/null || echo none); date: $(date -u +%FT%TZ)"
B=/tmp/gpu-bin/train-tiny
"$B" --stage "$STAGE" --init models/tiny --out /tmp/smoke --device cuda \
  --train '{"steps":60,"log_every":20,"episodes":3000,"warmup":10}' || { echo "smoke run failed"; exit 1; }
per_step=$(python3 -c "import json; c=json.load(open('/tmp/smoke/train.json'))[-1]['curve']; print((c[-1]['seconds']-c[-2]['seconds'])/(c[-1]['step']-c[-2]['step']))")
left=$(( BUDGET - ($(date +%s) - T0) ))
read -r steps max_s < <(python3 - "$per_step" "$left" "$RECIPE_STEPS" <<'PY'
import sys
per_step, left, recipe = float(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3])
usable = left - 60                 # 20,000 demonstration episodes (~15 s), loading, saving
steps = min(recipe, int(usable / (per_step * 1.1)) // 500 * 500)
print(max(steps, 500), int(left - 25))
PY
)
echo "== ${per_step} s per step; ${left} s left -> ${steps} steps (max_seconds ${max_s})"
"$B" --stage "$STAGE" --init models/tiny --out "$OUT/stage$STAGE" --device cuda \
  --train "{\"steps\":$steps,\"max_seconds\":$max_s}"
echo "==== train.sh rc=$? in $(( $(date +%s) - T0 )) s"
