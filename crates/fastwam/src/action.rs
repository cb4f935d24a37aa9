//! The action expert `mot.mixtures.action` (`ActionDiT`, spec §4.2) and its layer-split
//! forward. Each block's joint attention reads the video prefill K/V of the same layer
//! (spec §4.4), held by the [`ActionCondition`].

use std::ops::Range;

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;
use wamachine_core::dit::check_layer_range;
#[cfg(feature = "cuda")]
use wamachine_core::graphs::GraphInput;
use wamachine_core::nn::wan::{Block, BlockDims, Mlp, TimeEmbedding};
use wamachine_core::nn::{Activation, KvCache, Linear, RopeTable};
use wamachine_core::{Hidden, SplitDit, Stream};

use crate::cache::PrefillCache;
use crate::config::ActionConfig;
use crate::model::StepInput;
use crate::rope::action_rope;
use crate::STREAM_DTYPE;

/// What the action expert needs that is fixed for a replan: the embedded context and every
/// layer's cross-attention K/V, the 1-D RoPE table of the chunk, and the video prefill cache.
#[derive(Clone, Debug)]
pub struct ActionCondition {
    context: Tensor,
    cross: Vec<KvCache>,
    rope: RopeTable,
    prefill: PrefillCache,
}

impl ActionCondition {
    /// `c_a = text_embedding(ctx)` `[B, L, D_a]` (compute dtype).
    pub fn context_embedding(&self) -> &Tensor {
        &self.context
    }

    /// Cross-attention `(k', v')` per layer.
    pub fn cross_kv(&self) -> &[KvCache] {
        &self.cross
    }

    pub fn rope(&self) -> &RopeTable {
        &self.rope
    }

    /// The video prefill cache the joint attention reads.
    pub fn prefill(&self) -> &PrefillCache {
        &self.prefill
    }

    /// Action chunk length S_a.
    pub fn horizon(&self) -> usize {
        self.rope.angles().dims()[0]
    }

    /// The same condition over another prefill cache (e.g. after rebinding the video).
    pub fn with_prefill(self, prefill: PrefillCache) -> Result<Self> {
        check_prefill(&prefill, self.cross.len(), self.cross.first().map(|kv| &kv.k))?;
        Ok(Self { prefill, ..self })
    }
}

/// Checks that `prefill` has one entry per layer with the heads and head dim of `like`.
fn check_prefill(prefill: &PrefillCache, layers: usize, like: Option<&Tensor>) -> Result<()> {
    if prefill.num_layers() != layers {
        candle_core::bail!("prefill cache has {} layers, the action expert {layers}", prefill.num_layers());
    }
    if let (Some(like), Some(first)) = (like, prefill.layers().first()) {
        let (_, h, _, d) = first.k.dims4()?;
        let (_, hl, _, dl) = like.dims4()?;
        if (h, d) != (hl, dl) {
            candle_core::bail!("prefill cache has {h} heads × {d}, the action expert {hl} × {dl}");
        }
    }
    Ok(())
}

/// Per-forward context of the action expert: the time rows of the step's t.
#[derive(Clone, Debug)]
pub struct ActionStep {
    /// `e_a [1, D_a]`, f32.
    e: Tensor,
    /// `m_a [1, 6, D_a]`, f32, broadcast over the chunk.
    m: Tensor,
}

impl ActionStep {
    pub fn time_embedding(&self) -> &Tensor {
        &self.e
    }

    pub fn modulation(&self) -> &Tensor {
        &self.m
    }
}

#[cfg(feature = "cuda")]
impl GraphInput for ActionStep {
    fn tensors(&self) -> Vec<&Tensor> {
        vec![&self.e, &self.m]
    }
    fn deep_copy(&self) -> Result<Self> {
        use wamachine_core::graphs::fresh;
        Ok(Self { e: fresh(&self.e)?, m: fresh(&self.m)? })
    }
}

#[cfg(feature = "cuda")]
impl GraphInput for ActionCondition {
    fn tensors(&self) -> Vec<&Tensor> {
        let mut t = vec![&self.context];
        t.extend(self.cross.tensors());
        t.extend(self.rope.tensors());
        t.extend(self.prefill.tensors());
        t
    }
    fn deep_copy(&self) -> Result<Self> {
        Ok(Self {
            context: wamachine_core::graphs::fresh(&self.context)?,
            cross: self.cross.deep_copy()?,
            rope: self.rope.deep_copy()?,
            prefill: self.prefill.deep_copy()?,
        })
    }
}

/// `mot.mixtures.action`: the action DiT.
#[derive(Clone, Debug)]
pub struct ActionDit {
    action_encoder: Linear,
    text_embedding: Mlp,
    time: TimeEmbedding,
    blocks: Vec<Block>,
    /// Plain `Linear(D_a → action_dim)`: no norm, no modulation (spec §1.2).
    head: Linear,
    cfg: ActionConfig,
}

impl ActionDit {
    pub fn new(cfg: &ActionConfig, vb: VarBuilder) -> Result<Self> {
        let dims =
            BlockDims { dim: cfg.hidden_dim, heads: cfg.num_heads, head_dim: cfg.head_dim, ffn_dim: cfg.ffn_dim };
        let blocks =
            (0..cfg.num_layers).map(|i| Block::new(&dims, cfg.eps, vb.pp("blocks").pp(i))).collect::<Result<_>>()?;
        Ok(Self {
            action_encoder: Linear::new(cfg.action_dim, cfg.hidden_dim, vb.pp("action_encoder"))?,
            text_embedding: Mlp::new(cfg.text_dim, cfg.hidden_dim, Activation::GeluTanh, vb.pp("text_embedding"))?,
            time: TimeEmbedding::new(cfg.freq_dim, cfg.hidden_dim, vb.clone())?,
            blocks,
            head: Linear::new(cfg.hidden_dim, cfg.action_dim, vb.pp("head"))?,
            cfg: cfg.clone(),
        })
    }

    pub fn config(&self) -> &ActionConfig {
        &self.cfg
    }

    /// Training: the time rows of every sample of a batch at its own timestep `ts[b]`
    /// (`ts [B]` f64 on the device, 0..1000): `e_a [B, D_a]`, `m_a [B, 1, 6, D_a]` (one
    /// modulation group per sample).
    pub fn step_per_sample(&self, ts: &Tensor) -> Result<ActionStep> {
        let time = self.time.forward_tensor(ts)?;
        Ok(ActionStep { e: time.embedding().clone(), m: time.projection().unsqueeze(1)? })
    }

    /// The 1-D RoPE table of chunks of `horizon` actions (build it once: on a GPU it is an
    /// upload, 16 KB at full size).
    pub fn rope(&self, horizon: usize, device: &candle_core::Device) -> Result<RopeTable> {
        action_rope(self.cfg.head_dim, horizon, device)
    }

    /// The replan condition for `context [B, L, text_dim]`, the video `prefill` cache and
    /// the chunk's RoPE table ([`ActionDit::rope`]; its rows fix the chunk length).
    pub fn condition(&self, context: &Tensor, prefill: PrefillCache, rope: &RopeTable) -> Result<ActionCondition> {
        let (_, pairs) = rope.angles().dims2()?;
        if 2 * pairs != self.cfg.head_dim {
            candle_core::bail!("action RoPE table has {pairs} pairs, the head dim is {}", self.cfg.head_dim);
        }
        let c = self.text_embedding.forward(context)?;
        let cross: Vec<KvCache> = self.blocks.iter().map(|b| b.cross_attn().context_kv(&c)).collect::<Result<_>>()?;
        check_prefill(&prefill, self.blocks.len(), cross.first().map(|kv| &kv.k))?;
        Ok(ActionCondition { context: c, cross, rope: rope.clone(), prefill })
    }
}

impl SplitDit for ActionDit {
    /// Noisy action chunk `[B, S_a, action_dim]` and t (0..1000).
    type Input = StepInput;
    type Condition = ActionCondition;
    type Context = ActionStep;
    /// Velocity `[B, S_a, action_dim]` (f32).
    type Output = Tensor;

    fn num_layers(&self) -> usize {
        self.blocks.len()
    }

    /// `h_0 = action_encoder(a)` (spec §4.2) and the step's time rows.
    fn embed(&self, input: &StepInput, cond: &ActionCondition) -> Result<(Hidden, ActionStep)> {
        let (_, s, a) = input.latent.dims3()?;
        if s != cond.horizon() || a != self.cfg.action_dim {
            candle_core::bail!(
                "action chunk {:?} does not match {} actions × {}",
                input.latent.dims(),
                cond.horizon(),
                self.cfg.action_dim
            );
        }
        let h = self.action_encoder.forward(&input.latent)?.to_dtype(STREAM_DTYPE)?;
        let time = self.time.forward(&[input.t])?;
        let step = ActionStep { e: time.embedding().clone(), m: time.projection().clone() };
        Ok((Hidden::single(Stream::Action, h), step))
    }

    /// Blocks with keys `[K̃_ℓ ; k̃_a]`, values `[Ṽ_ℓ ; v_a]`, all visible (spec §4.4).
    fn blocks(&self, h: Hidden, layers: Range<usize>, step: &ActionStep, cond: &ActionCondition) -> Result<Hidden> {
        check_layer_range(&layers, self.blocks.len())?;
        let mut x = h.into_stream(Stream::Action)?;
        for i in layers {
            x = self.blocks[i]
                .forward(&x, &step.m, &cond.rope, None, Some(&cond.prefill.layers()[i]), &cond.cross[i])?
                .0;
        }
        Ok(Hidden::single(Stream::Action, x))
    }

    /// `â = head(h_L)`.
    fn output(&self, h: Hidden, _: &ActionStep, _: &ActionCondition) -> Result<Tensor> {
        self.head.forward(h.get(Stream::Action)?)?.to_dtype(STREAM_DTYPE)
    }
}
