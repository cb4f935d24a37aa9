#!/usr/bin/env bash
# GPU machine: training runs of the reacher trainers, side by side on one card, in one `run` call (ship
# the trainers with `carry: [".gpu-train"]`, packed by build.sh):
#   TRAIN_BUDGET=560 bash .gpu-train/train.sh .gpu-train/RUNS.tsv
# RUNS.tsv: one run per line, tab-separated: name, the size JSON (`--tiny` of train-tiny, `--spec`
# of train-fastwam and train-motus), `--train` JSON (without `steps`), extra arguments (e.g.
# `--stage 4 --init models/tiny`, or `-`), and optionally the trainer (`train-tiny`, the default,
# `train-fastwam` or `train-motus`); `#` lines are comments; TRAIN_ONLY="NAME ..." keeps only the
# named runs. The runs share the card, which costs each of them (runs 24 and 25: time-sliced
# contexts):
#   0. on CUDA (unless TRAIN_EAGER=1), a check of the captured training step per trainer: a
#      12-step run of a 4-layer model eagerly (TRAIN_EAGER=1) and one replaying the captured
#      step, from the same seed, whose weights must agree (same_weights.py); a trainer that
#      fails it runs its lines eagerly;
#   1. a 20-step smoke run of every recipe, all at once, measures each one's seconds per step
#      with the others beside it (the steps as the run takes them: captured unless eager);
#   2. every run then takes the steps that fit what is left of the budget (a multiple of 25,
#      at most the recipe's own `max_steps` field if the TSV's JSON has one — a field of this
#      script, removed before the JSON reaches train-tiny); the step count actually run lands in
#      its train.json, and max_seconds stops it (the report says so) if the estimate was wrong.
# TRAIN_MPS=1 runs them through an MPS server (one shared context: the kernels of the runs overlap
# on the card instead of time-slicing it; a probe falls back to time-slicing if the server does not
# serve).
# TRAIN_BESIDE="COMMAND" runs COMMAND (e.g. a `wamachine eval --device cuda` of the previous
# stage's weights) beside the training runs, after the MPS server is up; its output goes to
# $OUT/beside.log, and the script waits for it before packing (bound it with `timeout`).
# TRAIN_BIN / TRAIN_DEVICE point it at another folder of the trainers / device (a dry run on the CPU).
# Output: $OUT/train-log.txt and $OUT/models.tar.part-* holding NAME/{weights.safetensors,config.json,
# train.json}, NAME.log and NAME-smoke.log of every run.
# Stage 4 of the shipped model was made by this script's one-run predecessor (an H100,
# 2026-12-13, 0.147 s per step at batch 128).
set -uo pipefail
OUT="${OUT:-/tmp/wam-out}"; mkdir -p "$OUT"
exec > >(tee -a "$OUT/train-log.txt") 2>&1
here="$(cd "$(dirname "$0")" && pwd)"; cd "$here/.."
T0=$(date +%s); BUDGET="${TRAIN_BUDGET:-560}"; RUNS="${1:?usage: train.sh RUNS.tsv}"
bash "$here/unpack.sh"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv
echo "git: $(git rev-parse --short HEAD 2>/dev/null || echo none); date: $(date -u +%FT%TZ)"
BIN="${TRAIN_BIN:-/tmp/gpu-bin}"; DEVICE="${TRAIN_DEVICE:-cuda}"
if [ "${TRAIN_MPS:-0}" = 1 ]; then
  export CUDA_MPS_PIPE_DIRECTORY=/tmp/mps-pipe CUDA_MPS_LOG_DIRECTORY=/tmp/mps-log
  mkdir -p "$CUDA_MPS_PIPE_DIRECTORY" "$CUDA_MPS_LOG_DIRECTORY"
  if nvidia-cuda-mps-control -d && python3 -c "import ctypes; c = ctypes.CDLL('libcuda.so.1'); d, x = ctypes.c_int(), ctypes.c_void_p()
assert c.cuInit(0) == 0 and c.cuDeviceGet(ctypes.byref(d), 0) == 0 and c.cuDevicePrimaryCtxRetain(ctypes.byref(x), d) == 0 and c.cuCtxSetCurrent(x) == 0"; then
    trap 'echo quit | nvidia-cuda-mps-control' EXIT
    echo "== MPS server on: the runs share one context"
  else
    echo quit | nvidia-cuda-mps-control 2>/dev/null; unset CUDA_MPS_PIPE_DIRECTORY CUDA_MPS_LOG_DIRECTORY
    echo "== no MPS server (see above): the runs time-slice the card"; cat /tmp/mps-log/control.log 2>/dev/null | tail -5
  fi
fi
# merge JSON_A JSON_B: B's fields over A's, without the script's own max_steps
merge() { python3 -c "import json,sys; a=json.loads(sys.argv[1]); a.update(json.loads(sys.argv[2])); a.pop('max_steps',None); print(json.dumps(a))" "$1" "$2"; }
names=(); sizes=(); trains=(); extras=(); bins=(); smokes=()
while IFS=$'\t' read -r name size train extra bin; do
  [[ -z "$name" || "$name" == \#* ]] && continue
  [[ -n "${TRAIN_ONLY:-}" && " $TRAIN_ONLY " != *" $name "* ]] && continue
  names+=("$name"); trains+=("$train"); [ "$extra" = "-" ] && extra=""; extras+=("$extra")
  bin="${bin:-train-tiny}"; bins+=("$BIN/$bin")
  if [ "$bin" = train-tiny ]; then sizes+=("--tiny $size"); else sizes+=("--spec $size"); fi
done < "$RUNS"
echo "== ${#names[@]} runs: ${names[*]}"
beside=""
if [ -n "${TRAIN_BESIDE:-}" ]; then
  bash -c "$TRAIN_BESIDE" > "$OUT/beside.log" 2>&1 &
  beside=$!; echo "== beside the runs: $TRAIN_BESIDE"
fi
# 0. the captured step against the eager one, per trainer of the runs
declare -A EAGER=()
if [ "$DEVICE" = cuda ] && [ "${TRAIN_EAGER:-0}" != 1 ]; then
  checks=()
  for b in $(printf '%s\n' "${bins[@]}" | sort -u); do
    t=$(basename "$b")
    if [ "$t" = train-tiny ]; then size=(--tiny '{"num_blocks":4}'); else size=(--spec '{"num_layers":4}'); fi
    small='{"steps":12,"batch":16,"episodes":100,"log_every":4,"warmup":2}'
    TRAIN_EAGER=1 "$b" --out "/tmp/check-$t-eager" --device cuda "${size[@]}" --train "$small" > "$OUT/check-$t-eager.log" 2>&1 &
    checks+=("$!")
    "$b" --out "/tmp/check-$t-graph" --device cuda "${size[@]}" --train "$small" > "$OUT/check-$t-graph.log" 2>&1 &
    checks+=("$!")
  done
  wait "${checks[@]}"
  for b in $(printf '%s\n' "${bins[@]}" | sort -u); do
    t=$(basename "$b")
    grep -h "CUDA graph" "$OUT/check-$t-graph.log" | sed "s/^/== $t: /"
    if r=$(python3 "$here/same_weights.py" "/tmp/check-$t-eager/weights.safetensors" "/tmp/check-$t-graph/weights.safetensors" 1e-2 2>&1) \
       && grep -q "replay one CUDA graph" "$OUT/check-$t-graph.log"; then
      echo "== $t: captured step checked against the eager one: $r"
    else
      EAGER[$t]=1; echo "== $t: runs eagerly (the captured step did not check out: $r)"
    fi
  done
fi
run_env() { [ -n "${EAGER[$(basename "$1")]:-}" ] && echo TRAIN_EAGER=1 || echo TRAIN_EAGER=${TRAIN_EAGER:-0}; }
for i in "${!names[@]}"; do
  # shellcheck disable=SC2086
  env "$(run_env "${bins[$i]}")" "${bins[$i]}" --out "/tmp/smoke-${names[$i]}" --device "$DEVICE" ${extras[$i]} ${sizes[$i]%% *} "${sizes[$i]#* }" \
    --train "$(merge "${trains[$i]}" '{"steps":20,"log_every":10,"episodes":3000,"warmup":10}')" \
    > "$OUT/${names[$i]}-smoke.log" 2>&1 &
  smokes+=("$!")
done
wait "${smokes[@]}"   # not a bare `wait`: that would also wait for the log's tee
left=$(( BUDGET - ($(date +%s) - T0) ))
pids=()
for i in "${!names[@]}"; do
  n="${names[$i]}"
  read -r steps max_s per_step < <(python3 - "/tmp/smoke-$n/train.json" "$left" "${trains[$i]}" <<'PY'
import json, sys
curve = json.load(open(sys.argv[1]))[-1]["curve"]
per_step = (curve[-1]["seconds"] - curve[-2]["seconds"]) / (curve[-1]["step"] - curve[-2]["step"])
left, cap = float(sys.argv[2]), json.loads(sys.argv[3]).get("max_steps", 10**9)
usable = left - 40                  # demonstrations of the recipe's episodes, loading, saving
steps = min(cap, int(usable / (per_step * 1.25)) // 25 * 25)
print(max(steps, 25), int(left - 15), f"{per_step:.3f}")
PY
) || { echo "== $n: smoke run failed (see $n-smoke.log)"; tail -5 "$OUT/$n-smoke.log"; continue; }
  echo "== $n: ${per_step} s per step beside the others; ${left} s left -> ${steps} steps (max_seconds ${max_s})"
  # shellcheck disable=SC2086
  env "$(run_env "${bins[$i]}")" "${bins[$i]}" --out "$OUT/$n" --device "$DEVICE" ${extras[$i]} ${sizes[$i]%% *} "${sizes[$i]#* }" \
    --train "$(merge "${trains[$i]}" "{\"steps\":$steps,\"max_seconds\":$max_s}")" > "$OUT/$n.log" 2>&1 &
  pids+=("$!:$n")
done
for p in "${pids[@]}"; do
  wait "${p%%:*}"; echo "== ${p#*:}: rc=$?; $(tail -1 "$OUT/${p#*:}.log")"
done
if [ -n "$beside" ]; then wait "$beside"; echo "== beside: rc=$?; $(tail -1 "$OUT/beside.log")"; fi
# a call returns at most 8 files of at most 16 MiB: everything but this log goes back as one tar
# in 15 MiB pieces (cat models.tar.part-* | tar -x)
(cd "$OUT" && tar -cf - --exclude=train-log.txt --exclude='models.tar.part-*' -- * | split -b 15M - models.tar.part- \
  && find . -mindepth 1 -maxdepth 1 ! -name train-log.txt ! -name 'models.tar.part-*' -exec rm -rf {} + && ls -l)
echo "==== train.sh in $(( $(date +%s) - T0 )) s"
