//! What a Motus network call needs that is fixed for a whole replan (spec §7, "what runs how
//! often"): built once by [`Motus::text_context`](crate::Motus::text_context) and
//! [`Motus::condition`](crate::Motus::condition), then read by every denoising step.

use std::sync::Arc;

use candle_core::{Result, Tensor};
#[cfg(feature = "cuda")]
use wamachine_core::graphs::{fresh, GraphInput};
use wamachine_core::nn::{KvCache, RopeTable};

/// The text side of the condition: invariant for as long as the instruction is (an episode).
#[derive(Clone, Debug)]
pub struct TextContext {
    /// `C` `[B, text_len, D_v]`.
    pub(crate) context: Tensor,
    /// Per coupled group: the cross-attention `k = RMS(W_k C + b)`, `v = W_v C + b`,
    /// `[B, heads, text_len, d]` each.
    pub(crate) cross_kv: Vec<KvCache>,
}

impl TextContext {
    /// The text context `C` `[B, text_len, D_v]`.
    pub fn context(&self) -> &Tensor {
        &self.context
    }

    /// Cross-attention K/V of coupled group `group`.
    pub fn cross_kv(&self, group: usize) -> Result<&KvCache> {
        self.cross_kv.get(group).ok_or_else(|| {
            candle_core::Error::Msg(format!("no cross-attention K/V for group {group} of {}", self.cross_kv.len()))
        })
    }
}

/// The replan condition of the denoiser: observation-dependent parts plus the shared text side.
/// Rebinding an observation = building a new `Condition` with the same [`TextContext`].
#[derive(Clone, Debug)]
pub struct Condition {
    pub(crate) text: Arc<TextContext>,
    /// `h_u^0 = adapter(VLM last hidden)` `[B, L_u, D_u]`.
    pub(crate) und: Tensor,
    /// `S + pos[0]` `[B, 1, D_a]`.
    pub(crate) state_token: Tensor,
    /// VAE latent of the observation `[B, C, F0, H, W]` (frames 0..F0 of the video latent).
    pub(crate) cond_latent: Tensor,
    /// Video RoPE of the patch grid (spec §4.5).
    pub(crate) rope: RopeTable,
    /// Video latent `(C, F, H, W)` the condition was built for, and its patch grid.
    pub(crate) latent: [usize; 4],
    pub(crate) grid: (usize, usize, usize),
}

impl Condition {
    pub fn text(&self) -> &TextContext {
        &self.text
    }

    /// The shared text side (to build the next condition of the episode with).
    pub fn text_arc(&self) -> &Arc<TextContext> {
        &self.text
    }

    /// The und stream before group 0, `h_u^0`.
    pub fn und(&self) -> &Tensor {
        &self.und
    }

    /// The state token of the action stream, `S + pos[0]`.
    pub fn state_token(&self) -> &Tensor {
        &self.state_token
    }

    /// The observation latent `c0` that video frame 0 is reset to after every step.
    pub fn cond_latent(&self) -> &Tensor {
        &self.cond_latent
    }

    pub fn rope(&self) -> &RopeTable {
        &self.rope
    }

    /// Shape `[B, C, F, H, W]` of the video latent this condition serves.
    pub fn video_latent_dims(&self) -> Result<[usize; 5]> {
        let [c, f, h, w] = self.latent;
        Ok([self.und.dim(0)?, c, f, h, w])
    }

    /// Patch grid `(F', H', W')` of the video tokens.
    pub fn grid(&self) -> (usize, usize, usize) {
        self.grid
    }
}

#[cfg(feature = "cuda")]
impl GraphInput for TextContext {
    fn tensors(&self) -> Vec<&Tensor> {
        let mut t = vec![&self.context];
        t.extend(self.cross_kv.tensors());
        t
    }
    fn deep_copy(&self) -> Result<Self> {
        Ok(Self { context: fresh(&self.context)?, cross_kv: self.cross_kv.deep_copy()? })
    }
}

#[cfg(feature = "cuda")]
impl GraphInput for Condition {
    fn tensors(&self) -> Vec<&Tensor> {
        let mut t = self.text.tensors();
        t.extend([&self.und, &self.state_token, &self.cond_latent]);
        t.extend(self.rope.tensors());
        t
    }
    fn deep_copy(&self) -> Result<Self> {
        Ok(Self {
            text: Arc::new(self.text.deep_copy()?),
            und: fresh(&self.und)?,
            state_token: fresh(&self.state_token)?,
            cond_latent: fresh(&self.cond_latent)?,
            rope: self.rope.deep_copy()?,
            latent: self.latent,
            grid: self.grid,
        })
    }
}
