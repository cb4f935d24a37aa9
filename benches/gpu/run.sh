#!/usr/bin/env bash
# GPU machine: the whole GPU table in one `run` call (ship `.gpu/` with `carry: [".gpu"]`):
#   RUN_BUDGET=570 bash .gpu/run.sh [sections...]
# Sections (default: all, in this order):
#   kernels        fused kernels vs their CPU references (gpu_profile kernels); a kernel family
#                  whose check fails stays off (WAMACHINE_FUSED) in every later section
#   gemm           the DiTs' bf16 GEMM shapes as the models run them and in alternative forms
#                  (gpu_profile gemm: swapped operands, padded M, fused q/k/v)
#   guard          accuracy guard: bf16 GPU vs f32 CPU on the small golden configs
#   o2a            O2A breakdown: VAE encode/decode per model, Motus's Qwen3-VL pass (full size)
#   bench_<m>      wamachine bench --size full --device cuda --dtype bf16 --mode ablation
#                  --replans 50, acceptance FORCED to the paper's rates (or.force / rr.force)
#   stateful_<m>   --mode stateful (native + stateful) --replans 50, acceptance FORCED (the
#                  short form of bench_<m> when device time is scarce)
#   natural_<m>    the same, --mode stateful, gates NATURAL (seeded random weights' own rates)
#   nocache_<m>    --mode native --replans 10 with candle's small-upload cache off
#   eager_<m>      --mode native --replans 20 --no-cuda-graphs (block segments eager: the
#                  CUDA-graph A/B; every model replays its segments as CUDA graphs by default)
#   nolt_<m>       --mode native --replans 20 with the cuBLASLt GEMMs off (WAMACHINE_FUSED without
#                  lt_gemm): the A/B of the epilogue-fused, candidate-timed GEMMs
#   concurrent_<m> --mode stateful, forced rates, prefix on the episode worker thread (its own
#                  per-thread CUDA stream) while the simulated execution (100 ms per chunk) runs
#   base_<m>       --mode native --replans 20 with .gpu/wamachine-base, an earlier commit's build
#                  (benches/gpu/pack-base.sh): the same-call A/B of the changes since
#   basestate_<m>  --mode stateful --replans 20, forced rates, with .gpu/wamachine-base; and
#   ab_<m>         the same with this build: the native and stateful A/B pair
#   kprof_<m>      CUPTI kernel trace (libkernelprof.so) of --mode stateful --replans 12, forced
#                  rates, with the DiT span marker kernels (WAMACHINE_SPAN_MARKERS=1): per-kernel
#                  GPU time, GPU busy vs idle, kernel vs idle time inside the DiT spans (kprof.py)
#   serve_<m>      wamachine serve --size full --device cuda --dtype bf16, native then stateful
#                  (forced rates), each against `wamachine act`, a simulated robot executing
#                  every chunk at the task's control rate (20 Hz: Cosmos 16 actions = 800 ms,
#                  Fast-WAM 10 = 500 ms, Motus 16 = 800 ms) for 30 requests: O2A p50/p95 per
#                  mode and how often the prefix finished before the next observation
#   vae            gpu_profile vae: the VAE guard (cuDNN convolutions, channel norms vs the f32 CPU
#                  and the golden rows; needs tests/golden/vae21, vae22) and encode/decode times at
#                  the models' shapes, fused paths on and off
#   kprof_vae      CUPTI kernel trace of gpu_profile vae_timing, fused paths only (3 reps per row):
#                  per-kernel GPU time of the VAEs (kprof.py)
#   vae_base       gpu_profile o2a with .gpu/gpu_profile-base (an earlier build): its VAE times
#   vae_official   the official Wan VAE code (benches/gpu/vae_official.py with .gpu/official/, random
#                  init, autocast bf16) at the same shapes, in PyTorch on this card
#   profile        gpu_profile profile (op profile, same-card baseline)
# Every bench runs with the driver-call interposer preloaded (host<->device copy counts; a run
# that fails with it is repeated without). A section is skipped when its estimate no longer
# fits RUN_BUDGET seconds; skipped sections are listed last (run them in a second call).
# Results go to /tmp/wam-res and are tarred into $OUT/results.tgz after every section.
set -uo pipefail
OUT="${OUT:-/tmp/wam-out}"; mkdir -p "$OUT"
RES=/tmp/wam-res; mkdir -p "$RES"
exec > >(tee -a "$OUT/log.txt") 2>&1
cd "$(dirname "$0")/.."
T0=$(date +%s); BUDGET="${RUN_BUDGET:-570}"
bash .gpu/unpack.sh
BIN=/tmp/gpu-bin; PRE="$BIN/libcopycount.so"
nvidia-smi --query-gpu=name,driver_version,memory.total,clocks.sm,clocks.max.sm,temperature.gpu,power.draw,power.limit --format=csv | tee "$RES/card.txt"
echo "git: $(git rev-parse --short HEAD 2>/dev/null || echo none) (+ uncommitted working tree); date: $(date -u +%FT%TZ)" | tee -a "$RES/card.txt"
cat .gpu/BUILD_INFO 2>/dev/null | tee -a "$RES/card.txt"
# cuDNN (libcudnn.so.9, the VAE convolutions): CUDNN_LIB, else the copy inside PyTorch's venv
TORCH_PY=/opt/torch/.venv/bin/python
CUDNN_LIB="${CUDNN_LIB:-$(ls -d /opt/torch/.venv/lib/python3*/site-packages/nvidia/cudnn/lib 2>/dev/null | head -1)}"
[ -n "$CUDNN_LIB" ] && export LD_LIBRARY_PATH="$CUDNN_LIB${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
echo "cuDNN: ${CUDNN_LIB:-not found}" | tee -a "$RES/card.txt"
declare -A FORCE=( [cosmos]="--set or.force=rate:0.838 --set rr.force=rate:0.816"
                   [fastwam]="--set or.force=rate:0.835 --set rr.force=rate:0.792"
                   [motus]="--set or.force=rate:0.543 --set rr.force=rate:0.493" )
declare -A EST=( [kernels]=45 [gemm]=25 [guard]=40 [o2a]=60 [profile]=60
                 [concurrent_cosmos]=40 [concurrent_fastwam]=60 [concurrent_motus]=70
                 [eager_cosmos]=20 [eager_fastwam]=35 [eager_motus]=35
                 [bench_cosmos]=80 [bench_fastwam]=150 [bench_motus]=160
                 [stateful_cosmos]=30 [stateful_fastwam]=55 [stateful_motus]=55
                 [natural_cosmos]=30 [natural_fastwam]=60 [natural_motus]=60
                 [nolt_cosmos]=25 [nolt_fastwam]=35 [nolt_motus]=35
                 [kprof_cosmos]=40 [kprof_fastwam]=50 [kprof_motus]=50
                 [nocache_cosmos]=20 [nocache_fastwam]=25 [nocache_motus]=25
                 [base_cosmos]=20 [base_fastwam]=30 [base_motus]=35
                 [basestate_cosmos]=30 [basestate_fastwam]=40 [basestate_motus]=45
                 [ab_cosmos]=60 [ab_fastwam]=70 [ab_motus]=90
                 [serve_cosmos]=150 [serve_fastwam]=150 [serve_motus]=170
                 [vae]=120 [vae_base]=90 [vae_official]=120 [kprof_vae]=90 )
declare -A EXEC_MS=( [cosmos]=800 [fastwam]=500 [motus]=800 )
serve() { # model, mode, extra serve args...: a server on port 8600 and the simulated robot against it
  local m=$1 mode=$2; shift 2
  local name="serve_${m}_$mode"
  "$BIN/wamachine" serve --model "$m" --size full --device cuda --dtype bf16 --mode "$mode" --port 8600 "$@" \
    > "$RES/$name-server.txt" 2>&1 &
  local pid=$!
  local get='import sys, urllib.request as u; sys.stdout.write(u.build_opener(u.ProxyHandler({})).open("http://127.0.0.1:8600" + sys.argv[1], timeout=2).read().decode())'
  for _ in $(seq 1 240); do python3 -c "$get" /healthz > /dev/null 2>&1 && break; kill -0 $pid 2>/dev/null || break; sleep 0.5; done
  timeout 200 "$BIN/wamachine" act --connect ws://127.0.0.1:8600 --requests 30 --exec-ms "${EXEC_MS[$m]}" \
    --prompt "put the bowl on the plate" --json "$RES/$name.json" > "$RES/$name.txt" 2>&1
  local rc=$?
  python3 -c "$get" /metrics > "$RES/$name-metrics.txt" 2>&1
  kill $pid; wait $pid 2>/dev/null
  cat "$RES/$name.txt"; tail -4 "$RES/$name-server.txt"
  return $rc
}
all="kernels gemm guard bench_cosmos bench_fastwam bench_motus eager_fastwam eager_motus concurrent_cosmos concurrent_fastwam natural_cosmos natural_fastwam natural_motus o2a nocache_cosmos nocache_fastwam nocache_motus profile"
sections="${*:-$all}"
skipped=""
bench() { # name, args...  (interposer preloaded; repeated without it on failure; $WAM: the binary)
  local name=$1; shift
  local wam="${WAM:-$BIN/wamachine}"
  LD_PRELOAD="$PRE" timeout 280 "$wam" bench --size full --device cuda --dtype bf16 "$@" \
    --json "$RES/$name.json" --gpu-json "$RES/$name-gpu.json" --plot "$RES/$name.svg" > "$RES/$name.txt" 2>&1
  local rc=$?
  if [ $rc -ne 0 ]; then
    echo "  $name failed with the interposer (rc=$rc): $(tail -3 "$RES/$name.txt")"; mv "$RES/$name.txt" "$RES/$name-preload-failed.txt"
    timeout 280 "$wam" bench --size full --device cuda --dtype bf16 "$@" \
      --json "$RES/$name.json" --gpu-json "$RES/$name-gpu.json" --plot "$RES/$name.svg" > "$RES/$name.txt" 2>&1
    rc=$?
  fi
  cat "$RES/$name.txt"
  return $rc
}
for s in $sections; do
  left=$(( BUDGET - ($(date +%s) - T0) ))
  if [ "${EST[$s]:-60}" -gt "$left" ]; then echo "== skip $s (estimate ${EST[$s]:-60} s > $left s left)"; skipped="$skipped $s"; continue; fi
  t0=$(date +%s); echo "== section $s ($(date -u +%T), $left s left)"
  case "$s" in
    kernels) timeout 120 "$BIN/gpu_profile" kernels --json "$RES/kernels.json" > "$RES/kernels.txt" 2>&1; rc=$?; tail -40 "$RES/kernels.txt"
      # the families the checks covered, less those that failed (set only when one failed)
      on=$(python3 -c "import json; j=json.load(open('$RES/kernels.json')); off=set(j['kernels_disabled']); on=sorted({k for c in j['kernels'] for k in c.get('kernels', [])} - off); print(','.join(on) if off else '')" 2>/dev/null)
      if [ -n "$on" ]; then
        export WAMACHINE_FUSED="$on"; echo "  a kernel check failed: later sections run with WAMACHINE_FUSED=$on"
      fi ;;
    gemm) timeout 90 "$BIN/gpu_profile" gemm --json "$RES/gemm.json" > "$RES/gemm.txt" 2>&1; rc=$?; cat "$RES/gemm.txt" ;;
    guard) timeout 150 "$BIN/gpu_profile" guard --json "$RES/guard.json" > "$RES/guard.txt" 2>&1; rc=$?; cat "$RES/guard.txt" ;;
    o2a) timeout 200 "$BIN/gpu_profile" o2a --reps 5 --json "$RES/o2a.json" > "$RES/o2a.txt" 2>&1; rc=$?; cat "$RES/o2a.txt" ;;
    vae) timeout 280 "$BIN/gpu_profile" vae --reps 7 --baseline-reps 3 --json "$RES/vae.json" > "$RES/vae.txt" 2>&1; rc=$?; cat "$RES/vae.txt" ;;
    kprof_vae) CUDA_INJECTION64_PATH="$BIN/libkernelprof.so" KPROF_OUT="$RES/$s.csv" timeout 200 "$BIN/gpu_profile" vae_timing \
        --reps 3 --baseline-reps 0 --json "$RES/$s.json" > "$RES/$s-run.txt" 2>&1; rc=$?; tail -12 "$RES/$s-run.txt"
      python3 .gpu/kprof.py "$RES/$s.csv" > "$RES/$s.txt" 2>&1; head -60 "$RES/$s.txt"; gzip -f "$RES/$s.csv" ;;
    vae_base) timeout 200 "$BIN/gpu_profile-base" o2a --reps 5 --json "$RES/vae_base.json" > "$RES/vae_base.txt" 2>&1; rc=$?; cat "$RES/vae_base.txt" ;;
    vae_official) timeout 280 "$TORCH_PY" benches/gpu/vae_official.py --json "$RES/vae_official.json" > "$RES/vae_official.txt" 2>&1; rc=$?; cat "$RES/vae_official.txt" ;;
    profile) timeout 200 "$BIN/gpu_profile" profile --reps 5 --baseline-reps 1 --json "$RES/profile.json" > "$RES/profile.txt" 2>&1; rc=$?; tail -30 "$RES/profile.txt" ;;
    bench_*) m=${s#bench_}; bench "$s" --model "$m" --mode ablation --replans 50 ${FORCE[$m]}; rc=$? ;;
    stateful_*) m=${s#stateful_}; bench "$s" --model "$m" --mode stateful --replans 50 ${FORCE[$m]}; rc=$? ;;
    natural_*) m=${s#natural_}; bench "$s" --model "$m" --mode stateful --replans 50; rc=$? ;;
    nocache_*) m=${s#nocache_}; WAMACHINE_PARAM_CACHE=0 bench "$s" --model "$m" --mode native --replans 10; rc=$? ;;
    # the cuBLASLt A/B: native with lt_gemm off (GEMM + fused bias kernel, as before it)
    nolt_*) m=${s#nolt_}; nolt=$(echo "${WAMACHINE_FUSED:-attention,softmax,layer_norm,rms_norm,modulate,gated_add,bias_act,rope,split_keys,flash_wide}" | tr , '\n' | grep -vx lt_gemm | paste -sd,)
      WAMACHINE_FUSED="$nolt" bench "$s" --model "$m" --mode native --replans 20; rc=$? ;;
    base_*) m=${s#base_}; WAM="$BIN/wamachine-base" bench "$s" --model "$m" --mode native --replans 20; rc=$? ;;
    basestate_*) m=${s#basestate_}; WAM="$BIN/wamachine-base" bench "$s" --model "$m" --mode stateful --replans 20 ${FORCE[$m]}; rc=$? ;;
    ab_*) m=${s#ab_}; bench "$s" --model "$m" --mode stateful --replans 20 ${FORCE[$m]}; rc=$? ;;
    serve_*) m=${s#serve_}; serve "$m" native; rc=$?; serve "$m" stateful ${FORCE[$m]}; rc=$(( rc + $? )) ;;
    eager_*) m=${s#eager_}; bench "$s" --model "$m" --mode native --replans 20 --no-cuda-graphs; rc=$? ;;
    # --no-compare: the untimed native reference replan (RMSE) would run on the worker after
    # each prefix and delay the next replan, and that delay would count as O2A
    concurrent_*) m=${s#concurrent_}; bench "$s" --model "$m" --mode stateful --replans 50 --execution concurrent --exec-ms 100 --no-compare ${FORCE[$m]}; rc=$? ;;
    # kernel trace (CUPTI, libkernelprof.so) of a short forced-rate stateful run: native replans
    # first, then stateful ones; kprof.py prints per-kernel totals and GPU busy/idle per segment
    kprof_*) m=${s#kprof_}
      WAMACHINE_SPAN_MARKERS=1 CUDA_INJECTION64_PATH="$BIN/libkernelprof.so" KPROF_OUT="$RES/$s.csv" timeout 200 "$BIN/wamachine" bench --size full \
        --device cuda --dtype bf16 --model "$m" --mode stateful --replans 12 --no-compare ${FORCE[$m]} \
        --json "$RES/$s.json" > "$RES/$s-bench.txt" 2>&1; rc=$?; tail -5 "$RES/$s-bench.txt"
      python3 .gpu/kprof.py "$RES/$s.csv" --segments --spans > "$RES/$s.txt" 2>&1; head -60 "$RES/$s.txt"; gzip -f "$RES/$s.csv" ;;
    *) echo "unknown section $s"; rc=2 ;;
  esac
  echo "== section $s: rc=$rc, $(( $(date +%s) - t0 )) s"
  cp "$OUT/log.txt" "$RES/log.txt" 2>/dev/null; tar czf "$OUT/results.tgz" -C "$RES" . 2>/dev/null
done
echo "==== done in $(( $(date +%s) - T0 )) s; skipped:${skipped:- none}"
grep -hE "^(native|stateful|no_tr|no_or|no_rr) " "$RES"/bench_*.txt "$RES"/natural_*.txt 2>/dev/null | head -0
cp "$OUT/log.txt" "$RES/log.txt" 2>/dev/null; tar czf "$OUT/results.tgz" -C "$RES" .
