//! The Wan2.x DiT modules (Wan2.2-TI2V), shared by the models built on it: Fast-WAM's video
//! and action experts, Motus's video expert (and the FFN, time embedding, modulation and
//! decoder head of its action expert). Each constructor takes the `VarBuilder` of its
//! checkpoint module and follows the Wan key tree:
//!
//! ```text
//! patch_embedding.{weight,bias}        PatchEmbedding  Conv3d, kernel = stride = patch
//! text_embedding.{0,2}                 Mlp             Linear, GELU-tanh, Linear
//! time_embedding.{0,2}                 TimeEmbedding   Linear, SiLU, Linear of the f64 sinusoid,
//! time_projection.1                                    then SiLU, Linear to the six rows
//! blocks.{l}.modulation                Block           [1, 6, D] table added to the six rows
//!           .self_attn.{q,k,v,o}       Attention       q/k/v stacked into one GEMM
//!           .self_attn.norm_{q,k}                      RMSNorm over all heads
//!           .cross_attn.…              Attention       the same module, read by the context
//!           .norm3.{weight,bias}                       affine LayerNorm before cross-attention
//!           .ffn.{0,2}                 Ffn             Linear, GELU-tanh, Linear
//! head.modulation, head.head           Head            modulated LayerNorm, Linear
//! ```
//!
//! Precision: the linears compute in their weight dtype (f32 reference, bf16 speed path) and
//! cast their input to it; the modulation tables, `norm3`, LayerNorm/RMSNorm statistics and the
//! sinusoid stay f32. Which other modules run in f32 is the model's choice: it passes an f32
//! `VarBuilder` for them (Motus's time embeddings and video head).

mod attention;
mod block;
mod embedding;

pub use attention::Attention;
pub use block::{Block, BlockDims, Ffn, Modulation};
pub use embedding::{Head, Mlp, PatchEmbedding, TimeCond, TimeEmbedding};

use candle_core::{Result, Tensor};

/// `[B, S, D]` → `[B, G, S/G, D]`: consecutive token groups sharing one modulation row (the
/// latent frames of a video whose frames have their own timestep).
fn grouped(x: &Tensor, groups: usize) -> Result<Tensor> {
    let (b, s, d) = x.dims3()?;
    if s % groups != 0 {
        candle_core::bail!("{s} tokens do not split into {groups} modulation groups");
    }
    x.reshape((b, groups, s / groups, d))
}

/// `[B, G, S/G, D]` → `[B, S, D]`.
fn ungrouped(x: &Tensor) -> Result<Tensor> {
    let (b, g, n, d) = x.dims4()?;
    x.reshape((b, g * n, d))
}

/// Rows `k` of `table + t` (`table [K, D]`, `t [G, K, D]`), each `[G, 1, D]`: a modulation
/// table's chunks for G token groups; per sample for `t [B, G, K, D]` (each `[B, G, 1, D]`).
fn modulation_rows(table: &Tensor, t: &Tensor) -> Result<Vec<Tensor>> {
    let m = t.broadcast_add(table)?;
    let axis = m.rank() - 2;
    (0..table.dim(0)?).map(|k| m.narrow(axis, k, 1)).collect()
}

/// Token groups G of modulation rows `[G, 1, D]` or `[B, G, 1, D]`.
fn row_groups(row: &Tensor) -> Result<usize> {
    row.dim(row.rank() - 3)
}
