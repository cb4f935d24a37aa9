#!/usr/bin/env bash
# GPU machine: the paper's comparison at full size with seeded random weights (timing only: the
# actions mean nothing, successes are not measured), every model in one `run` call:
#   bash .gpu/compare.sh [models...]          (default: cosmos fastwam motus)
# after `bash benches/gpu/build.sh` on the build machine, with `carry: [".gpu"]`.
# Per model: `wamachine bench --size full --device cuda --dtype bf16 --mode compare --replans 30
# --no-compare`: native, stateful (the paper's acceptance rates forced, as run.sh's bench_<m>),
# rti_dp, rtc, vla_cache and bac on the same synthetic episode, the same noise, the same DiT
# clock (CUDA events). RTC's VJP time is in the text output's `costs` line and the JSON's records
# (`vjp_ms`); it is outside the DiT clock. Results: $OUT/compare_<m>.{txt,json,svg},
# $OUT/compare_<m>-gpu.json, $OUT/log.txt.
set -uo pipefail
OUT="${OUT:-/tmp/wam-out}"; mkdir -p "$OUT"
exec > >(tee -a "$OUT/log.txt") 2>&1
cd "$(dirname "$0")/.."
bash .gpu/unpack.sh
BIN=/tmp/gpu-bin
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv
cat .gpu/BUILD_INFO 2>/dev/null | head -1
CUDNN_LIB="${CUDNN_LIB:-$(ls -d /opt/torch/.venv/lib/python3*/site-packages/nvidia/cudnn/lib 2>/dev/null | head -1)}"
[ -n "$CUDNN_LIB" ] && export LD_LIBRARY_PATH="$CUDNN_LIB${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
declare -A FORCE=( [cosmos]="--set or.force=rate:0.838 --set rr.force=rate:0.816"
                   [fastwam]="--set or.force=rate:0.835 --set rr.force=rate:0.792"
                   [motus]="--set or.force=rate:0.543 --set rr.force=rate:0.493" )
rc_all=0
for m in ${@:-cosmos fastwam motus}; do
  t0=$(date +%s); echo "== compare $m ($(date -u +%T))"
  timeout 190 "$BIN/wamachine" bench --model "$m" --size full --device cuda --dtype bf16 --mode compare \
    --replans 30 --no-compare ${FORCE[$m]} --json "$OUT/compare_$m.json" --gpu-json "$OUT/compare_$m-gpu.json" \
    --plot "$OUT/compare_$m.svg" > "$OUT/compare_$m.txt" 2>&1
  rc=$?; rc_all=$(( rc_all + rc ))
  cat "$OUT/compare_$m.txt"
  echo "== compare $m: rc=$rc, $(( $(date +%s) - t0 )) s"
done
exit $rc_all
