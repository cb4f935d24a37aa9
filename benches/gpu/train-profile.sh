#!/usr/bin/env bash
# GPU machine: where a training step's time goes, each trainer alone on the card (ship
# `carry: [".gpu-train"]`, packed by build.sh):
#   bash .gpu-train/train-profile.sh
# 1. TRAIN_PROFILE runs of 11 steps (the medians of steps 2..11, each phase waited for on the
#    device): the Cosmos reacher at 28 blocks and batch 64 / 256 / 1024 and at 8 blocks and
#    batch 256 (how the step scales with batch and depth), the Fast-WAM-IDM and Motus reachers
#    at 30 layers and batch 256;
# 2. a CUPTI kernel trace (libkernelprof.so) of 6 steps of the 28-block Cosmos and the Fast-WAM
#    reachers at batch 256, summarised by kprof.py: GPU busy against wall time, the kernels by
#    GPU time.
# Output: $OUT/train-profile.txt (this log) and profile.tar.part-* (cat | tar -x) holding NAME.log
# of every run and kprof-NAME.txt / kprof-NAME.csv.gz of every trace.
set -uo pipefail
OUT="${OUT:-/tmp/wam-out}"; mkdir -p "$OUT"
exec > >(tee -a "$OUT/train-profile.txt") 2>&1
here="$(cd "$(dirname "$0")" && pwd)"; BIN=/tmp/gpu-bin; T0=$(date +%s)
bash "$here/unpack.sh"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader
echo "date: $(date -u +%FT%TZ)"
steps='"steps":11,"log_every":10,"warmup":5,"episodes":300'
# run NAME TRAINER SIZE_FLAG SIZE_JSON BATCH [env...]: one TRAIN_PROFILE run; prints its medians
run() {
  local name=$1 bin=$2 flag=$3 size=$4 batch=$5; shift 5
  env TRAIN_PROFILE=1 "$@" timeout 150 "$BIN/$bin" --out "/tmp/p-$name" --device cuda "$flag" "$size" \
    --train "{$steps,\"batch\":$batch}" > "$OUT/$name.log" 2>&1
  echo "== $name (batch $batch): rc=$? $(grep -m1 -o '^train-[a-z]*: [0-9]* parameters' "$OUT/$name.log")"
  grep 'median' "$OUT/$name.log" | tail -1
  grep -m1 'profile: step 0' "$OUT/$name.log"
}
run cosmos-L28-b64 train-tiny --tiny '{"num_blocks":28}' 64
run cosmos-L28-b256 train-tiny --tiny '{"num_blocks":28}' 256
run cosmos-L28-b1024 train-tiny --tiny '{"num_blocks":28}' 1024
run cosmos-L8-b256 train-tiny --tiny '{"num_blocks":8}' 256
run fastwam-L30-b256 train-fastwam --spec '{}' 256
run motus-L30-b256 train-motus --spec '{}' 256
for spec in "cosmos-L28 train-tiny --tiny {\"num_blocks\":28}" "fastwam-L30 train-fastwam --spec {}"; do
  read -r name bin flag size <<< "$spec"
  steps='"steps":6,"log_every":3,"warmup":2,"episodes":300'
  run "trace-$name" "$bin" "$flag" "$size" 256 CUDA_INJECTION64_PATH="$BIN/libkernelprof.so" KPROF_OUT="$OUT/kprof-$name.csv"
  python3 "$here/kprof.py" "$OUT/kprof-$name.csv" --top 40 > "$OUT/kprof-$name.txt" 2>&1
  head -70 "$OUT/kprof-$name.txt"; gzip -f "$OUT/kprof-$name.csv"
done
(cd "$OUT" && tar -cf - --exclude=train-profile.txt -- *.log kprof-* | split -b 15M - profile.tar.part- \
  && rm -f -- *.log kprof-* && ls -l)
echo "==== train-profile.sh in $(( $(date +%s) - T0 )) s"
