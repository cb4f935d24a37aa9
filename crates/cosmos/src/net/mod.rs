//! `net`: the Cosmos-Predict2 Video2World DiT `MinimalV1LVGDiT` (spec §3). The module tree and
//! the `VarBuilder` paths follow the checkpoint keys under `net.` exactly.
//!
//! Precision: the compute dtype is the `VarBuilder`'s. F32 is the reference path (the goldens);
//! BF16 mirrors the official bf16 inference (spec §3.6): weights, activations, residual stream,
//! linears, GELU/SiLU and modulation adds in bf16, while these stay in f32 — the LayerNorm
//! statistics, the q/k/time RMSNorms (f32 inside, bf16 out), the RoPE angle table and its
//! application (f32 inside, bf16 out), the timestep sinusoid (of bf16-rounded timesteps), the
//! attention softmax; the output is returned as f32. The RoPE exponent buffers are rounded to
//! bf16 when the config says so ([`RopeBuffers::Bf16`], independent of the compute dtype).

mod adaln;
mod attention;
mod block;
mod final_layer;
mod mlp;
mod t_embedder;
mod x_embedder;

use std::ops::Range;
use std::path::Path;

use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::VarBuilder;
use wamachine_core::checkpoint::{build_strict, Checkpoint, CheckpointError, KeyMap};
use wamachine_core::dit::check_layer_range;
#[cfg(feature = "cuda")]
use wamachine_core::graphs::{fresh, GraphInput};
use wamachine_core::nn::{unpatchify, KvCache, Memo, RmsNorm, RopeAxis, RopeFreqs, RopePairing, RopeTable};
use wamachine_core::{Hidden, SplitDit, Stream};

pub use t_embedder::TimeEmbedding;

use crate::config::{Config, ConfigError, RopeBuffers};
use adaln::AdaLnTable;
pub use adaln::Modulations;
use block::Block;
pub(crate) use block::BlockTrace;
use final_layer::FinalLayer;
use t_embedder::TimestepEmbedder;
use x_embedder::{patch, PatchEmbed};

/// eps of every LayerNorm and RMSNorm (spec §3.5).
const EPS: f64 = 1e-6;

/// RMSNorm computed in f32 whatever the activation dtype, cast back (TransformerEngine's
/// RMSNorm, spec §3.6); the weight is held in f32 (exactly the values of the loaded dtype).
#[derive(Clone, Debug)]
pub(crate) struct RmsNormF32(RmsNorm);

impl RmsNormF32 {
    pub(crate) fn new(dim: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self(RmsNorm::from_weight(vb.get(dim, "weight")?.to_dtype(DType::F32)?, EPS)))
    }

    pub(crate) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.0.forward(&x.to_dtype(DType::F32)?)?.to_dtype(x.dtype())
    }
}

/// The inputs of one DiT forward that change every step (spec §2). The official `fps` input is
/// not one: with fps modulation of the RoPE off it has no effect.
#[derive(Clone, Debug)]
pub struct DitInput {
    /// Preconditioned latent `[B, C, T, H, W]` (any float dtype; cast to the compute dtype).
    pub x: Tensor,
    /// Per-frame noise conditioning `[B, T]` (`c_noise`; 0 on conditioning frames).
    pub timesteps: Tensor,
}

/// Everything a DiT forward needs that is fixed for a replan: the condition-mask and
/// padding-mask input channels, the text keys/values of every block's cross-attention
/// (`L × 2 × [B, H, M, d]`) and the RoPE table of the latent grid. Built once by
/// [`CosmosDit::prepare`]; cloning shares the tensors.
#[derive(Clone, Debug)]
pub struct Condition {
    /// `[B, 2, T, H, W]` in the compute dtype: condition mask, resized padding mask.
    mask_channels: Tensor,
    text_kv: Vec<KvCache>,
    rope: RopeTable,
}

impl Condition {
    /// The RoPE table `[N, d/2]` (f32; the 128-wide angle row of spec §3.1 is `[φ, φ]`).
    pub fn rope(&self) -> &RopeTable {
        &self.rope
    }

    /// `(B, T, H, W)` of the latents this condition accepts.
    pub fn latent_dims(&self) -> Result<(usize, usize, usize, usize)> {
        let (b, _, t, h, w) = self.mask_channels.dims5()?;
        Ok((b, t, h, w))
    }
}

/// Per-forward context produced by `embed` and shared by every segment and the output.
#[derive(Clone, Debug)]
pub struct StepContext {
    time: TimeEmbedding,
    modulations: Modulations,
}

impl StepContext {
    /// The time embedding of this forward (`e`, `SiLU(e)`, the AdaLN-LoRA term).
    pub fn time(&self) -> &TimeEmbedding {
        &self.time
    }
}

#[cfg(feature = "cuda")]
impl GraphInput for Condition {
    fn tensors(&self) -> Vec<&Tensor> {
        let mut t = vec![&self.mask_channels];
        t.extend(self.text_kv.tensors());
        t.extend(self.rope.tensors());
        t
    }
    fn deep_copy(&self) -> Result<Self> {
        Ok(Self {
            mask_channels: fresh(&self.mask_channels)?,
            text_kv: self.text_kv.deep_copy()?,
            rope: self.rope.deep_copy()?,
        })
    }
}

#[cfg(feature = "cuda")]
impl GraphInput for StepContext {
    fn tensors(&self) -> Vec<&Tensor> {
        let t = &self.time;
        vec![&t.sinusoid, &t.emb, &t.emb_silu, &t.adaln_lora, &self.modulations.0]
    }
    fn deep_copy(&self) -> Result<Self> {
        let t = &self.time;
        let time = TimeEmbedding {
            sinusoid: fresh(&t.sinusoid)?,
            emb: fresh(&t.emb)?,
            emb_silu: fresh(&t.emb_silu)?,
            adaln_lora: fresh(&t.adaln_lora)?,
        };
        Ok(Self { time, modulations: Modulations(fresh(&self.modulations.0)?) })
    }
}

/// Loading a model: a bad config or a checkpoint that does not match it.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
}

/// The DiT; implements [`SplitDit`] with one [`Stream::Joint`] hidden state `[B, T, Hp, Wp, D]`.
/// Its output is the raw network output `F` `[B, C, T, H, W]` in f32.
#[derive(Clone, Debug)]
pub struct CosmosDit {
    x_embedder: PatchEmbed,
    t_embedder: TimestepEmbedder,
    t_embedding_norm: RmsNormF32,
    blocks: Vec<Block>,
    adaln: AdaLnTable,
    final_layer: FinalLayer,
    /// The RoPE tables of the patch grids seen so far.
    ropes: Memo<(usize, usize, usize), RopeTable>,
    cfg: Config,
    dtype: DType,
    device: Device,
}

impl CosmosDit {
    /// Builds the net from `vb` (rooted at the `net.` prefix); the compute dtype is `vb.dtype()`
    /// (F32 or BF16).
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::wrap)?;
        let dtype = vb.dtype();
        if !matches!(dtype, DType::F32 | DType::BF16) {
            candle_core::bail!("compute dtype {dtype:?} is not supported (F32 reference or BF16)");
        }
        let blocks = (0..cfg.num_blocks).map(|l| Block::new(cfg, l, vb.pp("blocks").pp(l))).collect::<Result<_>>()?;
        Ok(Self {
            x_embedder: PatchEmbed::new(cfg, vb.pp("x_embedder"))?,
            t_embedder: TimestepEmbedder::new(cfg, vb.pp("t_embedder"))?,
            t_embedding_norm: RmsNormF32::new(cfg.model_channels, vb.pp("t_embedding_norm"))?,
            blocks,
            adaln: AdaLnTable::new(cfg, vb.pp("blocks"))?,
            final_layer: FinalLayer::new(cfg, vb.pp("final_layer"))?,
            ropes: Memo::new(16),
            cfg: cfg.clone(),
            dtype,
            device: vb.device().clone(),
        })
    }

    /// Loads a checkpoint strictly: the official flat `torch.save` pickle (`net.`-prefixed,
    /// e.g. `Cosmos-Policy-LIBERO-Predict2-2B.pt`) or a safetensors file with the same keys,
    /// through [`KeyMap::cosmos_policy`] (TransformerEngine `_extra_state`, the `accum_*`
    /// counters and the recomputed `pos_embedder.*` buffers are the only skips). Weights of
    /// any stored float dtype are cast to `dtype`.
    pub fn load(
        cfg: &Config,
        path: impl AsRef<Path>,
        dtype: DType,
        device: &Device,
    ) -> std::result::Result<Self, LoadError> {
        cfg.validate()?;
        let ckpt = Checkpoint::open(path)?.map(&KeyMap::cosmos_policy())?;
        Ok(build_strict(&ckpt, dtype, device, |vb| Self::new(cfg, vb))?)
    }

    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// The compute dtype.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The replan condition: text context `[B, M, Dc]` (zero-padded, not masked), condition
    /// mask `[B, 1, T, H, W]`, padding mask `[B, 1, H', W']` (nearest-resized to `(H, W)`;
    /// `None` = all zeros, as at LIBERO inference).
    pub fn prepare(&self, text: &Tensor, condition_mask: &Tensor, padding_mask: Option<&Tensor>) -> Result<Condition> {
        let (b, _, dc) = text.dims3()?;
        if dc != self.cfg.crossattn_emb_channels {
            candle_core::bail!("text context has width {dc}, the model expects {}", self.cfg.crossattn_emb_channels);
        }
        let (bm, one, t, h, w) = condition_mask.dims5()?;
        if bm != b || one != 1 {
            candle_core::bail!(
                "condition mask {:?} does not match the text batch {b} as [B, 1, T, H, W]",
                condition_mask.dims()
            );
        }
        let grid = self.grid(t, h, w)?;
        let pad = match padding_mask {
            None => Tensor::zeros((b, 1, t, h, w), DType::F32, &self.device)?,
            Some(p) => {
                let (bp, one, _, _) = p.dims4()?;
                if bp != b || one != 1 {
                    candle_core::bail!("padding mask {:?} is not [{b}, 1, H', W']", p.dims());
                }
                resize_nearest(&p.to_dtype(DType::F32)?, h, w)?.unsqueeze(2)?.broadcast_as((b, 1, t, h, w))?
            }
        };
        let mask_channels = Tensor::cat(&[&condition_mask.to_dtype(DType::F32)?, &pad], 1)?.to_dtype(self.dtype)?;
        let text = text.to_dtype(self.dtype)?;
        let text_kv = self.blocks.iter().map(|blk| blk.cross_attn.context_kv(&text)).collect::<Result<_>>()?;
        Ok(Condition { mask_channels, text_kv, rope: self.rope_table(grid)? })
    }

    /// Patch grid of a `(T, H, W)` latent, checked against the patch and the RoPE buffer sizes.
    fn grid(&self, t: usize, h: usize, w: usize) -> Result<(usize, usize, usize)> {
        let (gt, gh, gw) = patch(&self.cfg).grid(t, h, w)?;
        let p = self.cfg.patch_spatial;
        if gt > self.cfg.max_frames || gh > self.cfg.max_img_h / p || gw > self.cfg.max_img_w / p {
            candle_core::bail!(
                "patch grid {gt}×{gh}×{gw} exceeds the RoPE range {}×{}×{}",
                self.cfg.max_frames,
                self.cfg.max_img_h / p,
                self.cfg.max_img_w / p
            );
        }
        Ok((gt, gh, gw))
    }

    /// 3-D RoPE angles of a patch grid (spec §3.1 step 5): `[t-freqs | h-freqs | w-freqs]` per
    /// token, tokens t-major; rotate-half pairing. Built once per grid.
    pub fn rope_table(&self, grid: (usize, usize, usize)) -> Result<RopeTable> {
        self.ropes.get_or_build(grid, || {
            let s = self.cfg.rope_split();
            let axes = [
                RopeAxis { pairs: s.dim_t / 2, theta: s.theta_t },
                RopeAxis { pairs: s.dim_h / 2, theta: s.theta_h },
                RopeAxis { pairs: s.dim_w / 2, theta: s.theta_w },
            ];
            let freqs = RopeFreqs::F32 { round_exponents_to_bf16: self.cfg.rope_buffers == RopeBuffers::Bf16 };
            RopeTable::grid_3d(axes, grid, freqs, RopePairing::Halves, &self.device)
        })
    }

    /// The time embedding of per-frame timesteps `[B, T]` (spec §3.1 step 4).
    pub fn time_embedding(&self, timesteps: &Tensor) -> Result<TimeEmbedding> {
        t_embedder::time_embedding(
            &self.t_embedder,
            &self.t_embedding_norm,
            timesteps,
            self.cfg.model_channels,
            self.dtype,
        )
    }

    /// Block `l` on the tokens `rows` (u32, flattened `T·Hp·Wp` order) of the joint stream
    /// only; the other tokens keep their input values and serve as keys and values (VLA-Cache).
    pub fn block_rows(
        &self,
        l: usize,
        h: Hidden,
        rows: &Tensor,
        ctx: &StepContext,
        cond: &Condition,
    ) -> Result<Hidden> {
        check_layer_range(&(l..l + 1), self.blocks.len())?;
        let x = h.into_stream(Stream::Joint)?;
        let (_, _, hp, wp, _) = x.dims5()?;
        // each row's latent frame ⌊(r + ½) / (Hp·Wp)⌋, on the device (the half keeps f32 rounding
        // away from the frame boundaries)
        let per_frame = (hp * wp) as f64;
        let frames =
            rows.to_dtype(DType::F32)?.affine(1.0 / per_frame, 0.5 / per_frame)?.floor()?.to_dtype(DType::U32)?;
        let x = self.blocks[l].forward_rows(&x, rows, &frames, &ctx.modulations, &cond.text_kv[l], &cond.rope)?;
        Ok(Hidden::single(Stream::Joint, x))
    }

    /// The self-attention the tokens `rows` pay to every token at the input of block `l`,
    /// averaged over heads and those rows: `[N]` (f32, batch 0).
    pub fn attention_to(
        &self,
        l: usize,
        h: &Hidden,
        rows: &Tensor,
        ctx: &StepContext,
        cond: &Condition,
    ) -> Result<Tensor> {
        check_layer_range(&(l..l + 1), self.blocks.len())?;
        self.blocks[l].attention_to(h.get(Stream::Joint)?, rows, &ctx.modulations, &cond.rope)?.get(0)
    }

    /// Block `l` with its intermediates (golden `dit.block0.*`).
    pub(crate) fn block_traced(
        &self,
        l: usize,
        h: &Tensor,
        ctx: &StepContext,
        cond: &Condition,
    ) -> Result<(Tensor, BlockTrace)> {
        self.blocks[l].forward_traced(h, &ctx.modulations, &cond.text_kv[l], &cond.rope)
    }

    /// Block `l`'s three modulations before the AdaLN-LoRA term, `[B, T, 3D]` each (self-attn,
    /// cross-attn, MLP; golden `dit.block0.adaln_*_raw`).
    pub(crate) fn adaln_raw(&self, l: usize, ctx: &StepContext) -> Result<Vec<Tensor>> {
        let raw = self.adaln.raw(&ctx.time.emb_silu)?;
        (0..3).map(|j| raw.get(3 * l + j)).collect()
    }

    /// Final layer before unpatchify, `[B, T, Hp, Wp, p²·C]` (golden `dit.final_layer.out`).
    pub(crate) fn final_layer_out(&self, h: &Tensor, ctx: &StepContext) -> Result<Tensor> {
        self.final_layer.forward(h, &ctx.time)
    }
}

/// Nearest-neighbour resize of `[B, C, H', W']` to `(h, w)`: source index
/// `min(⌊i·H'/h⌋, H'−1)` with a float32 scale, as torch's `nearest` (spec §3.1 step 1).
fn resize_nearest(x: &Tensor, h: usize, w: usize) -> Result<Tensor> {
    let (_, _, hi, wi) = x.dims4()?;
    let index = |out: usize, inp: usize| -> Result<Tensor> {
        let scale = inp as f32 / out as f32;
        let idx: Vec<u32> = (0..out).map(|i| ((i as f32 * scale).floor() as usize).min(inp - 1) as u32).collect();
        Tensor::new(idx.as_slice(), x.device())
    };
    x.index_select(&index(h, hi)?, 2)?.index_select(&index(w, wi)?, 3)
}

impl SplitDit for CosmosDit {
    type Input = DitInput;
    type Condition = Condition;
    type Context = StepContext;
    type Output = Tensor;

    fn num_layers(&self) -> usize {
        self.blocks.len()
    }

    /// spec §3.1: `[x | condition mask | padding mask]` → patch embedding → `h_0`; the time
    /// embedding of the per-frame timesteps.
    fn embed(&self, input: &DitInput, cond: &Condition) -> Result<(Hidden, StepContext)> {
        let (b, t, h, w) = cond.latent_dims()?;
        let expected = [b, self.cfg.in_channels, t, h, w];
        if input.x.dims() != expected {
            candle_core::bail!("latent {:?} does not match the condition's {expected:?}", input.x.dims());
        }
        if input.timesteps.dims() != [b, t] {
            candle_core::bail!("timesteps {:?} are not [{b}, {t}]", input.timesteps.dims());
        }
        let xin = Tensor::cat(&[&input.x.to_dtype(self.dtype)?, &cond.mask_channels], 1)?;
        let h0 = self.x_embedder.forward(&xin)?;
        let time = self.time_embedding(&input.timesteps)?;
        let modulations = self.adaln.forward(&time.emb_silu, &time.adaln_lora)?;
        Ok((Hidden::single(Stream::Joint, h0), StepContext { time, modulations }))
    }

    fn blocks(&self, h: Hidden, layers: Range<usize>, ctx: &StepContext, cond: &Condition) -> Result<Hidden> {
        check_layer_range(&layers, self.blocks.len())?;
        let mut x = h.into_stream(Stream::Joint)?;
        for l in layers {
            x = self.blocks[l].forward(&x, &ctx.modulations, &cond.text_kv[l], &cond.rope)?;
        }
        Ok(Hidden::single(Stream::Joint, x))
    }

    /// spec §3.3: final layer, unpatchify with the channel fastest, cast to f32.
    fn output(&self, h: Hidden, ctx: &StepContext, _cond: &Condition) -> Result<Tensor> {
        let o = self.final_layer.forward(&h.into_stream(Stream::Joint)?, &ctx.time)?;
        unpatchify(&o, patch(&self.cfg), self.cfg.out_channels)?.to_dtype(DType::F32)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use crate::libero::Layout;
    use wamachine_core::checkpoint::RandomBackend;

    /// A 2-block net on a 3-frame 4 × 4 latent (2 × 2 tokens per frame) and one forward's
    /// context.
    fn small() -> (CosmosDit, DitInput, Condition) {
        let d = &Device::Cpu;
        let mut cfg = Config {
            model_channels: 24,
            num_heads: 2,
            num_blocks: 2,
            adaln_lora_dim: 4,
            crossattn_emb_channels: 8,
            ..Config::libero_2b()
        };
        cfg.layout = Layout {
            latent_frames: 3,
            latent_height: 4,
            latent_width: 4,
            conditioning_frames: 1,
            proprio_frame: None,
            wrist_frame: None,
            primary_frame: None,
            action_frame: 1,
            future_proprio_frame: None,
            future_wrist_frame: None,
            future_primary_frame: None,
            value_frame: None,
            action_chunk: 1,
            action_dim: 1,
            proprio_dim: 1,
        };
        let dit = CosmosDit::new(&cfg, RandomBackend::new(11).var_builder(DType::F32, d)).unwrap();
        let noise = |seed, shape: &[usize]| wamachine_solver::SeededNoise::new(seed).standard_normal(shape, d).unwrap();
        let mask = Tensor::zeros((1, 1, 3, 4, 4), DType::F32, d).unwrap();
        let cond = dit.prepare(&noise(1, &[1, 5, 8]), &mask, None).unwrap();
        let input =
            DitInput { x: noise(2, &[1, 16, 3, 4, 4]), timesteps: Tensor::new(&[[0.2f32, 0.5, 0.7]], d).unwrap() };
        (dit, input, cond)
    }

    /// VLA-Cache's row-subset block: the computed rows equal the full block's, the others keep
    /// their input values; the attention scores are a distribution over the tokens.
    #[test]
    fn block_rows_equal_the_full_block_on_their_rows() {
        let (dit, input, cond) = small();
        let (h, ctx) = dit.embed(&input, &cond).unwrap();
        let rows: Vec<u32> = vec![0, 3, 5, 6, 9, 11];
        let index = Tensor::new(rows.as_slice(), &Device::Cpu).unwrap();
        let full = dit.blocks(h.clone(), 1..2, &ctx, &cond).unwrap().into_stream(Stream::Joint).unwrap();
        let part = dit.block_rows(1, h.clone(), &index, &ctx, &cond).unwrap().into_stream(Stream::Joint).unwrap();
        let flat = |t: &Tensor| t.reshape((12, 24)).unwrap().to_vec2::<f32>().unwrap();
        let (full, part, before) = (flat(&full), flat(&part), flat(h.get(Stream::Joint).unwrap()));
        for r in 0..12 {
            let want = if rows.contains(&(r as u32)) { &full[r] } else { &before[r] };
            let err = want.iter().zip(&part[r]).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            assert!(err < 1e-5, "row {r}: max error {err}");
        }
        let scores = dit.attention_to(0, &h, &index, &ctx, &cond).unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(scores.len(), 12);
        assert!((scores.iter().sum::<f32>() - 1.0).abs() < 1e-5 && scores.iter().all(|s| *s > 0.0));
    }

    #[test]
    fn nearest_resize_takes_every_kth_pixel() {
        // 224 → 28 picks every 8th pixel (spec §3.1 step 1); 3 → 2 picks ⌊i·1.5⌋ = 0, 1
        let x = Tensor::arange(0f32, 16., &Device::Cpu).unwrap().reshape((1, 1, 4, 4)).unwrap();
        let y = resize_nearest(&x, 2, 2).unwrap();
        assert_eq!(y.flatten_all().unwrap().to_vec1::<f32>().unwrap(), vec![0., 2., 8., 10.]);
        let x = Tensor::arange(0f32, 6., &Device::Cpu).unwrap().reshape((1, 1, 2, 3)).unwrap();
        let y = resize_nearest(&x, 2, 2).unwrap();
        assert_eq!(y.flatten_all().unwrap().to_vec1::<f32>().unwrap(), vec![0., 1., 3., 4.]);
    }
}
