#!/usr/bin/env bash
# Build machine: builds the CUDA binaries (release, target-cuda, CUDA 13.0 toolchain) — the
# `wamachine` CLI, the `gpu_profile` bench and the reacher models' trainers `train-tiny`, `train-fastwam` and `train-motus` — and the
# driver-call interposer, and packs them into .gpu/ with run.sh and train.sh for the GPU machine. Run from the repo root: bash benches/gpu/build.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
. "${GPU_SHARED:-/work/shared/gpu}/env.sh"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$PWD/target-cuda}"
# cuDNN for linking (the VAE convolutions): libcudnn.so.9 of NVIDIA's pinned wheel, the version
# the GPU machine's PyTorch ships (run.sh puts that copy on LD_LIBRARY_PATH at run time)
CUDNN="${CUDNN:-$HOME/.cache/cuda-build/cudnn-9.19.1}"
if [ ! -f "$CUDNN/lib/libcudnn.so" ]; then
  mkdir -p "$CUDNN/lib" && d=$(mktemp -d)
  pip download -q --no-deps "nvidia-cudnn-cu13==9.19.1.2" -d "$d"
  python3 -c "import zipfile, glob, sys; z = zipfile.ZipFile(glob.glob(sys.argv[1] + '/*.whl')[0]); open(sys.argv[2], 'wb').write(z.read('nvidia/cudnn/lib/libcudnn.so.9'))" "$d" "$CUDNN/lib/libcudnn.so.9"
  ln -sf libcudnn.so.9 "$CUDNN/lib/libcudnn.so" && rm -rf "$d"
fi
export LIBRARY_PATH="$CUDNN/lib:$LIBRARY_PATH"
nice cargo build --release --features cuda --bin wamachine --bench gpu_profile
# the sim crate's own `cuda` feature: candle's CUDA backend only (training needs backward, which
# the shared crates' fused kernels do not have)
nice cargo build --release -p wamachine-sim --features cuda --bin train-tiny --bin train-fastwam --bin train-motus
bin=$(ls -t "$CARGO_TARGET_DIR"/release/deps/gpu_profile-* | grep -v '\.d$' | head -1)
rm -rf /tmp/wam-pack && mkdir -p /tmp/wam-pack
cp "$bin" /tmp/wam-pack/gpu_profile
cp "$CARGO_TARGET_DIR/release/wamachine" /tmp/wam-pack/wamachine
cp "$CARGO_TARGET_DIR/release/train-tiny" "$CARGO_TARGET_DIR/release/train-fastwam" "$CARGO_TARGET_DIR/release/train-motus" /tmp/wam-pack/
gcc -O2 -Wall -shared -fPIC -o /tmp/wam-pack/libcopycount.so benches/gpu/copycount.c -ldl
# the kernel profiler (CUPTI injection library) and CUPTI itself, from NVIDIA's pinned PyPI wheel
# (CUDA 13.0, the toolkit's version): the GPU machine's toolkit may not carry CUPTI
CUPTI="${CUPTI:-$HOME/.cache/cuda-build/cupti-13.0.85/nvidia/cu13}"
if [ ! -f "$CUPTI/lib/libcupti.so.13" ]; then
  d=$(dirname "$(dirname "$CUPTI")"); mkdir -p "$d"
  pip download -q --no-deps "nvidia-cuda-cupti==13.0.85" -d "$d"
  (cd "$d" && python3 -m zipfile -e nvidia_cuda_cupti-13.0.85-*.whl .)
fi
gcc -O2 -Wall -shared -fPIC -I"$CUPTI/include" -I"$CUDA_ROOT/include" -o /tmp/wam-pack/libkernelprof.so \
  benches/gpu/kernelprof.c "$CUPTI/lib/libcupti.so.13" -Wl,-rpath,'$ORIGIN'
cp "$CUPTI/lib/libcupti.so.13" /tmp/wam-pack/
# xz, not pack-gpu.sh's gzip: two CUDA binaries gzipped (30 MB) + the tracked tree (41 MB, most of
# it tests/golden) exceed what a `run` call carries (64 MiB); xz halves the binaries. unpack.sh
# decompresses with python3's lzma (present on the GPU machine; xz may not be).
# the trainers go to .gpu-train/ (carry it only for train.sh): with it, .gpu/ and the tracked tree
# no longer fit one call's 64 MiB
rm -rf .gpu .gpu-train && mkdir -p .gpu .gpu-train
exclude="$(git rev-parse --git-path info/exclude)"   # a worktree's .git is a file
for d in /.gpu/ /.gpu-train/; do grep -qxF "$d" "$exclude" 2>/dev/null || echo "$d" >> "$exclude"; done
for f in /tmp/wam-pack/*; do
  case "$(basename "$f")" in train-*) continue ;; esac
  xz -T2 -6 -c "$f" > ".gpu/$(basename "$f").xz"
done
# the three trainers share most of their bytes (candle's kernels): one single-threaded xz stream with
# a dictionary larger than a trainer holds them in 7 MB instead of 3 × 6.5 MB, which leaves room in
# a call for the init weights of three models
(cd /tmp/wam-pack && tar -cf - train-* | xz -T1 -6 --lzma2=preset=6,dict=160MiB > "$OLDPWD/.gpu-train/trainers.tar.xz")
# .gpu-train/ also holds what train.sh and train-profile.sh need, so that they run with that
# folder alone
for f in libkernelprof.so libcupti.so.13; do xz -T2 -6 -c "/tmp/wam-pack/$f" > ".gpu-train/$f.xz"; done
cp benches/gpu/train-profile.sh benches/gpu/kprof.py benches/gpu/same_weights.py .gpu-train/
cat > .gpu/unpack.sh <<'UNPACK'
#!/usr/bin/env bash
set -e
here="$(cd "$(dirname "$0")" && pwd)"; mkdir -p /tmp/gpu-bin
python3 - "$here" <<'PY'
import lzma, os, sys, tarfile
here = sys.argv[1]
for d in sorted({os.path.realpath(here), os.path.realpath(os.path.join(here, "..", ".gpu-train"))}):
    for n in sorted(os.listdir(d)) if os.path.isdir(d) else []:
        if n.endswith(".tar.xz"):
            with tarfile.open(os.path.join(d, n), "r:xz") as bundle:
                bundle.extractall("/tmp/gpu-bin")
        elif n.endswith(".xz"):
            dst = os.path.join("/tmp/gpu-bin", n[:-3])
            with lzma.open(os.path.join(d, n)) as src, open(dst, "wb") as out:
                out.write(src.read())
            os.chmod(dst, 0o755)
PY
du -sh /tmp/gpu-bin | cut -f1 | sed 's/^/unpacked to \/tmp\/gpu-bin: /'
UNPACK
cp benches/gpu/run.sh benches/gpu/compare.sh benches/gpu/kprof.py .gpu/
cp .gpu/unpack.sh benches/gpu/train.sh benches/gpu/*-runs.tsv .gpu-train/
{ echo "built: $(date -u +%FT%TZ) from $(git rev-parse --short HEAD) + working tree";
  sha256sum /tmp/wam-pack/* | sed 's|/tmp/wam-pack/||'; } > .gpu/BUILD_INFO
du -sh .gpu .gpu-train
