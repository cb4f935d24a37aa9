//! The video expert `mot.mixtures.video` (Wan2.2-TI2V-5B DiT, spec §4.1) and its layer-split
//! forward: `embed` (patchify + per-frame time rows), `blocks` (first-frame-causal
//! self-attention), `output` (modulated head + unpatchify), and the t = 0 prefill (§4.4).

use std::ops::Range;

use candle_core::{Device, Module, Result, Tensor};
use candle_nn::VarBuilder;
use wamachine_core::dit::check_layer_range;
#[cfg(feature = "cuda")]
use wamachine_core::graphs::GraphInput;
use wamachine_core::nn::{layer_norm_modulate, patchify, unpatchify, Activation, KvCache, Linear, Patch, RopeTable};
use wamachine_core::{Hidden, SplitDit, Stream};

use crate::block::{grouped, ungrouped, Block, BlockDims};
use crate::cache::PrefillCache;
use crate::config::VideoConfig;
use crate::embedding::{Mlp, TimeEmbedding};
use crate::mask::video_additive_mask;
use crate::model::StepInput;
use crate::rope::video_rope;
use crate::STREAM_DTYPE;

/// `patch_embedding`: Conv3d with kernel = stride = patch, applied as a matmul on patches
/// flattened in (channel, kt, kh, kw) order (spec §4.1).
#[derive(Clone, Debug)]
struct PatchEmbedding {
    proj: Linear,
    patch: Patch,
}

impl PatchEmbedding {
    fn new(cfg: &VideoConfig, vb: VarBuilder) -> Result<Self> {
        let [pt, ph, pw] = cfg.patch_size;
        let weight = vb
            .get((cfg.hidden_dim, cfg.in_dim, pt, ph, pw), "weight")?
            .reshape((cfg.hidden_dim, cfg.in_dim * pt * ph * pw))?;
        let bias = vb.get(cfg.hidden_dim, "bias")?;
        Ok(Self { proj: Linear::from_weights(weight, Some(bias)), patch: Patch { t: pt, h: ph, w: pw } })
    }

    /// `[B, C, T, H, W]` → tokens `[B, S, D]` (f32), frame-major, then row, then column.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let p = patchify(&x.to_dtype(self.proj.dtype())?, self.patch)?;
        let (b, f, h, w, n) = p.dims5()?;
        self.proj.forward(&p.reshape((b, f * h * w, n))?)?.to_dtype(STREAM_DTYPE)
    }
}

/// `head`: `o = head.head(LN(h) ⊙ (1 + c) + s)` with `(s, c) = head.modulation + e` (spec §4.1).
#[derive(Clone, Debug)]
struct Head {
    /// `[2, D]` (row 0 shift, row 1 scale), f32.
    modulation: Tensor,
    head: Linear,
    eps: f64,
}

impl Head {
    fn new(cfg: &VideoConfig, vb: VarBuilder) -> Result<Self> {
        let modulation =
            vb.to_dtype(STREAM_DTYPE).get((1, 2, cfg.hidden_dim), "modulation")?.reshape((2, cfg.hidden_dim))?;
        let head = Linear::new(cfg.hidden_dim, cfg.out_dim * cfg.patch_volume(), vb.pp("head"))?;
        Ok(Self { modulation, head, eps: cfg.eps })
    }

    /// `h [B, S, D]`, `e [F, D]` one time-embedding row per frame → `[B, S, pt·ph·pw·C]` (f32).
    fn forward(&self, h: &Tensor, e: &Tensor) -> Result<Tensor> {
        let frames = e.dim(0)?;
        let m = e.unsqueeze(1)?.broadcast_add(&self.modulation)?;
        let (shift, scale) = (m.narrow(1, 0, 1)?.unsqueeze(0)?, m.narrow(1, 1, 1)?.unsqueeze(0)?);
        let x = ungrouped(&layer_norm_modulate(&grouped(h, frames)?, &shift, &scale, self.eps)?)?;
        self.head.forward(&x)?.to_dtype(STREAM_DTYPE)
    }
}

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
    cfg: VideoConfig,
}

impl VideoDit {
    pub fn new(cfg: &VideoConfig, vb: VarBuilder) -> Result<Self> {
        let dims =
            BlockDims { dim: cfg.hidden_dim, heads: cfg.num_heads, head_dim: cfg.head_dim, ffn_dim: cfg.ffn_dim };
        let blocks =
            (0..cfg.num_layers).map(|i| Block::new(&dims, cfg.eps, vb.pp("blocks").pp(i))).collect::<Result<_>>()?;
        Ok(Self {
            patch_embedding: PatchEmbedding::new(cfg, vb.pp("patch_embedding"))?,
            text_embedding: Mlp::new(cfg.text_dim, cfg.hidden_dim, Activation::GeluTanh, vb.pp("text_embedding"))?,
            time: TimeEmbedding::new(cfg.freq_dim, cfg.hidden_dim, &vb)?,
            blocks,
            head: Head::new(cfg, vb.pp("head"))?,
            cfg: cfg.clone(),
        })
    }

    pub fn config(&self) -> &VideoConfig {
        &self.cfg
    }

    /// The replan condition for `context [B, L, text_dim]` and latents of size `(T, H, W)`.
    pub fn condition(&self, context: &Tensor, latent: (usize, usize, usize)) -> Result<VideoCondition> {
        let device = context.device();
        let grid = self.patch_embedding.patch.grid(latent.0, latent.1, latent.2)?;
        let c = self.text_embedding.forward(context)?;
        let cross = self.blocks.iter().map(|b| b.cross_attn.context_kv(&c)).collect::<Result<_>>()?;
        let tokens = grid.0 * grid.1 * grid.2;
        let (e0, m0) = self.time.forward(&[0.0], device)?;
        Ok(VideoCondition {
            context: c,
            cross,
            rope: video_rope(self.cfg.head_dim, grid, device)?,
            mask: video_additive_mask(tokens, grid.1 * grid.2, device)?,
            latent,
            grid,
            e0,
            m0,
        })
    }

    /// The per-frame time rows of a forward at timestep `t` (frame 0 at t = 0).
    fn step(&self, t: f64, cond: &VideoCondition, device: &Device) -> Result<VideoStep> {
        let frames = cond.grid.0;
        let (et, mt) = if t == 0.0 { (cond.e0.clone(), cond.m0.clone()) } else { self.time.forward(&[t], device)? };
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
        self.head.forward(h.get(Stream::Video)?, &step.e)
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
        Ok((Hidden::single(Stream::Video, tokens), self.step(input.t, cond, input.latent.device())?))
    }

    fn blocks(&self, h: Hidden, layers: Range<usize>, step: &VideoStep, cond: &VideoCondition) -> Result<Hidden> {
        self.run_blocks(h, layers, step, cond, None)
    }

    /// Head + unpatchify → `v̂ [B, C, T, H, W]`.
    fn output(&self, h: Hidden, step: &VideoStep, cond: &VideoCondition) -> Result<Tensor> {
        let o = self.head_tokens(&h, step)?;
        let (b, _, n) = o.dims3()?;
        let (f, gh, gw) = cond.grid;
        unpatchify(&o.reshape((b, f, gh, gw, n))?, self.patch_embedding.patch, self.cfg.out_dim)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::DType;
    use std::collections::HashMap;

    fn t(n: usize, shape: &[usize], salt: f64) -> Tensor {
        let v: Vec<f32> = (0..n).map(|i| ((i as f64 * 0.37 + salt).sin()) as f32).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    fn cfg() -> VideoConfig {
        VideoConfig {
            num_layers: 1,
            hidden_dim: 3,
            num_heads: 1,
            head_dim: 6,
            ffn_dim: 4,
            freq_dim: 4,
            text_dim: 2,
            in_dim: 2,
            out_dim: 2,
            patch_size: [1, 2, 2],
            eps: 1e-6,
        }
    }

    #[test]
    fn patch_embedding_is_the_strided_conv() {
        // token (f, i, j) = W · vec(x[:, f, 2i:2i+2, 2j:2j+2]) + b, flattened (c, kt, kh, kw)
        let (w, b, x) = (t(3 * 8, &[3, 2, 1, 2, 2], 0.1), t(3, &[3], 0.2), t(2 * 2 * 4 * 6, &[1, 2, 2, 4, 6], 0.3));
        let vb = VarBuilder::from_tensors(
            HashMap::from([("weight".to_string(), w.clone()), ("bias".to_string(), b.clone())]),
            DType::F32,
            &Device::Cpu,
        );
        let pe = PatchEmbedding::new(&cfg(), vb).unwrap();
        let got = pe.forward(&x).unwrap().squeeze(0).unwrap().to_vec2::<f32>().unwrap();
        assert_eq!(got.len(), 2 * 2 * 3);
        let (w, b, x) = (
            w.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            b.to_vec1::<f32>().unwrap(),
            x.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        );
        let xi = |c: usize, f: usize, r: usize, col: usize| x[((c * 2 + f) * 4 + r) * 6 + col] as f64;
        for (f, i, j) in [(0, 0, 0), (1, 1, 2), (0, 1, 1)] {
            let token = (f * 2 + i) * 3 + j;
            for o in 0..3 {
                let mut acc = b[o] as f64;
                for c in 0..2 {
                    for (kh, kw) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
                        acc += w[o * 8 + c * 4 + kh * 2 + kw] as f64 * xi(c, f, 2 * i + kh, 2 * j + kw);
                    }
                }
                assert!((got[token][o] as f64 - acc).abs() < 1e-6, "token {token} out {o}");
            }
        }
    }

    #[test]
    fn head_uses_one_time_row_per_frame() {
        // o = head(LN(h) ⊙ (1 + c) + s), (s, c) = head.modulation + e_frame
        let (m, hw, hb) = (t(6, &[1, 2, 3], 0.5), t(8 * 3, &[8, 3], 0.6), t(8, &[8], 0.7));
        let ws = HashMap::from([
            ("modulation".to_string(), m.clone()),
            ("head.weight".to_string(), hw.clone()),
            ("head.bias".to_string(), hb.clone()),
        ]);
        let head = Head::new(&cfg(), VarBuilder::from_tensors(ws, DType::F32, &Device::Cpu)).unwrap();
        let (h, e) = (t(4 * 3, &[1, 4, 3], 0.8), t(2 * 3, &[2, 3], 0.9));
        let got = head.forward(&h, &e).unwrap().squeeze(0).unwrap().to_vec2::<f32>().unwrap();
        let v = |x: &Tensor| x.flatten_all().unwrap().to_dtype(DType::F64).unwrap().to_vec1::<f64>().unwrap();
        let (m, hw, hb, h, e) = (v(&m), v(&hw), v(&hb), v(&h), v(&e));
        for tok in 0..4 {
            let f = tok / 2; // 2 tokens per frame
            let row = &h[tok * 3..tok * 3 + 3];
            let mean = row.iter().sum::<f64>() / 3.0;
            let var = row.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / 3.0;
            let y: Vec<f64> = (0..3)
                .map(|j| (row[j] - mean) / (var + 1e-6).sqrt() * (1.0 + m[3 + j] + e[f * 3 + j]) + m[j] + e[f * 3 + j])
                .collect();
            for o in 0..8 {
                let want = hb[o] + (0..3).map(|j| hw[o * 3 + j] * y[j]).sum::<f64>();
                assert!((got[tok][o] as f64 - want).abs() < 1e-5, "token {tok} out {o}");
            }
        }
    }
}
