//! The video expert, keys `video_model.wan_model.*`: the Wan2.2-TI2V DiT (spec §2.1) whose
//! blocks are the video third of each coupled layer group.

use candle_core::{DType, Module, Result, Tensor};
use candle_nn::VarBuilder;
use wamachine_core::nn::{
    layer_norm_modulate, merge_heads, norm_rope_heads, patchify, split_heads_lazy, split_qkv, unpatchify, Activation,
    KvCache, LayerNorm, Linear, Patch, RmsNorm, RopeTable,
};

use crate::config::Config;
use crate::group::{Probe, Tap};
use crate::nn::{TimeCond, TimeEmbedding};

/// `video_model.wan_model`: embeddings, 30 blocks and the head.
#[derive(Clone, Debug)]
pub struct WanModel {
    patch_embedding: PatchEmbedding,
    text_embedding: TextEmbedding,
    time: TimeEmbedding,
    pub(crate) blocks: Vec<WanBlock>,
    head: Head,
    patch: Patch,
    text_len: usize,
}

impl WanModel {
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let v = &cfg.video;
        let [t, h, w] = v.patch_size;
        let patch = Patch { t, h, w };
        let blocks =
            (0..v.num_layers).map(|l| WanBlock::new(cfg, vb.pp(format!("blocks.{l}")))).collect::<Result<_>>()?;
        Ok(Self {
            patch_embedding: PatchEmbedding::new(v.in_dim, v.dim, patch, vb.pp("patch_embedding"))?,
            text_embedding: TextEmbedding::new(v.text_dim, v.dim, vb.pp("text_embedding"))?,
            time: TimeEmbedding::new(v.freq_dim, v.dim, vb.clone())?,
            blocks,
            head: Head::new(v.dim, v.out_dim, patch, v.eps, vb.pp("head"))?,
            patch,
            text_len: v.text_len,
        })
    }

    pub(crate) fn patch(&self) -> Patch {
        self.patch
    }

    /// `h_v^0` `[B, F'·H'·W', D]` (f32) of a latent `[B, C, F, H, W]` (spec §4.4).
    pub(crate) fn embed(&self, latent: &Tensor) -> Result<Tensor> {
        self.patch_embedding.forward(latent)?.to_dtype(DType::F32)
    }

    /// Video time conditioning `e_v`, `E_v` (spec §4.3).
    pub(crate) fn time(&self, t: f64) -> Result<TimeCond> {
        self.time.forward(t)
    }

    /// Text context `C = Lin(GELU(Lin(T5_pad)))` `[B, text_len, D]` of the umT5 output
    /// `[B, L_txt, text_dim]` (real tokens only), zero-padded to `text_len` (spec §4.4).
    pub(crate) fn context(&self, t5: &Tensor) -> Result<Tensor> {
        let (b, len, dim) = t5.dims3()?;
        if len > self.text_len {
            candle_core::bail!("umT5 output has {len} tokens, more than text_len = {}", self.text_len);
        }
        let padded = if len < self.text_len {
            Tensor::cat(&[t5, &Tensor::zeros((b, self.text_len - len, dim), t5.dtype(), t5.device())?], 1)?
        } else {
            t5.clone()
        };
        self.text_embedding.forward(&padded)
    }

    /// Velocity `[B, C_out, F, H, W]` (f32) from `h_v^L` `[B, L_v, D]` on the patch grid.
    pub(crate) fn head(&self, h: &Tensor, time: &TimeCond, grid: (usize, usize, usize)) -> Result<Tensor> {
        self.head.forward(h, time, grid)
    }
}

/// `patch_embedding`: Conv3d with stride = kernel = patch, as patchify + GEMM.
#[derive(Clone, Debug)]
struct PatchEmbedding {
    weight: Tensor,
    bias: Tensor,
    patch: Patch,
}

impl PatchEmbedding {
    fn new(in_dim: usize, dim: usize, patch: Patch, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            weight: vb.get((dim, in_dim, patch.t, patch.h, patch.w), "weight")?,
            bias: vb.get(dim, "bias")?,
            patch,
        })
    }

    /// `[B, C, F, H, W]` → `[B, F'·H'·W', D]`, tokens in (f, h, w) row-major order.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dim = self.weight.dim(0)?;
        let x = patchify(&x.to_dtype(self.weight.dtype())?, self.patch)?;
        let (b, f, h, w, k) = x.dims5()?;
        let weight = self.weight.reshape((dim, k))?;
        x.reshape((b * f * h * w, k))?.matmul(&weight.t()?)?.broadcast_add(&self.bias)?.reshape((b, f * h * w, dim))
    }
}

/// `text_embedding.{0,2}`: Linear, GELU (tanh), Linear.
#[derive(Clone, Debug)]
struct TextEmbedding {
    l0: Linear,
    l2: Linear,
}

impl TextEmbedding {
    fn new(text_dim: usize, dim: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self { l0: Linear::new(text_dim, dim, vb.pp("0"))?, l2: Linear::new(dim, dim, vb.pp("2"))? })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.l2.forward(&Activation::GeluTanh.forward(&self.l0.forward(x)?)?)
    }
}

/// `blocks.{l}`: the video block of coupled group l.
#[derive(Clone, Debug)]
pub(crate) struct WanBlock {
    /// `modulation` `[1, 6, D]`, f32.
    pub(crate) modulation: Tensor,
    pub(crate) self_attn: SelfAttention,
    /// `norm3`: LayerNorm with weight and bias, f32.
    pub(crate) norm3: LayerNorm,
    pub(crate) cross_attn: CrossAttention,
    pub(crate) ffn: crate::nn::Ffn,
}

impl WanBlock {
    fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let v = &cfg.video;
        Ok(Self {
            modulation: vb.to_dtype(DType::F32).get((1, 6, v.dim), "modulation")?,
            self_attn: SelfAttention::new(cfg, vb.pp("self_attn"))?,
            norm3: LayerNorm::new(v.dim, v.eps, vb.pp("norm3").to_dtype(DType::F32))?,
            cross_attn: CrossAttention::new(cfg, vb.pp("cross_attn"))?,
            ffn: crate::nn::Ffn::new(v.dim, v.ffn_dim, vb.pp("ffn"))?,
        })
    }
}

/// `self_attn`: the video stream's q/k/v/o in the joint attention (spec §5 steps 2 and 4).
#[derive(Clone, Debug)]
pub(crate) struct SelfAttention {
    /// `[W_q; W_k; W_v]` `[3D, D]`: the three projections as one GEMM.
    qkv: Linear,
    pub(crate) o: Linear,
    norm_q: RmsNorm,
    norm_k: RmsNorm,
    heads: usize,
}

impl SelfAttention {
    fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let (d, eps) = (cfg.video.dim, cfg.video.eps);
        Ok(Self {
            qkv: Linear::stacked(d, d, true, &[vb.pp("q"), vb.pp("k"), vb.pp("v")])?,
            o: Linear::new(d, d, vb.pp("o"))?,
            norm_q: RmsNorm::new(d, eps, vb.pp("norm_q"))?,
            norm_k: RmsNorm::new(d, eps, vb.pp("norm_k"))?,
            heads: cfg.video.num_heads,
        })
    }

    /// `Q_v = RoPE(split(RMS(W_q x + b_q)))`, `K_v` likewise, `V_v = split(W_v x + b_v)`, each
    /// `[B, heads, L_v, d]`, the three projections in one GEMM (on CUDA `V_v` is a head view into
    /// its output). The rotation runs in f32 (spec §7.1) and is cast back.
    pub(crate) fn qkv(&self, x: &Tensor, rope: &RopeTable) -> Result<(Tensor, Tensor, Tensor)> {
        let (q, k, v) = split_qkv(&self.qkv.forward(x)?, self.heads)?;
        let q = norm_rope_heads(&q, self.heads, &self.norm_q, Some(rope))?;
        let k = norm_rope_heads(&k, self.heads, &self.norm_k, Some(rope))?;
        Ok((q, k, v))
    }
}

/// `cross_attn`: the video stream's attention to the text context (spec §5 step 5).
#[derive(Clone, Debug)]
pub(crate) struct CrossAttention {
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    norm_q: RmsNorm,
    norm_k: RmsNorm,
    heads: usize,
}

impl CrossAttention {
    fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let (d, eps) = (cfg.video.dim, cfg.video.eps);
        Ok(Self {
            q: Linear::new(d, d, vb.pp("q"))?,
            k: Linear::new(d, d, vb.pp("k"))?,
            v: Linear::new(d, d, vb.pp("v"))?,
            o: Linear::new(d, d, vb.pp("o"))?,
            norm_q: RmsNorm::new(d, eps, vb.pp("norm_q"))?,
            norm_k: RmsNorm::new(d, eps, vb.pp("norm_k"))?,
            heads: cfg.video.num_heads,
        })
    }

    /// The compute dtype (of the projections' weights).
    pub(crate) fn dtype(&self) -> DType {
        self.q.dtype()
    }

    /// `k = split(RMS(W_k C + b))`, `v = split(W_v C + b)` `[B, heads, text_len, d]`: invariant
    /// over a replan, built once by [`Motus::text_context`](crate::Motus::text_context).
    pub(crate) fn kv(&self, context: &Tensor) -> Result<KvCache> {
        let k = norm_rope_heads(&self.k.forward(context)?, self.heads, &self.norm_k, None)?;
        let v = split_heads_lazy(&self.v.forward(context)?, self.heads)?;
        Ok(KvCache { k, v })
    }

    /// `W_o·attn(RMS(W_q y + b), k, v) + b_o` for `y = norm3(h_v)`; no mask, no RoPE.
    pub(crate) fn forward(&self, y: &Tensor, kv: &KvCache, group: usize, tap: &mut dyn Tap) -> Result<Tensor> {
        let q = norm_rope_heads(&self.q.forward(y)?, self.heads, &self.norm_q, None)?;
        tap.record(group, Probe::CrossQ, &q)?;
        let scale = 1.0 / (q.dim(3)? as f64).sqrt();
        let out = wamachine_core::nn::attention(&q, &kv.k, &kv.v, None, scale)?;
        tap.record(group, Probe::CrossOut, &out)?;
        self.o.forward(&merge_heads(&out)?)
    }
}

/// `head`: `(s, c) = modulation + e_v`, `z = Lin(LN(h)·(1 + c) + s)`, unpatchify (spec §6), all
/// in f32 as the official nested f32 autocast does.
#[derive(Clone, Debug)]
struct Head {
    modulation: Tensor,
    head: Linear,
    patch: Patch,
    out_dim: usize,
    eps: f64,
}

impl Head {
    fn new(dim: usize, out_dim: usize, patch: Patch, eps: f64, vb: VarBuilder) -> Result<Self> {
        let vb = vb.to_dtype(DType::F32);
        Ok(Self {
            modulation: vb.get((1, 2, dim), "modulation")?,
            head: Linear::new(dim, patch.volume() * out_dim, vb.pp("head"))?,
            patch,
            out_dim,
            eps,
        })
    }

    fn forward(&self, h: &Tensor, time: &TimeCond, (f, gh, gw): (usize, usize, usize)) -> Result<Tensor> {
        let m = self.modulation.broadcast_add(&time.embedding().unsqueeze(1)?)?.chunk(2, 1)?;
        let x = layer_norm_modulate(&h.to_dtype(DType::F32)?, &m[0], &m[1], self.eps)?;
        let z = self.head.forward(&x)?;
        let b = z.dim(0)?;
        // token (f, h, w), feature ((kt·ph + kh)·pw + kw)·C + c
        unpatchify(&z.reshape((b, f, gh, gw, self.patch.volume() * self.out_dim))?, self.patch, self.out_dim)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn patch_embedding_is_the_strided_conv() {
        let (c, dim) = (2, 3);
        let patch = Patch { t: 1, h: 2, w: 2 };
        let wv: Vec<f32> = (0..dim * c * 4).map(|i| (i as f32 * 0.37).sin()).collect();
        let weight = Tensor::from_vec(wv.clone(), (dim, c, 1, 2, 2), &Device::Cpu).unwrap();
        let bias = Tensor::new(&[0.1f32, -0.2, 0.3], &Device::Cpu).unwrap();
        let pe = PatchEmbedding { weight, bias, patch };
        // latent [1, 2, 2, 4, 2]: 2 frames, 2×1 patches per frame → 4 tokens
        let xv: Vec<f32> = (0..2 * 2 * 4 * 2).map(|i| (i as f32 * 0.11).cos()).collect();
        let x = Tensor::from_vec(xv.clone(), (1, c, 2, 4, 2), &Device::Cpu).unwrap();
        let y = pe.forward(&x).unwrap().squeeze(0).unwrap().to_vec2::<f32>().unwrap();
        assert_eq!(y.len(), 4);
        let at = |ch: usize, f: usize, yy: usize, xx: usize| xv[((ch * 2 + f) * 4 + yy) * 2 + xx];
        for f in 0..2 {
            for hp in 0..2 {
                let token = f * 2 + hp;
                for o in 0..dim {
                    let mut want = [0.1f32, -0.2, 0.3][o] as f64;
                    for ch in 0..c {
                        for kh in 0..2 {
                            for kw in 0..2 {
                                want += (wv[((o * c + ch) * 2 + kh) * 2 + kw] * at(ch, f, 2 * hp + kh, kw)) as f64;
                            }
                        }
                    }
                    assert!((y[token][o] as f64 - want).abs() < 1e-5, "token {token} out {o}");
                }
            }
        }
    }

    #[test]
    fn head_unpatchify_follows_the_spec_index_rule() {
        // spec §6: token (f, h, w), output index k = (q·2 + r)·C + ch → velocity[ch, f, 2h+q, 2w+r]
        let (dim, c) = (2, 3);
        let patch = Patch { t: 1, h: 2, w: 2 };
        let dev = &Device::Cpu;
        let k = patch.volume() * c;
        // z[token, k] = k + 100·LN(h)[0], and LN of a 2-vector is ±1: the sign marks the token
        let weight = Tensor::from_vec((0..k).flat_map(|_| [100f32, 0.]).collect::<Vec<_>>(), (k, dim), dev).unwrap();
        let bias = Tensor::arange(0f32, k as f32, dev).unwrap();
        let tensors = [
            ("modulation", Tensor::zeros((1, 2, dim), DType::F32, dev).unwrap()),
            ("head.weight", weight),
            ("head.bias", bias),
        ];
        let vb =
            VarBuilder::from_tensors(tensors.into_iter().map(|(k, t)| (k.to_string(), t)).collect(), DType::F32, dev);
        let head = Head::new(dim, c, patch, 1e-12, vb).unwrap();
        let signs = [1f32, -1., -1., 1.]; // grid (F, H, W) = (2, 1, 2)
        let h = Tensor::from_vec(signs.iter().flat_map(|s| [*s, -*s]).collect::<Vec<_>>(), (1, 4, dim), dev).unwrap();
        let time = TimeCond {
            e: Tensor::zeros((1, dim), DType::F32, dev).unwrap(),
            proj: Tensor::zeros((1, 6, dim), DType::F32, dev).unwrap(),
        };
        let v = head.forward(&h, &time, (2, 1, 2)).unwrap();
        assert_eq!(v.dims(), &[1, c, 2, 2, 4]);
        let v: Vec<f32> = v.flatten_all().unwrap().to_vec1().unwrap();
        for ch in 0..c {
            for f in 0..2 {
                for (hh, q, w, r) in (0..2).flat_map(|q| (0..2).flat_map(move |w| (0..2).map(move |r| (0, q, w, r)))) {
                    let got = v[((ch * 2 + f) * 2 + 2 * hh + q) * 4 + 2 * w + r];
                    let want = ((q * 2 + r) * c + ch) as f32 + 100.0 * signs[(f + hh) * 2 + w];
                    assert!((got - want).abs() < 1e-3, "ch {ch} f {f} q {q} w {w} r {r}: {got} vs {want}");
                }
            }
        }
    }
}
