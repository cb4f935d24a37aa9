//! Wan's umT5 encoder (`wan/modules/t5.py`, `T5Encoder` with `shared_pos = False`), spec
//! encoders §1 "umT5-XXL": the text encoder of Fast-WAM and Motus, under Wan's checkpoint names.
//!
//! Block i: `h = x + O(softmax(Q Kᵀ + bias_i + mask) V)` with Q, K, V from `norm1(x)` (no 1/√d
//! scaling), `y = h + fc2(fc1(n) · gelu_tanh(gate(n)))` with `n = norm2(h)`; output `norm(y_last)`.
//! `bias_i` comes from layer i's own relative-position table (candle's `t5` shares block 0's
//! table, which is classic T5, not umT5). Padding keys get the f32 minimum added to their logits.
//!
//! Precision: weights, embeddings, projections, `q·kᵀ`, `p·v` and the FFN run in the
//! `VarBuilder`'s dtype (as Wan's bf16 einsums do); RMSNorm statistics, the relative-position
//! tables, the padding mask, the bias addition and the softmax (core [`attention`]) are f32
//! whatever the dtype. f32 is the reference path, bf16 the speed path (on random weights ≈ 2e-2
//! L2-relative from f32, dominated by bf16 q and k feeding the unscaled logits). f16 is refused:
//! Wan's `fp16_clamp` is not reproduced.

use std::path::Path;

use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::{Embedding, Linear, VarBuilder};
use wamachine_core::checkpoint::{build_strict, Checkpoint, CheckpointError, KeyMap};
use wamachine_core::nn::{attention, merge_heads, split_heads, Activation, RmsNorm};

use crate::config::{Config, ConfigError};
use crate::encoder::{zero_pad_rows, TextEncoder};
use crate::tokenizer::Tokens;

/// Why an encoder could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    #[error("dtype {0:?} is not supported (f32 reference path, bf16 speed path)")]
    Dtype(DType),
}

impl LoadError {
    /// The dtypes both encoders load in: f32 (reference) and bf16 (speed); f16 is refused (T5
    /// overflows in f16 without HF's / Wan's clamping, which neither encoder reproduces).
    pub(crate) fn check_dtype(dtype: DType) -> std::result::Result<(), Self> {
        match dtype {
            DType::F32 | DType::BF16 => Ok(()),
            other => Err(Self::Dtype(other)),
        }
    }
}

/// Bucket of the relative position `rel = j − i` (key minus query), bidirectional (spec
/// encoders §1): half the buckets per direction (`rel > 0` in the upper half); within a half,
/// distances below a quarter of `num_buckets` are exact, larger ones logarithmic up to
/// `max_distance`, then saturated. The logarithm is computed in f32 as the official code does
/// (`torch.log(rel_pos.float() / max_exact) / math.log(max_dist / max_exact)`).
pub fn relative_position_bucket(rel: i64, num_buckets: usize, max_distance: usize) -> usize {
    let half = num_buckets / 2;
    let max_exact = half / 2;
    let base = if rel > 0 { half } else { 0 };
    let a = rel.unsigned_abs() as usize;
    if a < max_exact {
        return base + a;
    }
    let ratio = (a as f32 / max_exact as f32).ln() / ((max_distance as f64 / max_exact as f64).ln() as f32);
    // `.long()` truncates toward zero; the ratio is ≥ 0 here
    let large = max_exact + (ratio * (half - max_exact) as f32) as usize;
    base + large.min(half - 1)
}

/// Buckets `[lq, lk]` (u32) of query i and key j, row-major.
pub fn relative_position_buckets(
    lq: usize,
    lk: usize,
    num_buckets: usize,
    max_distance: usize,
    device: &Device,
) -> Result<Tensor> {
    let buckets: Vec<u32> = (0..lq)
        .flat_map(|i| {
            (0..lk).map(move |j| relative_position_bucket(j as i64 - i as i64, num_buckets, max_distance) as u32)
        })
        .collect();
    Tensor::from_vec(buckets, (lq, lk), device)
}

/// Additive key mask `[B, 1, 1, L]` (f32) from a `[B, L]` attention mask (any dtype, non-zero
/// on real tokens): 0 on real keys, the f32 minimum on padding (Wan `masked_fill`s its bias with
/// `finfo.min`, HF adds it: after the softmax both give exact zeros).
pub fn key_mask(mask: &Tensor) -> Result<Tensor> {
    let (b, l) = mask.dims2()?;
    let real = mask.to_dtype(DType::F32)?.ne(0f64)?;
    let zero = Tensor::zeros((b, l), DType::F32, mask.device())?;
    let min = Tensor::full(f32::MIN, (b, l), mask.device())?;
    real.where_cond(&zero, &min)?.reshape((b, 1, 1, l))
}

/// One layer's relative-position table `pos_embedding.embedding.weight` `[num_buckets, heads]`
/// (Wan `T5RelativeEmbedding`), held in f32.
#[derive(Clone, Debug)]
pub struct RelativeBias {
    table: Tensor,
}

impl RelativeBias {
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let vb = vb.pp("embedding");
        let table =
            vb.get_with_hints_dtype((cfg.num_buckets, cfg.num_heads), "weight", Default::default(), DType::F32)?;
        Ok(Self { table })
    }

    /// `bias[0, h, i, j] = table[buckets[i, j], h]`, `[1, heads, lq, lk]` (f32), from `[lq, lk]`
    /// bucket indices (see [`relative_position_buckets`]).
    pub fn forward(&self, buckets: &Tensor) -> Result<Tensor> {
        let (lq, lk) = buckets.dims2()?;
        let heads = self.table.dim(1)?;
        self.table
            .index_select(&buckets.flatten_all()?, 0)?
            .reshape((lq, lk, heads))?
            .permute((2, 0, 1))?
            .unsqueeze(0)?
            .contiguous()
    }
}

/// Self-attention `attn.{q,k,v,o}` (Wan `T5Attention`), no bias, no scaling.
#[derive(Clone, Debug)]
pub struct Attention {
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    num_heads: usize,
}

impl Attention {
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            q: candle_nn::linear_no_bias(cfg.dim, cfg.dim_attn, vb.pp("q"))?,
            k: candle_nn::linear_no_bias(cfg.dim, cfg.dim_attn, vb.pp("k"))?,
            v: candle_nn::linear_no_bias(cfg.dim, cfg.dim_attn, vb.pp("v"))?,
            o: candle_nn::linear_no_bias(cfg.dim_attn, cfg.dim, vb.pp("o"))?,
            num_heads: cfg.num_heads,
        })
    }

    /// `o(softmax(q kᵀ + bias) v)` per head, `x` `[B, L, dim]`; `bias` additive (f32),
    /// broadcastable to `[B, heads, L, L]` (relative-position bias plus key mask).
    pub fn forward(&self, x: &Tensor, bias: &Tensor) -> Result<Tensor> {
        let q = split_heads(&self.q.forward(x)?, self.num_heads)?;
        let k = split_heads(&self.k.forward(x)?, self.num_heads)?;
        let v = split_heads(&self.v.forward(x)?, self.num_heads)?;
        // spec encoders §1: no attention scaling
        let y = attention(&q, &k, &v, Some(bias), 1.0)?;
        self.o.forward(&merge_heads(&y)?)
    }
}

/// Gated tanh-GELU FFN `ffn.{gate.0,fc1,fc2}` (Wan `T5FeedForward`): `fc2(fc1(x) · gelu_tanh(gate(x)))`.
#[derive(Clone, Debug)]
pub struct FeedForward {
    gate: Linear,
    fc1: Linear,
    fc2: Linear,
}

impl FeedForward {
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            gate: candle_nn::linear_no_bias(cfg.dim, cfg.dim_ffn, vb.pp("gate").pp("0"))?,
            fc1: candle_nn::linear_no_bias(cfg.dim, cfg.dim_ffn, vb.pp("fc1"))?,
            fc2: candle_nn::linear_no_bias(cfg.dim_ffn, cfg.dim, vb.pp("fc2"))?,
        })
    }
}

impl Module for FeedForward {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let gate = Activation::GeluTanh.forward(&self.gate.forward(x)?)?;
        self.fc2.forward(&(self.fc1.forward(x)? * gate)?)
    }
}

/// One encoder layer `blocks.{i}` (Wan `T5SelfAttention`) with its own position table.
#[derive(Clone, Debug)]
pub struct Block {
    norm1: RmsNorm,
    attn: Attention,
    norm2: RmsNorm,
    ffn: FeedForward,
    pos_embedding: RelativeBias,
}

impl Block {
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            norm1: RmsNorm::new(cfg.dim, cfg.eps, vb.pp("norm1"))?,
            attn: Attention::new(cfg, vb.pp("attn"))?,
            norm2: RmsNorm::new(cfg.dim, cfg.eps, vb.pp("norm2"))?,
            ffn: FeedForward::new(cfg, vb.pp("ffn"))?,
            pos_embedding: RelativeBias::new(cfg, vb.pp("pos_embedding"))?,
        })
    }

    /// This layer's relative-position bias `[1, heads, lq, lk]` (f32) for `[lq, lk]` buckets.
    pub fn position_bias(&self, buckets: &Tensor) -> Result<Tensor> {
        self.pos_embedding.forward(buckets)
    }

    /// `(h, y)`: the attention residual `h = x + attn(norm1(x))` and the layer output
    /// `y = h + ffn(norm2(h))`, for `x` `[B, L, dim]`, `[L, L]` buckets and an optional
    /// additive key mask `[B, 1, 1, L]` ([`key_mask`]).
    pub fn forward_parts(&self, x: &Tensor, buckets: &Tensor, mask: Option<&Tensor>) -> Result<(Tensor, Tensor)> {
        let bias = self.position_bias(buckets)?;
        let bias = match mask {
            Some(m) => bias.broadcast_add(m)?,
            None => bias,
        };
        let h = (x + self.attn.forward(&self.norm1.forward(x)?, &bias)?)?;
        let y = (&h + self.ffn.forward(&self.norm2.forward(&h)?)?)?;
        Ok((h, y))
    }

    /// The layer output (see [`forward_parts`](Self::forward_parts)).
    pub fn forward(&self, x: &Tensor, buckets: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
        Ok(self.forward_parts(x, buckets, mask)?.1)
    }
}

/// The umT5 encoder: `token_embedding`, `blocks.{i}`, `norm`.
#[derive(Clone, Debug)]
pub struct Umt5Encoder {
    cfg: Config,
    id: String,
    token_embedding: Embedding,
    blocks: Vec<Block>,
    norm: RmsNorm,
}

impl Umt5Encoder {
    /// Builds the encoder from `vb` (keys as in Wan's checkpoint). Its [`TextEncoder::id`] is
    /// `umt5`; [`load`](Self::load) names the file and dtype instead.
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::wrap)?;
        let blocks =
            (0..cfg.num_layers).map(|i| Block::new(cfg, vb.pp(format!("blocks.{i}")))).collect::<Result<Vec<_>>>()?;
        Ok(Self {
            cfg: cfg.clone(),
            id: "umt5".into(),
            token_embedding: candle_nn::embedding(cfg.vocab, cfg.dim, vb.pp("token_embedding"))?,
            blocks,
            norm: RmsNorm::new(cfg.dim, cfg.eps, vb.pp("norm"))?,
        })
    }

    /// Loads Wan's checkpoint strictly (`models_t5_umt5-xxl-enc-bf16.pth`, a `torch.save` state
    /// dict, or DiffSynth's `.safetensors` of it: the same keys, no mapping) in `dtype` (f32 or
    /// bf16) on `device`.
    pub fn load(
        cfg: &Config,
        path: impl AsRef<Path>,
        dtype: DType,
        device: &Device,
    ) -> std::result::Result<Self, LoadError> {
        LoadError::check_dtype(dtype)?;
        cfg.validate()?;
        let ckpt = Checkpoint::open(path.as_ref())?.map(&KeyMap::new())?;
        let mut model = build_strict(&ckpt, dtype, device, |vb| Self::new(cfg, vb))?;
        model.id = format!("umt5:{}:{dtype:?}", path.as_ref().display());
        Ok(model)
    }

    pub fn config(&self) -> &Config {
        &self.cfg
    }

    pub fn blocks(&self) -> &[Block] {
        &self.blocks
    }

    /// Model dtype (of the token embedding).
    pub fn dtype(&self) -> DType {
        self.token_embedding.embeddings().dtype()
    }

    pub fn device(&self) -> &Device {
        self.token_embedding.embeddings().device()
    }

    /// Token embedding lookup `[B, L]` ids → `[B, L, dim]` (no scaling).
    pub fn embed(&self, ids: &Tensor) -> Result<Tensor> {
        self.token_embedding.forward(ids)
    }

    /// Relative-position buckets `[len, len]` of a sequence, shared by every layer's table.
    pub fn buckets(&self, len: usize) -> Result<Tensor> {
        relative_position_buckets(len, len, self.cfg.num_buckets, self.cfg.max_distance, self.device())
    }

    /// The final RMSNorm (`norm`).
    pub fn final_norm(&self, x: &Tensor) -> Result<Tensor> {
        self.norm.forward(x)
    }

    /// `last_hidden_state` `[B, L, dim]` of ids `[B, L]` with an optional `[B, L]` attention mask
    /// (non-zero on real tokens). Padded query rows are computed as usual (they attend to the
    /// real keys), as in Wan and HF.
    pub fn forward(&self, ids: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
        let (_, len) = ids.dims2()?;
        let buckets = self.buckets(len)?;
        let mask = mask.map(key_mask).transpose()?;
        let mut x = self.embed(ids)?;
        for block in &self.blocks {
            x = block.forward(&x, &buckets, mask.as_ref())?;
        }
        self.final_norm(&x)
    }
}

impl TextEncoder for Umt5Encoder {
    fn id(&self) -> &str {
        &self.id
    }

    /// Wan's `T5EncoderModel.__call__` then Fast-WAM's / Motus's padding: the real tokens
    /// (`u[:seq_len]`) followed by zero rows up to the tokenizer's length, `[1, text_len, dim]`.
    /// Runs on the real tokens only: with the padding mask, padded keys contribute exact zeros
    /// and the bias depends only on offsets, so the real rows are the same computation.
    fn encode(&self, tokens: &Tokens) -> Result<Tensor> {
        let ids = Tensor::new(tokens.real_ids(), self.device())?.unsqueeze(0)?;
        zero_pad_rows(&self.forward(&ids, None)?, tokens.text_len())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::VarMap;

    /// Spec encoders §1 / golden README bucket rule with exact arithmetic: within a direction,
    /// |n| < 8 exact; then 8 + floor(log(|n|/8) / log(16) · 8), i.e. new buckets start where
    /// |n| = 8·2^(k/2): 12 (11.3), 16, 23 (22.6), 32, 46 (45.3), 64, 91 (90.5); 15 from 91 on.
    #[test]
    fn buckets_match_the_hand_table() {
        let one_side = |a: i64| -> usize {
            match a {
                0..=7 => a as usize,
                8..=11 => 8,
                12..=15 => 9,
                16..=22 => 10,
                23..=31 => 11,
                32..=45 => 12,
                46..=63 => 13,
                64..=90 => 14,
                _ => 15,
            }
        };
        for n in -300i64..=300 {
            let expect = if n > 0 { 16 } else { 0 } + one_side(n.abs());
            assert_eq!(relative_position_bucket(n, 32, 128), expect, "n = {n}");
        }
        // a smaller table: 8 buckets, 2 exact, saturating at distance 8
        let small: Vec<usize> = (-9..=9).map(|n| relative_position_bucket(n, 8, 8)).collect();
        // |n| = 0, 1 exact; 2..3 → 2; 4..7 → 3 (log2(|n|/2)/log2(4)·2); ≥ 8 → 3
        assert_eq!(small, vec![3, 3, 3, 3, 3, 3, 2, 2, 1, 0, 5, 6, 6, 7, 7, 7, 7, 7, 7]);
    }

    #[test]
    fn bias_is_the_table_gathered_per_head() {
        let d = &Device::Cpu;
        // 8 buckets, 2 heads: table[b] = [b, 10 + b]
        let table: Vec<f32> = (0..8).flat_map(|b| [b as f32, 10.0 + b as f32]).collect();
        let rb = RelativeBias { table: Tensor::from_vec(table, (8, 2), d).unwrap() };
        let buckets = relative_position_buckets(2, 3, 8, 8, d).unwrap();
        // rel j − i: row 0 → 0, 1, 2 → buckets 0, 5, 6; row 1 → −1, 0, 1 → buckets 1, 0, 5
        assert_eq!(buckets.to_vec2::<u32>().unwrap(), vec![vec![0, 5, 6], vec![1, 0, 5]]);
        let bias = rb.forward(&buckets).unwrap();
        assert_eq!(bias.dims(), &[1, 2, 2, 3]);
        let b = bias.squeeze(0).unwrap().to_vec3::<f32>().unwrap();
        assert_eq!(b[0], vec![vec![0., 5., 6.], vec![1., 0., 5.]]);
        assert_eq!(b[1], vec![vec![10., 15., 16.], vec![11., 10., 15.]]);
    }

    #[test]
    fn key_mask_is_zero_or_f32_min() {
        let m = Tensor::new(&[[1i64, 1, 0]], &Device::Cpu).unwrap();
        let k = key_mask(&m).unwrap();
        assert_eq!(k.dims(), &[1, 1, 1, 3]);
        assert_eq!(k.flatten_all().unwrap().to_vec1::<f32>().unwrap(), vec![0.0, 0.0, f32::MIN]);
    }

    fn tiny(dim: usize, dim_attn: usize, heads: usize, ffn: usize) -> Config {
        Config {
            vocab: 4,
            dim,
            dim_attn,
            dim_ffn: ffn,
            num_heads: heads,
            num_layers: 1,
            num_buckets: 8,
            max_distance: 8,
            eps: 1e-6,
        }
    }

    fn set(map: &VarMap, key: &str, t: Tensor) {
        map.data().lock().unwrap().get(key).unwrap().set(&t).unwrap();
    }

    /// One head of width 1, q = k = v = o = identity, x = [[1], [2]], bias 0 / −∞ per key:
    /// logits q_i·k_j = x_i·x_j (unscaled), softmax over the allowed keys.
    #[test]
    fn attention_is_unscaled_softmax() {
        let d = &Device::Cpu;
        let cfg = tiny(1, 1, 1, 1);
        let map = VarMap::new();
        let attn = Attention::new(&cfg, VarBuilder::from_varmap(&map, DType::F64, d)).unwrap();
        for name in ["q", "k", "v", "o"] {
            set(&map, &format!("{name}.weight"), Tensor::new(&[[1f64]], d).unwrap());
        }
        let x = Tensor::new(&[[[1f64], [2.]]], d).unwrap();
        let bias = Tensor::new(&[0f32, 0.5], d).unwrap().reshape((1, 1, 1, 2)).unwrap();
        let y = attn.forward(&x, &bias).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
        // query 1: logits [1, 2 + 0.5]; query 2: [2, 4 + 0.5]
        for (got, (l0, l1)) in y.iter().zip([(1.0f64, 2.5f64), (2.0, 4.5)]) {
            let (w0, w1) = (l0.exp(), l1.exp());
            let want = (w0 * 1.0 + w1 * 2.0) / (w0 + w1);
            assert!((got - want).abs() < 1e-6, "{got} vs {want}");
        }
    }

    /// fc2(fc1(x) · gelu_tanh(gate(x))) with width-1 weights gate 2, fc1 3, fc2 0.5.
    #[test]
    fn ffn_is_gated_tanh_gelu() {
        let d = &Device::Cpu;
        let cfg = tiny(1, 1, 1, 1);
        let map = VarMap::new();
        let ffn = FeedForward::new(&cfg, VarBuilder::from_varmap(&map, DType::F64, d)).unwrap();
        set(&map, "gate.0.weight", Tensor::new(&[[2f64]], d).unwrap());
        set(&map, "fc1.weight", Tensor::new(&[[3f64]], d).unwrap());
        set(&map, "fc2.weight", Tensor::new(&[[0.5f64]], d).unwrap());
        for x in [-1.3f64, 0.4, 2.0] {
            let y = ffn.forward(&Tensor::new(&[[[x]]], d).unwrap()).unwrap().flatten_all().unwrap().to_vec1::<f64>();
            let g = 2.0 * x;
            let gelu = 0.5 * g * (1.0 + ((2.0 / std::f64::consts::PI).sqrt() * (g + 0.044715 * g.powi(3))).tanh());
            let want = 0.5 * (3.0 * x * gelu);
            assert!((y.unwrap()[0] - want).abs() < 1e-12, "x = {x}");
        }
    }

    /// A block with unit weights of width 2 against the written-out equations.
    #[test]
    fn block_is_pre_norm_residual() {
        let d = &Device::Cpu;
        let cfg = tiny(2, 2, 1, 1);
        let map = VarMap::new();
        let block = Block::new(&cfg, VarBuilder::from_varmap(&map, DType::F64, d)).unwrap();
        let eye = Tensor::new(&[[1f64, 0.], [0., 1.]], d).unwrap();
        for name in ["attn.q", "attn.k", "attn.v", "attn.o"] {
            set(&map, &format!("{name}.weight"), eye.clone());
        }
        set(&map, "norm1.weight", Tensor::new(&[1f64, 1.], d).unwrap());
        set(&map, "norm2.weight", Tensor::new(&[2f64, 1.], d).unwrap());
        set(&map, "ffn.gate.0.weight", Tensor::new(&[[1f64, 0.]], d).unwrap());
        set(&map, "ffn.fc1.weight", Tensor::new(&[[0f64, 1.]], d).unwrap());
        set(&map, "ffn.fc2.weight", Tensor::new(&[[1f64], [-1.]], d).unwrap());
        set(&map, "pos_embedding.embedding.weight", Tensor::zeros((8, 1), DType::F32, d).unwrap());
        // one token: attention returns its own normed value
        let x = [3f64, 4.];
        let (h, y) = block
            .forward_parts(&Tensor::new(&[[x]], d).unwrap(), &relative_position_buckets(1, 1, 8, 8, d).unwrap(), None)
            .unwrap();
        let rms = |v: [f64; 2]| ((v[0] * v[0] + v[1] * v[1]) / 2.0 + 1e-6).sqrt();
        let r = rms(x);
        let h_want = [x[0] + x[0] / r, x[1] + x[1] / r];
        let r2 = rms(h_want);
        let n = [2.0 * h_want[0] / r2, h_want[1] / r2];
        let gelu = |g: f64| 0.5 * g * (1.0 + ((2.0 / std::f64::consts::PI).sqrt() * (g + 0.044715 * g.powi(3))).tanh());
        let f = n[1] * gelu(n[0]);
        let y_want = [h_want[0] + f, h_want[1] - f];
        let h = h.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        let y = y.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        for i in 0..2 {
            assert!((h[i] - h_want[i]).abs() < 1e-6, "h {h:?} vs {h_want:?}");
            assert!((y[i] - y_want[i]).abs() < 1e-6, "y {y:?} vs {y_want:?}");
        }
    }
}
