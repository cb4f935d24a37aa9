#!/usr/bin/env bash
# Build machine: builds the CUDA binaries (release, target-cuda, CUDA 13.0 toolchain) — the
# `wamachine` CLI and the `gpu_profile` bench — and the driver-call interposer, and packs them
# into .gpu/ with run.sh for the GPU machine. Run from the repo root: bash benches/gpu/build.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
. "${GPU_SHARED:-/work/shared/gpu}/env.sh"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$PWD/target-cuda}"
nice cargo build --release --features cuda --bin wamachine --bench gpu_profile
bin=$(ls -t "$CARGO_TARGET_DIR"/release/deps/gpu_profile-* | grep -v '\.d$' | head -1)
rm -rf /tmp/wam-pack && mkdir -p /tmp/wam-pack
cp "$bin" /tmp/wam-pack/gpu_profile
cp "$CARGO_TARGET_DIR/release/wamachine" /tmp/wam-pack/wamachine
gcc -O2 -Wall -shared -fPIC -o /tmp/wam-pack/libcopycount.so benches/gpu/copycount.c -ldl
rm -rf .gpu
bash "${GPU_SHARED:-/work/shared/gpu}/pack-gpu.sh" /tmp/wam-pack/gpu_profile /tmp/wam-pack/wamachine /tmp/wam-pack/libcopycount.so
cp benches/gpu/run.sh .gpu/run.sh
{ echo "built: $(date -u +%FT%TZ) from $(git rev-parse --short HEAD) + working tree";
  sha256sum /tmp/wam-pack/* | sed 's|/tmp/wam-pack/||'; } > .gpu/BUILD_INFO
du -sh .gpu
