//! The resumable encode (spec §8): the causal state the official chunked encode keeps in its
//! `feat_cache` between chunks, and the cursor the encoder's causal modules thread it through.

use candle_core::{DType, Module, Result, Tensor};

use crate::config::Config;

/// What the encoder's causal modules still read of the frames encoded so far: per causal
/// module in call order, its last input frames — a CausalConv3d with `kt > 1` its last
/// `kt − 1` (fewer when fewer came; the missing ones are its zero padding), the
/// `downsample3d` time_conv its last one. Built by
/// [`WanVae::encode_prefix`](crate::WanVae::encode_prefix), continued by
/// [`WanVae::encode_resume`](crate::WanVae::encode_resume); the tails are copies, so the
/// state holds no activation of the call that made it.
#[derive(Clone, Debug)]
pub struct EncodeState {
    pub(crate) cfg: Config,
    pub(crate) dtype: DType,
    pub(crate) tails: Vec<Tensor>,
    /// Pixel frames encoded so far (1 + 4k).
    pub(crate) frames: usize,
    /// Batch, height and width of the video.
    pub(crate) bhw: (usize, usize, usize),
}

impl EncodeState {
    /// Pixel frames encoded so far (1 + 4k).
    pub fn frames(&self) -> usize {
        self.frames
    }
}

/// A cursor over the tails of the previous call (none on the first call): each causal module
/// takes its slot in call order and leaves its new tail.
pub(crate) struct FeatCache<'a> {
    previous: Option<&'a [Tensor]>,
    next: Vec<Tensor>,
}

impl<'a> FeatCache<'a> {
    /// The first call: every causal module sees only its zero padding before `x`.
    pub(crate) fn first() -> Self {
        Self { previous: None, next: Vec::new() }
    }

    /// A call continuing after the one that left `tails`.
    pub(crate) fn after(tails: &'a [Tensor]) -> Self {
        Self { previous: Some(tails), next: Vec::new() }
    }

    /// One causal module on the frames `x` [B, T, C, H, W] following the previous call's:
    /// `f(tail ++ x, len(tail))` must give the module's outputs of the frames after the tail
    /// (`f(x, 0)` on the first call, so its frame-0 rules apply there only; a conv skips the
    /// tail's outputs instead of computing them); the new tail is the last `keep` frames of
    /// `tail ++ x`. The one place the history enters.
    pub(crate) fn step(
        &mut self,
        x: &Tensor,
        keep: usize,
        f: impl FnOnce(&Tensor, usize) -> Result<Tensor>,
    ) -> Result<Tensor> {
        let slot = self.next.len();
        let (input, skip) = match self.previous {
            None => (x.clone(), 0),
            Some(tails) => {
                let Some(tail) = tails.get(slot) else {
                    candle_core::bail!("encode_resume: the state holds {} tails, this encoder reads more", tails.len())
                };
                (Tensor::cat(&[tail, x], 1)?, tail.dim(1)?)
            }
        };
        let t = input.dim(1)?;
        let n = keep.min(t);
        // a copy: a view would keep the whole activation alive with the state
        self.next.push(input.narrow(1, t - n, n)?.force_contiguous()?);
        f(&input, skip)
    }

    /// The tails of this call, checked to have used every tail of the previous one.
    pub(crate) fn finish(self) -> Result<Vec<Tensor>> {
        if let Some(tails) = self.previous {
            if tails.len() != self.next.len() {
                candle_core::bail!(
                    "encode_resume: the state holds {} tails, this encoder reads {}",
                    tails.len(),
                    self.next.len()
                )
            }
        }
        Ok(self.next)
    }
}

/// An encoder module that can continue a sequence: `forward_cached(x, cache)` gives the
/// outputs of the frames `x` in [`Module::forward`] of (the frames before ++ `x`), whose
/// causal inputs `cache` carries; on [`FeatCache::first`] it equals `forward(x)`.
pub(crate) trait Resumable: Module {
    fn forward_cached(&self, x: &Tensor, cache: &mut FeatCache) -> Result<Tensor>;
}
