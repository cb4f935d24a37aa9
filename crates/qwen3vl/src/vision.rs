//! The vision tower (HF `Qwen3VLVisionModel`, key tree `model.visual.*`): Conv3d patch
//! embedding, learned position table resampled to the grid, 2-D rotary pre-LN ViT blocks with
//! attention inside each image, the 2×2 patch merger and the DeepStack mergers.
//!
//! Patches arrive in merge-block order (t, h/m, w/m, m, m) — the order of the processor's
//! `pixel_values` — so the mergers group m² consecutive rows.

use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::{Linear, VarBuilder};
use wamachine_core::nn::{attention, Activation, LayerNorm};

use crate::config::VisionConfig;
use crate::position::Grid;
use crate::tap::{Probe, Tap};

/// LayerNorm eps of every vision norm (HF hard-codes 1e-6).
const LN_EPS: f64 = 1e-6;
/// Base of the vision rotary frequencies (HF `Qwen3VLVisionRotaryEmbedding`).
const ROPE_THETA: f32 = 10000.0;

/// Conv3d with kernel = stride = (temporal, patch, patch) on one flattened patch per row, i.e. a
/// linear map of the `C·T·P·P` features (the weight's flatten order) plus bias.
#[derive(Clone, Debug)]
pub struct PatchEmbed {
    proj: Linear,
}

impl PatchEmbed {
    pub fn new(cfg: &VisionConfig, vb: VarBuilder) -> Result<Self> {
        let vb = vb.pp("proj");
        let (c, t, p) = (cfg.in_channels, cfg.temporal_patch_size, cfg.patch_size);
        let weight = vb.get((cfg.hidden_size, c, t, p, p), "weight")?.reshape((cfg.hidden_size, c * t * p * p))?;
        let bias = vb.get(cfg.hidden_size, "bias")?;
        Ok(Self { proj: Linear::new(weight, Some(bias)) })
    }
}

impl Module for PatchEmbed {
    /// `[N, C·T·P·P]` → `[N, hidden]`.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.proj.forward(x)
    }
}

/// Rotation angles and the attention spans of one batch of images.
#[derive(Clone, Debug)]
pub struct VisionRope {
    /// `[N, head_dim/2]` angles = [row freqs | col freqs] per patch (f32, HF `rot_pos_emb`).
    angles: Tensor,
    cos: Tensor,
    sin: Tensor,
    /// Patch ranges of the images (attention stays inside one image frame; HF `cu_seqlens`).
    spans: Vec<(usize, usize)>,
}

impl VisionRope {
    pub fn angles(&self) -> &Tensor {
        &self.angles
    }
}

/// `q·k` attention with a fused qkv projection and 2-D rotary q/k.
#[derive(Clone, Debug)]
pub struct VisionAttention {
    qkv: Linear,
    proj: Linear,
    num_heads: usize,
}

impl VisionAttention {
    pub fn new(cfg: &VisionConfig, vb: VarBuilder) -> Result<Self> {
        let h = cfg.hidden_size;
        Ok(Self {
            qkv: candle_nn::linear(h, 3 * h, vb.pp("qkv"))?,
            proj: candle_nn::linear(h, h, vb.pp("proj"))?,
            num_heads: cfg.num_heads,
        })
    }

    /// `[N, hidden]` → `[N, hidden]`; rotary applied in f32 (as HF does), softmax in f32.
    pub fn forward(&self, x: &Tensor, rope: &VisionRope) -> Result<Tensor> {
        let (n, hidden) = x.dims2()?;
        let d = hidden / self.num_heads;
        // [N, 3, H, d] → 3 × [1, H, N, d]
        let qkv = self.qkv.forward(x)?.reshape((n, 3, self.num_heads, d))?.permute((1, 2, 0, 3))?;
        let head = |i: usize| qkv.get(i)?.unsqueeze(0)?.contiguous();
        let rotate = |t: Tensor| -> Result<Tensor> {
            candle_nn::rotary_emb::rope(&t.to_dtype(DType::F32)?, &rope.cos, &rope.sin)?.to_dtype(x.dtype())
        };
        let (q, k, v) = (rotate(head(0)?)?, rotate(head(1)?)?, head(2)?);
        let scale = 1.0 / (d as f64).sqrt();
        let out = if rope.spans.len() == 1 {
            attention(&q, &k, &v, None, scale)?
        } else {
            let chunks = rope
                .spans
                .iter()
                .map(|&(s, e)| {
                    attention(&q.narrow(2, s, e - s)?, &k.narrow(2, s, e - s)?, &v.narrow(2, s, e - s)?, None, scale)
                })
                .collect::<Result<Vec<_>>>()?;
            Tensor::cat(&chunks, 2)?
        };
        // [1, H, N, d] → [N, H·d]
        self.proj.forward(&out.squeeze(0)?.transpose(0, 1)?.reshape((n, hidden))?)
    }
}

/// `fc2(act(fc1 x))`.
#[derive(Clone, Debug)]
pub struct VisionMlp {
    fc1: Linear,
    fc2: Linear,
    act: Activation,
}

impl VisionMlp {
    pub fn new(cfg: &VisionConfig, vb: VarBuilder) -> Result<Self> {
        let (h, i) = (cfg.hidden_size, cfg.intermediate_size);
        Ok(Self {
            fc1: candle_nn::linear(h, i, vb.pp("linear_fc1"))?,
            fc2: candle_nn::linear(i, h, vb.pp("linear_fc2"))?,
            act: cfg.hidden_act,
        })
    }
}

impl Module for VisionMlp {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&self.act.forward(&self.fc1.forward(x)?)?)
    }
}

/// Pre-LN block: `x + attn(LN1 x)`, then `x + MLP(LN2 x)`.
#[derive(Clone, Debug)]
pub struct VisionBlock {
    norm1: LayerNorm,
    norm2: LayerNorm,
    attn: VisionAttention,
    mlp: VisionMlp,
}

impl VisionBlock {
    pub fn new(cfg: &VisionConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            norm1: LayerNorm::new(cfg.hidden_size, LN_EPS, vb.pp("norm1"))?,
            norm2: LayerNorm::new(cfg.hidden_size, LN_EPS, vb.pp("norm2"))?,
            attn: VisionAttention::new(cfg, vb.pp("attn"))?,
            mlp: VisionMlp::new(cfg, vb.pp("mlp"))?,
        })
    }

    pub fn forward(&self, x: &Tensor, rope: &VisionRope) -> Result<Tensor> {
        let x = (x + self.attn.forward(&self.norm1.forward(x)?, rope)?)?;
        &x + self.mlp.forward(&self.norm2.forward(&x)?)?
    }
}

/// Where a merger normalizes: before the m² grouping (the final merger, LN over the vision
/// width) or after it (DeepStack mergers, LN over m²·width).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MergerNorm {
    PreShuffle,
    PostShuffle,
}

/// LN, group m² consecutive patches, `fc2(GELU(fc1 ·))` with the exact (erf) GELU (HF `nn.GELU()`).
#[derive(Clone, Debug)]
pub struct PatchMerger {
    norm: LayerNorm,
    placement: MergerNorm,
    fc1: Linear,
    fc2: Linear,
    merged: usize,
}

impl PatchMerger {
    pub fn new(cfg: &VisionConfig, placement: MergerNorm, vb: VarBuilder) -> Result<Self> {
        let merged = cfg.merged_hidden_size();
        let norm_dim = match placement {
            MergerNorm::PreShuffle => cfg.hidden_size,
            MergerNorm::PostShuffle => merged,
        };
        Ok(Self {
            norm: LayerNorm::new(norm_dim, LN_EPS, vb.pp("norm"))?,
            placement,
            fc1: candle_nn::linear(merged, merged, vb.pp("linear_fc1"))?,
            fc2: candle_nn::linear(merged, cfg.out_hidden_size, vb.pp("linear_fc2"))?,
            merged,
        })
    }
}

impl Module for PatchMerger {
    /// `[N, hidden]` (merge-block order) → `[N/m², out_hidden]`.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let grouped = x.elem_count() / self.merged;
        let x = match self.placement {
            MergerNorm::PreShuffle => self.norm.forward(x)?.reshape((grouped, self.merged))?,
            MergerNorm::PostShuffle => self.norm.forward(&x.reshape((grouped, self.merged))?)?,
        };
        self.fc2.forward(&self.fc1.forward(&x)?.gelu_erf()?)
    }
}

/// The vision tower's result for a batch of images.
#[derive(Clone, Debug)]
pub struct VisionOutput {
    /// `[n_tokens, out_hidden]`: one row per image token, images in order.
    pub image_embeds: Tensor,
    /// One `[n_tokens, out_hidden]` per DeepStack merger, in vision-block order (entry j is added
    /// after text layer j).
    pub deepstack: Vec<Tensor>,
}

/// HF `Qwen3VLVisionModel`.
#[derive(Clone, Debug)]
pub struct VisionModel {
    patch_embed: PatchEmbed,
    pos_embed: Tensor,
    blocks: Vec<VisionBlock>,
    merger: PatchMerger,
    deepstack_mergers: Vec<PatchMerger>,
    cfg: VisionConfig,
}

impl VisionModel {
    pub fn new(cfg: &VisionConfig, vb: VarBuilder) -> Result<Self> {
        let blocks =
            (0..cfg.depth).map(|i| VisionBlock::new(cfg, vb.pp(format!("blocks.{i}")))).collect::<Result<_>>()?;
        let deepstack_mergers = (0..cfg.deepstack_visual_indexes.len())
            .map(|i| PatchMerger::new(cfg, MergerNorm::PostShuffle, vb.pp(format!("deepstack_merger_list.{i}"))))
            .collect::<Result<_>>()?;
        Ok(Self {
            patch_embed: PatchEmbed::new(cfg, vb.pp("patch_embed"))?,
            pos_embed: vb.pp("pos_embed").get((cfg.num_position_embeddings, cfg.hidden_size), "weight")?,
            blocks,
            merger: PatchMerger::new(cfg, MergerNorm::PreShuffle, vb.pp("merger"))?,
            deepstack_mergers,
            cfg: cfg.clone(),
        })
    }

    pub fn config(&self) -> &VisionConfig {
        &self.cfg
    }

    pub fn dtype(&self) -> DType {
        self.pos_embed.dtype()
    }

    pub fn device(&self) -> &Device {
        self.pos_embed.device()
    }

    /// Learned position table bilinearly resampled to each grid (HF `fast_pos_embed_interpolate`),
    /// `[N, hidden]` in merge-block order: patch (h, w) samples the side×side table at
    /// `linspace(0, side − 1, H)[h]`, `linspace(0, side − 1, W)[w]` (torch's f32 linspace) with
    /// weights `(1 − dh)(1 − dw)`, `(1 − dh)dw`, `dh(1 − dw)`, `dh·dw` of the rows
    /// (⌊h⌋, ⌊w⌋), (⌊h⌋, ⌊w⌋+1), (⌊h⌋+1, ⌊w⌋), (⌊h⌋+1, ⌊w⌋+1) (clamped), summed in that order.
    pub fn pos_embeds(&self, grids: &[Grid]) -> Result<Tensor> {
        let side = self.cfg.num_grid_per_side();
        let m = self.cfg.spatial_merge_size;
        let mut idx: [Vec<u32>; 4] = Default::default();
        let mut wts: [Vec<f32>; 4] = Default::default();
        for g in grids {
            let (hs, ws) = (linspace(side, g.h), linspace(side, g.w));
            let corner = |v: f32| {
                let lo = v as usize; // truncation, as `.int()`
                (lo, (lo + 1).min(side - 1), v - lo as f32)
            };
            for _ in 0..g.t {
                for bh in 0..g.h / m {
                    for bw in 0..g.w / m {
                        for ih in 0..m {
                            for iw in 0..m {
                                let (h0, h1, dh) = corner(hs[bh * m + ih]);
                                let (w0, w1, dw) = corner(ws[bw * m + iw]);
                                let rows = [h0 * side + w0, h0 * side + w1, h1 * side + w0, h1 * side + w1];
                                let weights = [(1.0 - dh) * (1.0 - dw), (1.0 - dh) * dw, dh * (1.0 - dw), dh * dw];
                                for c in 0..4 {
                                    idx[c].push(rows[c] as u32);
                                    wts[c].push(weights[c]);
                                }
                            }
                        }
                    }
                }
            }
        }
        let n = idx[0].len();
        let device = self.device();
        let mut sum: Option<Tensor> = None;
        for (i, w) in idx.into_iter().zip(wts) {
            let rows = self.pos_embed.index_select(&Tensor::from_vec(i, n, device)?, 0)?;
            let w = Tensor::from_vec(w, (n, 1), device)?.to_dtype(self.dtype())?;
            let term = rows.broadcast_mul(&w)?;
            sum = Some(match sum {
                None => term,
                Some(s) => (s + term)?,
            });
        }
        sum.ok_or_else(|| candle_core::Error::Msg("pos_embeds: no image grids".into()))
    }

    /// Rotary angles (HF `rot_pos_emb`) and per-image spans: patch (row, col) in merge-block
    /// order gets `[row·ω | col·ω]`, `ω_j = 1 / 10000^(f32(2j) / (d/2))`, j < d/4, d = head dim
    /// (ω rounded as `cfg.inv_freq` says).
    pub fn rope(&self, grids: &[Grid]) -> Result<VisionRope> {
        let dim = self.cfg.head_dim() / 2;
        let inv_freq: Vec<f32> =
            (0..dim / 2).map(|j| self.cfg.inv_freq.round(1.0 / ROPE_THETA.powf((2 * j) as f32 / dim as f32))).collect();
        let m = self.cfg.spatial_merge_size;
        let (mut angles, mut spans, mut start) = (Vec::new(), Vec::new(), 0);
        for g in grids {
            for _ in 0..g.t {
                for bh in 0..g.h / m {
                    for bw in 0..g.w / m {
                        for ih in 0..m {
                            for iw in 0..m {
                                let (row, col) = ((bh * m + ih) as f32, (bw * m + iw) as f32);
                                angles.extend(inv_freq.iter().map(|w| row * w));
                                angles.extend(inv_freq.iter().map(|w| col * w));
                            }
                        }
                    }
                }
                spans.push((start, start + g.h * g.w));
                start += g.h * g.w;
            }
        }
        let device = self.device();
        let trig = |f: fn(f64) -> f64| -> Result<Tensor> {
            let v: Vec<f32> = angles.iter().map(|&a| f(a as f64) as f32).collect();
            Tensor::from_vec(v, (start, dim), device)
        };
        let (cos, sin) = (trig(f64::cos)?, trig(f64::sin)?);
        Ok(VisionRope { angles: Tensor::from_vec(angles, (start, dim), device)?, cos, sin, spans })
    }

    /// `pixel_values` `[N, C·T·P·P]` of images with `grids` → image token and DeepStack features.
    pub fn forward(&self, pixel_values: &Tensor, grids: &[Grid]) -> Result<VisionOutput> {
        self.forward_tapped(pixel_values, grids, &mut ())
    }

    /// [`Self::forward`], showing every intermediate to `tap`.
    pub fn forward_tapped(&self, pixel_values: &Tensor, grids: &[Grid], tap: &mut impl Tap) -> Result<VisionOutput> {
        let m = self.cfg.spatial_merge_size;
        for g in grids {
            g.check(m)?;
        }
        let n: usize = grids.iter().map(Grid::patches).sum();
        if pixel_values.dims() != [n, self.cfg.patch_features()] {
            let detail =
                format!("{:?} for grids {grids:?}, expected [{n}, {}]", pixel_values.dims(), self.cfg.patch_features());
            return Err(crate::position::InputError::Shape { what: "pixel_values", detail }.into());
        }
        let x = self.patch_embed.forward(&pixel_values.to_dtype(self.dtype())?)?;
        tap.record(Probe::PatchEmbed, &x)?;
        let pos = self.pos_embeds(grids)?;
        tap.record(Probe::PosEmbeds, &pos)?;
        let rope = self.rope(grids)?;
        tap.record(Probe::RotPosEmb, &rope.angles)?;
        let mut x = (x + pos)?;
        let mut deepstack = Vec::with_capacity(self.deepstack_mergers.len());
        for (i, block) in self.blocks.iter().enumerate() {
            x = block.forward(&x, &rope)?;
            tap.record(Probe::VisionBlock(i), &x)?;
            // HF appends in block order (merger j = the first index equal to i)
            if let Some(j) = self.cfg.deepstack_visual_indexes.iter().position(|&d| d == i) {
                let feature = self.deepstack_mergers[j].forward(&x)?;
                tap.record(Probe::Deepstack(deepstack.len()), &feature)?;
                deepstack.push(feature);
            }
        }
        let image_embeds = self.merger.forward(&x)?;
        tap.record(Probe::ImageEmbeds, &image_embeds)?;
        Ok(VisionOutput { image_embeds, deepstack })
    }
}

/// torch's f32 `linspace(0, side − 1, steps)`: `start + i·step` for the first half,
/// `end − (steps − 1 − i)·step` for the second.
fn linspace(side: usize, steps: usize) -> Vec<f32> {
    let end = (side - 1) as f32;
    if steps == 1 {
        return vec![0.0];
    }
    let step = end / (steps - 1) as f32;
    (0..steps).map(|i| if i < steps / 2 { step * i as f32 } else { end - step * (steps - 1 - i) as f32 }).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::InvFreq;
    use candle_nn::VarMap;

    fn tiny() -> VisionConfig {
        VisionConfig {
            depth: 1,
            hidden_size: 8,
            intermediate_size: 16,
            num_heads: 2,
            in_channels: 3,
            patch_size: 2,
            temporal_patch_size: 2,
            spatial_merge_size: 2,
            out_hidden_size: 4,
            num_position_embeddings: 9,
            deepstack_visual_indexes: vec![0],
            hidden_act: Activation::GeluTanh,
            inv_freq: InvFreq::F32,
        }
    }

    fn model(cfg: &VisionConfig) -> (VisionModel, VarMap) {
        let map = VarMap::new();
        let vb = VarBuilder::from_varmap(&map, DType::F64, &Device::Cpu);
        (VisionModel::new(cfg, vb).unwrap(), map)
    }

    fn set(map: &VarMap, key: &str, t: Tensor) {
        map.data().lock().unwrap().get(key).unwrap().set(&t).unwrap();
    }

    #[test]
    fn linspace_is_symmetric_like_torch() {
        assert_eq!(linspace(8, 4), vec![0.0, 7.0 / 3.0, 7.0 - 7.0 / 3.0, 7.0]);
        assert_eq!(linspace(8, 1), vec![0.0]);
        assert_eq!(linspace(48, 24)[23], 47.0);
    }

    #[test]
    fn position_table_is_bilinear_in_merge_order() {
        let cfg = tiny();
        let (m, map) = model(&cfg);
        // table row r = (r, 10r, …): any bilinear sample of row index ρ = 3y + x gives ρ
        let table: Vec<f64> = (0..9).flat_map(|r| (0..8).map(move |c| r as f64 * (c + 1) as f64)).collect();
        set(&map, "pos_embed.weight", Tensor::from_vec(table, (9, 8), &Device::Cpu).unwrap());
        // grid 2×4: y ∈ {0, 2}, x ∈ {0, 2/3, 4/3, 2}; merge-block order (bh, bw, ih, iw)
        let pos = m.pos_embeds(&[Grid::new(1, 2, 4)]).unwrap().to_vec2::<f64>().unwrap();
        let x = [0.0, 2.0 / 3.0, 2.0 - 2.0 / 3.0, 2.0];
        let order = [(0, 0), (0, 1), (1, 0), (1, 1), (0, 2), (0, 3), (1, 2), (1, 3)];
        for (row, &(h, w)) in order.iter().enumerate() {
            let want = 3.0 * (2 * h) as f64 + x[w] as f32 as f64;
            assert!((pos[row][0] - want).abs() < 1e-6 && (pos[row][2] - 3.0 * want).abs() < 1e-5, "row {row}");
        }
    }

    #[test]
    fn rotary_angles_rows_then_cols() {
        let mut cfg = tiny();
        cfg.hidden_size = 16; // head dim 8 → 2 frequencies per axis
        let (m, _) = model(&cfg);
        let rope = m.rope(&[Grid::new(1, 2, 4)]).unwrap();
        let a = rope.angles().to_vec2::<f32>().unwrap();
        // patch 5 in merge order = (row 0, col 3); ω = [1, 10000^(-1/2)]
        let want = [0.0, 0.0, 3.0, 0.03];
        assert!(a[5].iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-7), "{:?}", a[5]);
        assert_eq!(rope.spans, vec![(0, 8)]);
    }

    #[test]
    fn merger_norm_placement_and_exact_gelu() {
        let cfg = tiny();
        let (m, map) = model(&cfg);
        for p in ["merger", "deepstack_merger_list.0"] {
            set(&map, &format!("{p}.linear_fc1.weight"), Tensor::eye(32, DType::F64, &Device::Cpu).unwrap());
            set(&map, &format!("{p}.linear_fc1.bias"), Tensor::zeros(32, DType::F64, &Device::Cpu).unwrap());
            let fc2: Vec<f64> = (0..4 * 32).map(|i| if i % 32 == i / 32 { 1.0 } else { 0.0 }).collect();
            set(&map, &format!("{p}.linear_fc2.weight"), Tensor::from_vec(fc2, (4, 32), &Device::Cpu).unwrap());
            set(&map, &format!("{p}.linear_fc2.bias"), Tensor::zeros(4, DType::F64, &Device::Cpu).unwrap());
        }
        set(&map, "merger.norm.weight", Tensor::ones(8, DType::F64, &Device::Cpu).unwrap());
        set(&map, "merger.norm.bias", Tensor::zeros(8, DType::F64, &Device::Cpu).unwrap());
        set(&map, "deepstack_merger_list.0.norm.weight", Tensor::ones(32, DType::F64, &Device::Cpu).unwrap());
        set(&map, "deepstack_merger_list.0.norm.bias", Tensor::zeros(32, DType::F64, &Device::Cpu).unwrap());
        // 4 patches, patch p = (p, p, …, p + 0, …): first 4 features 0, 1, 2, 3 then zeros
        let x: Vec<f64> =
            (0..4).flat_map(|p| (0..8).map(move |c| if c < 4 { (p * 4 + c) as f64 } else { 0.0 })).collect();
        let x = Tensor::from_vec(x, (4, 8), &Device::Cpu).unwrap();
        let gelu = |v: f64| 0.5 * v * (1.0 + erf(v / 2f64.sqrt()));
        // pre-shuffle LN of patch 0 = (0, 1, 2, 3, 0, 0, 0, 0): mean 0.75, var 9.5 / 8 (LN in f32)
        let pre = m.merger.forward(&x).unwrap().to_vec2::<f64>().unwrap();
        let (mean, var) = (0.75, (0.75f64.powi(2) * 5.0 + 0.25f64.powi(2) + 1.25f64.powi(2) + 2.25f64.powi(2)) / 8.0);
        for (c, got) in pre[0].iter().enumerate() {
            let want = gelu((c as f64 - mean) / (var + 1e-6).sqrt());
            assert!((got - want).abs() < 1e-6, "pre {c}: {got} vs {want}");
        }
        // post-shuffle LN over the 32 grouped features
        let post = m.deepstack_mergers[0].forward(&x).unwrap().to_vec2::<f64>().unwrap();
        let all: Vec<f64> = x.flatten_all().unwrap().to_vec1().unwrap();
        let mean = all.iter().sum::<f64>() / 32.0;
        let var = all.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / 32.0;
        for c in 0..4 {
            let want = gelu((all[c] - mean) / (var + 1e-6).sqrt());
            assert!((post[0][c] - want).abs() < 1e-6, "post {c}");
        }
    }

    /// erf by its Taylor series (|x| < 3 here).
    fn erf(x: f64) -> f64 {
        let mut sum = 0.0;
        let mut term = x;
        for n in 0..80 {
            sum += term / (2 * n + 1) as f64;
            term *= -x * x / (n + 1) as f64;
        }
        sum * 2.0 / std::f64::consts::PI.sqrt()
    }

    #[test]
    fn attention_is_per_image_and_rotary() {
        let mut cfg = tiny();
        cfg.num_heads = 1;
        let (m, map) = model(&cfg);
        // qkv = identity copies: q = k = v = x; proj = identity
        let eye = Tensor::eye(8, DType::F64, &Device::Cpu).unwrap();
        set(&map, "blocks.0.attn.qkv.weight", Tensor::cat(&[&eye, &eye, &eye], 0).unwrap());
        set(&map, "blocks.0.attn.qkv.bias", Tensor::zeros(24, DType::F64, &Device::Cpu).unwrap());
        set(&map, "blocks.0.attn.proj.weight", eye.clone());
        set(&map, "blocks.0.attn.proj.bias", Tensor::zeros(8, DType::F64, &Device::Cpu).unwrap());
        let grids = [Grid::new(1, 2, 2), Grid::new(1, 2, 2)];
        let rope = m.rope(&grids).unwrap();
        let x: Vec<f64> = (0..64).map(|i| ((i * 7 % 11) as f64 - 5.0) * 0.1).collect();
        let xt = Tensor::from_vec(x.clone(), (8, 8), &Device::Cpu).unwrap();
        let y = m.blocks[0].attn.forward(&xt, &rope).unwrap().to_vec2::<f64>().unwrap();
        // reference: rotate q, k (pairs (j, j+4), angle table of rope), softmax within each image
        let ang = rope.angles().to_vec2::<f32>().unwrap();
        let rot = |p: usize| -> Vec<f64> {
            let v = &x[p * 8..p * 8 + 8];
            let mut r = v.to_vec();
            for j in 0..4 {
                let (c, s) = ((ang[p][j] as f64).cos(), (ang[p][j] as f64).sin());
                r[j] = v[j] * c - v[j + 4] * s;
                r[j + 4] = v[j + 4] * c + v[j] * s;
            }
            r
        };
        for (p, yp) in y.iter().enumerate() {
            let img = p / 4 * 4;
            let logits: Vec<f64> = (img..img + 4)
                .map(|q| rot(p).iter().zip(rot(q)).map(|(a, b)| a * b).sum::<f64>() / 8f64.sqrt())
                .collect();
            let z: f64 = logits.iter().map(|l| l.exp()).sum();
            for c in 0..8 {
                let want: f64 = (0..4).map(|j| logits[j].exp() / z * x[(img + j) * 8 + c]).sum();
                assert!((yp[c] - want).abs() < 1e-6, "patch {p} ch {c}: {} vs {want}", yp[c]);
            }
        }
    }
}
