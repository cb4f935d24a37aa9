//! DiT building blocks shared by more than one model.
//!
//! Reference checks run in f32; for bf16 speed paths the blocks keep the statistics and the
//! position/time tables in f32 (as the official code does) and say so where they do.

pub mod activation;
pub mod adaln;
pub mod attention;
pub mod norm;
pub mod patch;
pub mod rope;
pub mod timestep;

pub use activation::Activation;
pub use adaln::{gated_add, modulate};
pub use attention::{attention, merge_heads, split_heads, KvCache};
pub use norm::{layer_norm, LayerNorm, RmsNorm};
pub use patch::{patchify, unpatchify, Patch};
pub use rope::{RopeAxis, RopeFreqs, RopePairing, RopeTable};
pub use timestep::timestep_sinusoid;
