//! GPU profile of the three World Action Models.
//!
//! ```text
//! cargo build --release --features cuda --bench gpu_profile     # then pack and run on the GPU:
//! gpu_profile [kernels] [profile] [guard] [o2a] [gemm] [vae] [vae_timing] [--models cosmos,fastwam,motus] [--reps N]
//!             [--baseline-reps N] [--golden DIR] [--json FILE]
//! ```
//! - `kernels`: every fused kernel against its CPU reference (the candle-op composition in f32
//!   on the same bf16-rounded random inputs), and its GPU time against the candle ops it replaces.
//! - `profile`: per model at full size with seeded random bf16 weights drawn on the GPU: one
//!   native replan timed with CUDA events (warm-up excluded, median of `--reps`), the same with
//!   every fused kernel off (candle baseline), per-forward device-bound times and the op
//!   breakdown (a spin kernel queued in front so the host enqueues the whole forward first),
//!   CUDA-graph replay of the block stack, peak GPU memory.
//! - `guard`: bf16 on the GPU vs f32 on the CPU on each small golden config.
//! - `o2a`: the rest of the observation-to-action path per model at full size with seeded random
//!   bf16 weights: VAE encode of the observation frames and VAE decode of what the official
//!   code decodes (Wan2.1 for Cosmos, Wan2.2 for Fast-WAM / Motus), and Motus's Qwen3-VL-2B
//!   feature pass (190 prompt tokens incl. 120 merged image tokens of a 384 × 320 frame);
//!   CUDA events (median of `--reps`, 2 warm-ups) and host wall time with a synchronize.
//!
//! - `gemm`: the bf16 GEMM shapes of the DiTs (small M: Fast-WAM's 294 video and 32 action tokens,
//!   Motus's 360 video tokens; Cosmos's 1764) as the models run them (`candle_nn::Linear` on a
//!   3-D input) and in alternative forms: a 2-D call, the operands swapped (`w·xᵀ`), M padded
//!   to a multiple of 128, q/k/v fused into one `N = 3·D` GEMM.
//!
//! - `vae`: the VAEs' fused GPU paths (cuDNN convolutions, channel norms): bf16 and f32 on the
//!   GPU against f32 on the CPU and the golden rows on the small golden configs, then encode /
//!   decode GPU times at the models' full shapes with the fused paths on (`--reps`) and off
//!   (`--baseline-reps`, 0 = not run); `vae_timing`: the times alone.
//!
//! Without the `cuda` feature this bench only prints how to build it.
//!
//! Modules, one per section: `opts` (command line and the section driver), `timing` (timing
//! and error helpers), `weights` (random weights drawn on the GPU), `kernels` (kernel checks),
//! `models` (the `profile` section: model profiles), `gemm` (GEMM shapes), `guard` (accuracy guard), `o2a` (O2A
//! breakdown), `vae` (VAE guard and times).

#[cfg(feature = "cuda")]
mod gemm;
#[cfg(feature = "cuda")]
mod guard;
#[cfg(feature = "cuda")]
mod kernels;
#[cfg(feature = "cuda")]
mod models;
#[cfg(feature = "cuda")]
mod o2a;
#[cfg(feature = "cuda")]
mod opts;
#[cfg(feature = "cuda")]
mod timing;
#[cfg(feature = "cuda")]
mod vae;
#[cfg(feature = "cuda")]
mod weights;

#[cfg(not(feature = "cuda"))]
fn main() {
    eprintln!("gpu_profile needs a CUDA build: cargo build --release --features cuda --bench gpu_profile");
}

#[cfg(feature = "cuda")]
fn main() -> anyhow::Result<()> {
    opts::main()
}
