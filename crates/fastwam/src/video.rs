//! The video expert `mot.mixtures.video` (Wan2.2-TI2V-5B DiT, spec §4.1) and its layer-split
//! forward: `embed` (patchify + per-frame time rows), `blocks` (first-frame-causal
//! self-attention), `output` (modulated head + unpatchify), and the t = 0 prefill (§4.4).

use std::ops::Range;

use candle_core::{Device, Module, Result, Tensor};
use candle_nn::VarBuilder;
use wamachine_core::dit::check_layer_range;
#[cfg(feature = "cuda")]
use wamachine_core::graphs::GraphInput;
use wamachine_core::nn::wan::{Block, BlockDims, Head, Mlp, PatchEmbedding, TimeEmbedding};
use wamachine_core::nn::{unpatchify, Activation, KvCache, Memo, Patch, RopeTable};
use wamachine_core::{Hidden, SplitDit, Stream};

use crate::cache::PrefillCache;
use crate::config::VideoConfig;
use crate::mask::video_additive_mask;
use crate::model::StepInput;
use crate::rope::video_rope;
use crate::STREAM_DTYPE;

/// What the video expert needs that is fixed for a replan: the embedded context and every
/// layer's cross-attention K/V, the 3-D RoPE table and first-frame-causal mask of the latent
/// grid, and the time rows at t = 0 (the clean frame 0 of every step, and the prefill).
#[derive(Clone, Debug)]
pub struct VideoCondition {
    context: Tensor,
    cross: Vec<KvCache>,
    rope: RopeTable,
    mask: Option<Tensor>,
    latent: (usize, usize, usize),
    grid: (usize, usize, usize),
    e0: Tensor,
    m0: Tensor,
}

impl VideoCondition {
    /// `c_v = text_embedding(ctx)` `[B, L, D]` (compute dtype).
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

    /// Latent `(T, H, W)` the condition was built for.
    pub fn latent_size(&self) -> (usize, usize, usize) {
        self.latent
    }

    /// Patch grid `(F, H_g, W_g)`.
    pub fn grid(&self) -> (usize, usize, usize) {
        self.grid
    }

    /// Video tokens S.
    pub fn tokens(&self) -> usize {
        self.grid.0 * self.grid.1 * self.grid.2
    }

    /// Tokens per latent frame `H_g · W_g`.
    pub fn tokens_per_frame(&self) -> usize {
        self.grid.1 * self.grid.2
    }
}

/// Per-forward context of the video expert: one time row per latent frame (frame 0 at t = 0,
/// the others at the step's t — the two distinct rows of spec §4.1).
#[derive(Clone, Debug)]
pub struct VideoStep {
    frame_timesteps: Vec<f64>,
    /// `e_v` per frame `[F, D]`, f32.
    e: Tensor,
    /// `m_v` per frame `[F, 6, D]`, f32.
    m: Tensor,
    tokens_per_frame: usize,
}

impl VideoStep {
    /// Timestep of every latent frame (0 for frame 0).
    pub fn frame_timesteps(&self) -> &[f64] {
        &self.frame_timesteps
    }

    /// Time embedding per frame `[F, D]`.
    pub fn time_embedding(&self) -> &Tensor {
        &self.e
    }

    /// Modulation per frame `[F, 6, D]`.
    pub fn modulation(&self) -> &Tensor {
        &self.m
    }

    /// Per-token timesteps `[1, S]` (f32) as the official code embeds them.
    pub fn token_timesteps(&self, device: &Device) -> Result<Tensor> {
        let ts: Vec<f32> =
            self.frame_timesteps.iter().flat_map(|&t| std::iter::repeat_n(t as f32, self.tokens_per_frame)).collect();
        let n = ts.len();
        Tensor::from_vec(ts, (1, n), device)
    }

    /// `e_v` per token `[1, S, D]`.
    pub fn token_time_embedding(&self) -> Result<Tensor> {
        per_token(&self.e, self.tokens_per_frame)
    }

    /// `m_v` per token `[1, S, 6, D]`.
    pub fn token_modulation(&self) -> Result<Tensor> {
        let (f, six, d) = self.m.dims3()?;
        per_token(&self.m.reshape((f, six * d))?, self.tokens_per_frame)?.reshape((
            1,
            f * self.tokens_per_frame,
            six,
            d,
        ))
    }
}

#[cfg(feature = "cuda")]
impl GraphInput for VideoStep {
    fn tensors(&self) -> Vec<&Tensor> {
        vec![&self.e, &self.m]
    }
    fn deep_copy(&self) -> Result<Self> {
        use wamachine_core::graphs::fresh;
        Ok(Self { e: fresh(&self.e)?, m: fresh(&self.m)?, ..self.clone() })
    }
}

#[cfg(feature = "cuda")]
impl GraphInput for VideoCondition {
    fn tensors(&self) -> Vec<&Tensor> {
        let mut t = vec![&self.context, &self.e0, &self.m0];
        t.extend(self.cross.tensors());
        t.extend(self.rope.tensors());
        t.extend(self.mask.tensors());
        t
    }
    fn deep_copy(&self) -> Result<Self> {
        use wamachine_core::graphs::fresh;
        Ok(Self {
            context: fresh(&self.context)?,
            cross: self.cross.deep_copy()?,
            rope: self.rope.deep_copy()?,
            mask: self.mask.deep_copy()?,
            latent: self.latent,
            grid: self.grid,
            e0: fresh(&self.e0)?,
            m0: fresh(&self.m0)?,
        })
    }
}

/// `[F, N]` rows repeated for each of `per_frame` tokens → `[1, F·per_frame, N]`.
fn per_token(rows: &Tensor, per_frame: usize) -> Result<Tensor> {
    let (f, n) = rows.dims2()?;
    rows.unsqueeze(1)?.broadcast_as((f, per_frame, n))?.reshape((1, f * per_frame, n))
}

/// `mot.mixtures.video`: the Wan2.2 video DiT.
#[derive(Clone, Debug)]
pub struct VideoDit {
    patch_embedding: PatchEmbedding,
    text_embedding: Mlp,
    time: TimeEmbedding,
    blocks: Vec<Block>,
    head: Head,
    /// The RoPE table and attention mask of every patch grid seen so far.
    grid_tables: Memo<(usize, usize, usize), (RopeTable, Option<Tensor>)>,
    cfg: VideoConfig,
}

impl VideoDit {
    pub fn new(cfg: &VideoConfig, vb: VarBuilder) -> Result<Self> {
        let dims =
            BlockDims { dim: cfg.hidden_dim, heads: cfg.num_heads, head_dim: cfg.head_dim, ffn_dim: cfg.ffn_dim };
        let blocks =
            (0..cfg.num_layers).map(|i| Block::new(&dims, cfg.eps, vb.pp("blocks").pp(i))).collect::<Result<_>>()?;
        let [t, h, w] = cfg.patch_size;
        let patch = Patch { t, h, w };
        Ok(Self {
            patch_embedding: PatchEmbedding::new(cfg.in_dim, cfg.hidden_dim, patch, vb.pp("patch_embedding"))?,
            text_embedding: Mlp::new(cfg.text_dim, cfg.hidden_dim, Activation::GeluTanh, vb.pp("text_embedding"))?,
            time: TimeEmbedding::new(cfg.freq_dim, cfg.hidden_dim, vb.clone())?,
            blocks,
            head: Head::new(cfg.hidden_dim, cfg.out_dim * cfg.patch_volume(), cfg.eps, "head", vb.pp("head"))?,
            grid_tables: Memo::new(16),
            cfg: cfg.clone(),
        })
    }

    pub fn config(&self) -> &VideoConfig {
        &self.cfg
    }

    /// The replan condition for `context [B, L, text_dim]` and latents of size `(T, H, W)`.
    pub fn condition(&self, context: &Tensor, latent: (usize, usize, usize)) -> Result<VideoCondition> {
        let device = context.device();
        let grid = self.patch_embedding.patch().grid(latent.0, latent.1, latent.2)?;
        let c = self.text_embedding.forward(context)?;
        let cross = self.blocks.iter().map(|b| b.cross_attn().context_kv(&c)).collect::<Result<_>>()?;
        let (rope, mask) = self.grid_tables.get_or_build(grid, || {
            let tokens = grid.0 * grid.1 * grid.2;
            Ok((video_rope(self.cfg.head_dim, grid, device)?, video_additive_mask(tokens, grid.1 * grid.2, device)?))
        })?;
        let t0 = self.time.forward(&[0.0])?;
        Ok(VideoCondition {
            context: c,
            cross,
            rope,
            mask,
            latent,
            grid,
            e0: t0.embedding().clone(),
            m0: t0.projection().clone(),
        })
    }

    /// The per-frame time rows of a forward at timestep `t` (frame 0 at t = 0).
    fn step(&self, t: f64, cond: &VideoCondition) -> Result<VideoStep> {
        let frames = cond.grid.0;
        let (et, mt) = if t == 0.0 {
            (cond.e0.clone(), cond.m0.clone())
        } else {
            let time = self.time.forward(&[t])?;
            (time.embedding().clone(), time.projection().clone())
        };
        let d = self.cfg.hidden_dim;
        let (e, m) = if frames == 1 {
            (cond.e0.clone(), cond.m0.clone())
        } else {
            let e = Tensor::cat(&[&cond.e0, &et.broadcast_as((frames - 1, d))?.contiguous()?], 0)?;
            let m = Tensor::cat(&[&cond.m0, &mt.broadcast_as((frames - 1, 6, d))?.contiguous()?], 0)?;
            (e, m)
        };
        let frame_timesteps = (0..frames).map(|f| if f == 0 { 0.0 } else { t }).collect();
        Ok(VideoStep { frame_timesteps, e, m, tokens_per_frame: cond.tokens_per_frame() })
    }

    /// Training: the per-frame time rows of every sample of a batch at its own timestep
    /// `ts[b]` (`ts [B]` f64 on the device, 0..1000; frame 0 at t = 0): `e_v [B, F, D]`,
    /// `m_v [B, F, 6, D]`; no `frame_timesteps`.
    pub fn step_per_sample(&self, ts: &Tensor, cond: &VideoCondition) -> Result<VideoStep> {
        let (b, frames, d) = (ts.elem_count(), cond.grid.0, self.cfg.hidden_dim);
        let time = self.time.forward_tensor(ts)?;
        let e0 = cond.e0.unsqueeze(0)?.broadcast_as((b, 1, d))?;
        let m0 = cond.m0.unsqueeze(0)?.broadcast_as((b, 1, 6, d))?;
        let (e, m) = if frames == 1 {
            (e0.contiguous()?, m0.contiguous()?)
        } else {
            let e = time.embedding().unsqueeze(1)?.broadcast_as((b, frames - 1, d))?;
            let m = time.projection().unsqueeze(1)?.broadcast_as((b, frames - 1, 6, d))?;
            (Tensor::cat(&[&e0, &e], 1)?, Tensor::cat(&[&m0, &m], 1)?)
        };
        Ok(VideoStep { frame_timesteps: Vec::new(), e, m, tokens_per_frame: cond.tokens_per_frame() })
    }

    /// Runs blocks `layers` on `h`, pushing each block's `(k̃, v)` into `kv` when given.
    fn run_blocks(
        &self,
        h: Hidden,
        layers: Range<usize>,
        step: &VideoStep,
        cond: &VideoCondition,
        mut kv: Option<&mut Vec<KvCache>>,
    ) -> Result<Hidden> {
        check_layer_range(&layers, self.blocks.len())?;
        let mut x = h.into_stream(Stream::Video)?;
        for i in layers {
            let (y, own) = self.blocks[i].forward(&x, &step.m, &cond.rope, cond.mask.as_ref(), None, &cond.cross[i])?;
            if let Some(kv) = kv.as_deref_mut() {
                kv.push(own.compact()?);
            }
            x = y;
        }
        Ok(Hidden::single(Stream::Video, x))
    }

    /// [`SplitDit::blocks`] that also returns the `(k̃_ℓ, v_ℓ)` of every block run — the
    /// cache entries of a prefill pass (spec §4.4), with its hidden states.
    pub fn blocks_with_kv(
        &self,
        h: Hidden,
        layers: Range<usize>,
        step: &VideoStep,
        cond: &VideoCondition,
    ) -> Result<(Hidden, Vec<KvCache>)> {
        let mut kv = Vec::with_capacity(layers.len());
        let h = self.run_blocks(h, layers, step, cond, Some(&mut kv))?;
        Ok((h, kv))
    }

    /// Head output per token `[B, S, pt·ph·pw·C]` (channel fastest), before unpatchify.
    pub fn head_tokens(&self, h: &Hidden, step: &VideoStep) -> Result<Tensor> {
        self.head.forward(h.get(Stream::Video)?, &step.e)?.to_dtype(STREAM_DTYPE)
    }

    /// The prefill (spec §4.4): the video expert at t = 0 on every token of the final video
    /// latent, keeping each layer's `(K̃_ℓ, Ṽ_ℓ)` from that layer's input `h^P_ℓ`. The head and
    /// the post-attention part of the last block (unused) are not evaluated.
    pub fn prefill(&self, latent: &Tensor, cond: &VideoCondition) -> Result<PrefillCache> {
        let (h, step) = self.embed(&StepInput { latent: latent.clone(), t: 0.0 }, cond)?;
        self.prefill_blocks(h, &step, cond)
    }

    /// [`Self::prefill`] with its blocks replayed as the CUDA graph `"prefill"` of `graphs` (the
    /// video steps' graphs: the same input buffers); the cache is in fresh buffers.
    #[cfg(feature = "cuda")]
    pub fn prefill_graphed(
        &self,
        graphs: &wamachine_core::graphs::BlockGraphs<VideoStep, VideoCondition>,
        latent: &Tensor,
        cond: &VideoCondition,
    ) -> Result<PrefillCache> {
        let (h, step) = self.embed(&StepInput { latent: latent.clone(), t: 0.0 }, cond)?;
        let kv = graphs.run_pass("prefill", &h, &step, cond, |h, s, c| {
            Ok(self.prefill_blocks(h, s, c)?.tensors().into_iter().cloned().collect())
        })?;
        PrefillCache::from_tensors(kv)
    }

    /// The blocks of [`Self::prefill`] from its embedded latent `h` and t = 0 `step`.
    fn prefill_blocks(&self, h: Hidden, step: &VideoStep, cond: &VideoCondition) -> Result<PrefillCache> {
        let last = self.blocks.len() - 1;
        let mut layers = Vec::with_capacity(self.blocks.len());
        let h = self.run_blocks(h, 0..last, step, cond, Some(&mut layers))?;
        layers.push(self.blocks[last].self_kv(h.get(Stream::Video)?, &step.m, &cond.rope)?.compact()?);
        Ok(PrefillCache::new(layers))
    }
}

impl SplitDit for VideoDit {
    /// Video latent `[B, C, T, H, W]` (frame 0 = the clean observation latent) and t (0..1000).
    type Input = StepInput;
    type Condition = VideoCondition;
    type Context = VideoStep;
    /// Velocity `[B, C, T, H, W]` (f32).
    type Output = Tensor;

    fn num_layers(&self) -> usize {
        self.blocks.len()
    }

    /// `h_0 = Patchify(x)` (spec §4.1) and the per-frame time rows.
    fn embed(&self, input: &StepInput, cond: &VideoCondition) -> Result<(Hidden, VideoStep)> {
        let (_, c, t, h, w) = input.latent.dims5()?;
        if c != self.cfg.in_dim || (t, h, w) != cond.latent {
            candle_core::bail!(
                "video latent {:?} does not match the condition's {} × {:?}",
                input.latent.dims(),
                self.cfg.in_dim,
                cond.latent
            );
        }
        let tokens = self.patch_embedding.forward(&input.latent)?;
        Ok((Hidden::single(Stream::Video, tokens), self.step(input.t, cond)?))
    }

    fn blocks(&self, h: Hidden, layers: Range<usize>, step: &VideoStep, cond: &VideoCondition) -> Result<Hidden> {
        self.run_blocks(h, layers, step, cond, None)
    }

    /// Head + unpatchify → `v̂ [B, C, T, H, W]`.
    fn output(&self, h: Hidden, step: &VideoStep, cond: &VideoCondition) -> Result<Tensor> {
        let o = self.head_tokens(&h, step)?;
        let (b, _, n) = o.dims3()?;
        let (f, gh, gw) = cond.grid;
        unpatchify(&o.reshape((b, f, gh, gw, n))?, self.patch_embedding.patch(), self.cfg.out_dim)
    }
}
