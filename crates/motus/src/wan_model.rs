//! The video expert, keys `video_model.wan_model.*`: the Wan2.2-TI2V DiT (spec §2.1) whose
//! blocks are the video third of each coupled layer group.

use candle_core::{DType, Module, Result, Tensor};
use candle_nn::VarBuilder;
use wamachine_core::nn::wan::{Block, BlockDims, Head, Mlp, PatchEmbedding, TimeCond, TimeEmbedding};
use wamachine_core::nn::{unpatchify, Activation, Patch};

use crate::config::Config;

/// `video_model.wan_model`: embeddings, 30 blocks and the head.
#[derive(Clone, Debug)]
pub struct WanModel {
    patch_embedding: PatchEmbedding,
    text_embedding: Mlp,
    /// `time_embedding.{0,2}`, `time_projection.1`, in f32 (spec §7.1).
    time: TimeEmbedding,
    pub(crate) blocks: Vec<Block>,
    /// `head`, in f32 as the official nested f32 autocast runs it.
    head: Head,
    out_dim: usize,
    text_len: usize,
}

impl WanModel {
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let v = &cfg.video;
        let [t, h, w] = v.patch_size;
        let patch = Patch { t, h, w };
        let dims = BlockDims { dim: v.dim, heads: v.num_heads, head_dim: cfg.head_dim(), ffn_dim: v.ffn_dim };
        let blocks =
            (0..v.num_layers).map(|l| Block::new(&dims, v.eps, vb.pp(format!("blocks.{l}")))).collect::<Result<_>>()?;
        Ok(Self {
            patch_embedding: PatchEmbedding::new(v.in_dim, v.dim, patch, vb.pp("patch_embedding"))?,
            text_embedding: Mlp::new(v.text_dim, v.dim, Activation::GeluTanh, vb.pp("text_embedding"))?,
            time: TimeEmbedding::new(v.freq_dim, v.dim, vb.to_dtype(DType::F32))?,
            blocks,
            head: Head::new(v.dim, patch.volume() * v.out_dim, v.eps, "head", vb.pp("head").to_dtype(DType::F32))?,
            out_dim: v.out_dim,
            text_len: v.text_len,
        })
    }

    pub(crate) fn patch(&self) -> Patch {
        self.patch_embedding.patch()
    }

    /// `h_v^0` `[B, F'·H'·W', D]` (f32) of a latent `[B, C, F, H, W]` (spec §4.4).
    pub(crate) fn embed(&self, latent: &Tensor) -> Result<Tensor> {
        self.patch_embedding.forward(latent)
    }

    /// Video time conditioning `e_v`, `E_v` (spec §4.3), one row per timestep of `ts`.
    pub(crate) fn time(&self, ts: &[f64]) -> Result<TimeCond> {
        self.time.forward(ts)
    }

    /// The same of the timesteps `t [B]` already on the device (f64; a training batch's draws).
    pub(crate) fn time_tensor(&self, t: &Tensor) -> Result<TimeCond> {
        self.time.forward_tensor(t)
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

    /// Velocity `[B, C_out, F, H, W]` (f32) from `h_v^L` `[B, L_v, D]` on the patch grid and the
    /// time embedding `e_v` `[1, D]` (spec §6).
    pub(crate) fn head(&self, h: &Tensor, e: &Tensor, grid: (usize, usize, usize)) -> Result<Tensor> {
        velocity(&self.head.forward(h, e)?, self.patch(), self.out_dim, grid)
    }
}

/// Head tokens `z` `[B, F'·H'·W', pt·ph·pw·C]` → velocity `[B, C, F, H, W]`: token (f, h, w),
/// feature ((kt·ph + kh)·pw + kw)·C + c (spec §6).
fn velocity(z: &Tensor, patch: Patch, out_dim: usize, (f, gh, gw): (usize, usize, usize)) -> Result<Tensor> {
    let b = z.dim(0)?;
    unpatchify(&z.reshape((b, f, gh, gw, patch.volume() * out_dim))?, patch, out_dim)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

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
        let head = Head::new(dim, k, 1e-12, "head", vb).unwrap();
        let signs = [1f32, -1., -1., 1.]; // grid (F, H, W) = (2, 1, 2)
        let h = Tensor::from_vec(signs.iter().flat_map(|s| [*s, -*s]).collect::<Vec<_>>(), (1, 4, dim), dev).unwrap();
        let e = Tensor::zeros((1, dim), DType::F32, dev).unwrap();
        let v = velocity(&head.forward(&h, &e).unwrap(), patch, c, (2, 1, 2)).unwrap();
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
