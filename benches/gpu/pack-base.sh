#!/usr/bin/env bash
# Build machine: adds an earlier commit's `wamachine` to .gpu/ as wamachine-base, for run.sh's
# base_<m> sections (the same-call A/B of later changes). Run after build.sh, from the repo root:
#   bash benches/gpu/pack-base.sh <commit>
# The commit builds in a worktree ($BASE_WORKTREE, default /tmp/wamachine-base-<commit>) with
# its own target dir (target-cuda-base; the first build takes ~15 min). To keep a `run` call under 64 MiB, the kernel profiler files and
# gpu_profile leave .gpu/ (sections kernels, gemm, guard, o2a, profile and kprof_* need them:
# run build.sh again for those).
set -euo pipefail
cd "$(dirname "$0")/../.."
commit=$(git rev-parse --short "${1:?usage: pack-base.sh <commit>}")
. "${GPU_SHARED:-/work/shared/gpu}/env.sh"
wt="${BASE_WORKTREE:-/tmp/wamachine-base-$commit}"
target="$PWD/target-cuda-base"
[ -d "$wt" ] || git worktree add -q "$wt" "$commit"
[ "$(git -C "$wt" rev-parse --short HEAD)" = "$commit" ] || { echo "$wt is not at $commit"; exit 1; }
(cd "$wt" && CARGO_TARGET_DIR="$target" nice cargo build --release --features cuda --bin wamachine)
rm -f .gpu/gpu_profile.xz .gpu/libcupti.so.13.xz .gpu/libkernelprof.so.xz
xz -T2 -6 -c "$target/release/wamachine" > .gpu/wamachine-base.xz
echo "wamachine-base: $commit" >> .gpu/BUILD_INFO
du -sh .gpu
