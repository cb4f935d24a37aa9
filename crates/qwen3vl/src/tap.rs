//! [`Tap`]: a window on the intermediates of a forward pass (verification against the goldens,
//! debugging). Every probe is a tensor the forward computes anyway; `()` is the no-op tap.

use candle_core::{Result, Tensor};

/// An intermediate of [`Qwen3VL::forward_tapped`](crate::Qwen3VL::forward_tapped).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Probe {
    /// `[N, vision hidden]` Conv3d patch embedding.
    PatchEmbed,
    /// `[N, vision hidden]` resampled learned positions (added to the patch embedding).
    PosEmbeds,
    /// `[N, vision head_dim/2]` 2-D rotary angles.
    RotPosEmb,
    /// `[N, vision hidden]` output of vision block i.
    VisionBlock(usize),
    /// `[n_tokens, hidden]` merger output, one row per image token.
    ImageEmbeds,
    /// `[n_tokens, hidden]` DeepStack feature j (added after text layer j).
    Deepstack(usize),
    /// `[B, L, hidden]` token embeddings with the image features scattered in.
    InputsEmbeds,
    /// `[B, L, head_dim/2]` cos of the M-RoPE angles (f32; HF's table is `cat(cos, cos)`).
    RopeCos,
    /// `[B, L, head_dim/2]` sin of the M-RoPE angles (f32).
    RopeSin,
    /// `[B, L, hidden]` raw output of text layer i.
    TextLayer(usize),
    /// `[B, L, hidden]` text layer i output + DeepStack feature i at image positions.
    AfterDeepstack(usize),
}

/// Receives the intermediates of a forward pass.
pub trait Tap {
    fn record(&mut self, probe: Probe, tensor: &Tensor) -> Result<()>;
}

/// No tap.
impl Tap for () {
    fn record(&mut self, _: Probe, _: &Tensor) -> Result<()> {
        Ok(())
    }
}
