//! `self_attn` and `cross_attn` of a Wan block: one module, `q`, `k`, `v`, `o` and full-width
//! RMSNorms `norm_q`, `norm_k`; the self-attention rotates q and k (RoPE), the cross-attention
//! reads a context's keys and values, computed once per replan (no RoPE, no mask).

use candle_core::{DType, Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::BlockDims;
use crate::nn::{
    attention, column_heads, joint_attention, merge_heads, norm_rope_heads, split_qkv, KvCache, Linear, RmsNorm,
    RopeTable,
};

/// Projections D → A = heads·head_dim (A may differ from D: Fast-WAM's action expert), the
/// output A → D. The three input projections are held stacked, `[W_q; W_k; W_v]` `[3A, D]`: the
/// self-attention runs them as one GEMM, the cross-attention its q rows on the tokens and its
/// k/v rows on the context.
#[derive(Clone, Debug)]
pub struct Attention {
    qkv: Linear,
    o: Linear,
    norm_q: RmsNorm,
    norm_k: RmsNorm,
    heads: usize,
    head_dim: usize,
}

impl Attention {
    pub fn new(dims: &BlockDims, eps: f64, vb: VarBuilder) -> Result<Self> {
        let (d, a) = (dims.dim, dims.attn_dim());
        Ok(Self {
            qkv: Linear::stacked(d, a, true, &[vb.pp("q"), vb.pp("k"), vb.pp("v")])?,
            o: Linear::new(a, d, vb.pp("o"))?,
            norm_q: RmsNorm::new(a, eps, vb.pp("norm_q"))?,
            norm_k: RmsNorm::new(a, eps, vb.pp("norm_k"))?,
            heads: dims.heads,
            head_dim: dims.head_dim,
        })
    }

    /// The compute dtype (of the projections' weights).
    pub fn dtype(&self) -> DType {
        self.qkv.dtype()
    }

    /// The softmax scale `1/√d`.
    pub fn scale(&self) -> f64 {
        1.0 / (self.head_dim as f64).sqrt()
    }

    fn attn_dim(&self) -> usize {
        self.heads * self.head_dim
    }

    /// `q̃ = RoPE(RMS(q(u)))` `[B, H, N, d]` and the keys/values `k̃ = RoPE(RMS(k(u)))`,
    /// `v = v(u)` of the tokens `u` `[B, N, D]`, in the compute dtype; the three projections in
    /// one GEMM. On CUDA `v` is a head view into its output.
    pub fn qkv(&self, u: &Tensor, rope: &RopeTable) -> Result<(Tensor, KvCache)> {
        let (q, k, v) = split_qkv(&self.qkv.forward(u)?, self.heads)?;
        let q = norm_rope_heads(&q, self.heads, &self.norm_q, Some(rope))?;
        let k = norm_rope_heads(&k, self.heads, &self.norm_k, Some(rope))?;
        Ok((q, KvCache { k, v }))
    }

    /// `o(a)` of attention heads `a` `[B, H, N, d]` (merged to `[B, N, A]`).
    pub fn output(&self, a: &Tensor) -> Result<Tensor> {
        self.o.forward(&merge_heads(a)?)
    }

    /// `o(MHA(q, k, v, mask))`; `mask` additive.
    pub fn attend(&self, q: &Tensor, k: &Tensor, v: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
        self.output(&attention(q, k, v, mask, self.scale())?)
    }

    /// [`Self::attend`] over the keys/values `[prefix ; own]` (on CUDA read where they lie:
    /// [`joint_attention`], no concatenation of the prefix every step).
    pub fn attend_after(&self, q: &Tensor, prefix: &KvCache, own: &KvCache, mask: Option<&Tensor>) -> Result<Tensor> {
        let a = joint_attention(&[q], &[&prefix.k, &own.k], &[&prefix.v, &own.v], mask, self.scale())?;
        self.output(&a)
    }

    /// The cross-attention keys `k' = RMS(k(c))` and values `v' = v(c)` `[B, H, L, d]` of the
    /// embedded context `c` (one GEMM for both), each in a buffer of its own.
    pub fn context_kv(&self, c: &Tensor) -> Result<KvCache> {
        let a = self.attn_dim();
        let kv = self.qkv.rows(a, 2 * a)?.forward(c)?;
        let k = norm_rope_heads(&kv.narrow(2, 0, a)?, self.heads, &self.norm_k, None)?;
        KvCache { k, v: column_heads(&kv, 2, 1, self.heads)? }.compact()
    }

    /// The cross-attention queries `RMS(q(y))` `[B, H, N, d]`.
    pub fn query(&self, y: &Tensor) -> Result<Tensor> {
        norm_rope_heads(&self.qkv.rows(0, self.attn_dim())?.forward(y)?, self.heads, &self.norm_q, None)
    }

    /// The cross-attention `o(MHA(RMS(q(y)), k', v'))` to a context's keys/values.
    pub fn forward(&self, y: &Tensor, context: &KvCache) -> Result<Tensor> {
        self.attend(&self.query(y)?, &context.k, &context.v, None)
    }
}
