//! The layer-split contract every DiT branch implements.
//!
//! A forward is `output(blocks(embed(input), 0..L))`, exposed in pieces so that the runtime can
//! run head `[0,q)`, probe `[q,s)`, middle `[s,e)` and tail `[e,L)` on their own:
//!
//! - [`SplitDit::embed`]: everything before block 0 → `h_0` plus a per-forward context
//!   (time embeddings, RoPE tables, masks) built once and shared by every segment;
//! - [`SplitDit::blocks`]: `h_a → h_b` for any contiguous range `a..b`;
//! - [`SplitDit::output`]: final layer + unpatchify.
//!
//! Blocks carry no state besides `h`, the context and the replan condition, so running the
//! segments back to back equals [`SplitDit::forward`] exactly.

use crate::hidden::Hidden;
use candle_core::Result;
use std::ops::Range;

/// One DiT branch with a layer-split forward.
pub trait SplitDit {
    /// What a forward consumes that changes every step (latents, time inputs).
    type Input;
    /// What is fixed for a whole replan (text K/V, conditioning latents, prefill K/V, …).
    type Condition;
    /// Per-forward context produced by `embed` and read by `blocks` and `output`.
    type Context;
    /// The model output handed to the solver (velocity or denoiser output).
    type Output;

    /// Number of layers (blocks, or Motus's coupled layer groups).
    fn num_layers(&self) -> usize;

    /// `h_0` and the per-forward context.
    fn embed(&self, input: &Self::Input, cond: &Self::Condition) -> Result<(Hidden, Self::Context)>;

    /// Runs blocks `layers.start..layers.end` on `h`.
    fn blocks(&self, h: Hidden, layers: Range<usize>, ctx: &Self::Context, cond: &Self::Condition) -> Result<Hidden>;

    /// Final layer on `h_L`.
    fn output(&self, h: Hidden, ctx: &Self::Context, cond: &Self::Condition) -> Result<Self::Output>;

    /// The monolithic forward `output(blocks(embed(input), 0..L))`.
    fn forward(&self, input: &Self::Input, cond: &Self::Condition) -> Result<Self::Output> {
        let (h, ctx) = self.embed(input, cond)?;
        let h = self.blocks(h, 0..self.num_layers(), &ctx, cond)?;
        self.output(h, &ctx, cond)
    }
}

/// Checks that `layers` is a valid range of a model with `num_layers` layers.
pub fn check_layer_range(layers: &Range<usize>, num_layers: usize) -> Result<()> {
    if layers.start <= layers.end && layers.end <= num_layers {
        Ok(())
    } else {
        candle_core::bail!("layer range {layers:?} outside 0..{num_layers}")
    }
}
