//! DiT building blocks shared by more than one model: the layers ([`Linear`], norms,
//! activations, AdaLN modulation, RoPE, attention, patchify, the timestep sinusoid) and the
//! Wan2.x DiT modules built from them ([`wan`]).
//!
//! Reference checks run in f32; for bf16 speed paths the blocks keep the statistics and the
//! position/time tables in f32 (as the official code does) and say so where they do.
//!
//! On CUDA tensors the norms, the modulation, the gated residual, the bias add, RoPE and the
//! attention dispatch to fused kernels ([`fused`]); the CPU path is the candle-op composition.

pub mod activation;
pub mod adaln;
pub mod attention;
#[cfg(feature = "cuda")]
pub(crate) mod cuda_kernels;
#[cfg(feature = "cuda")]
mod cudnn;
pub mod fused;
pub mod linear;
#[cfg(feature = "cuda")]
pub mod lt_gemm;
pub mod memo;
pub mod norm;
pub mod patch;
pub mod rope;
pub mod timestep;
pub mod video;
pub mod wan;

pub use activation::Activation;
pub use adaln::{gated_add, layer_norm_modulate, layer_norm_modulate_to, modulate, residual_add};
pub use attention::{
    attention, column_heads, joint_attention, merge_heads, norm_rope_heads, split_heads, split_heads_lazy, split_qkv,
    KvCache,
};
pub use linear::{linear, linear_act, Combined, Linear};
pub use memo::Memo;
pub use norm::{layer_norm, LayerNorm, RmsNorm};
pub use patch::{patchify, unpatchify, Patch};
pub use rope::{RopeAxis, RopeFreqs, RopePairing, RopeTable};
pub use timestep::{sinusoid, timestep_frequencies, timestep_sinusoid, TimeRows};
