//! Modules of the Motus action and und experts: the `mlp3x_silu` encoders and the projection of
//! an expert into the joint-attention head space. The Wan modules (linears, FFN, time
//! embedding) are [`wamachine_core::nn`]'s.
//!
//! Precision (spec §7.1): a [`Linear`] casts its input to its weight dtype, so with bf16 weights
//! every GEMM takes bf16 inputs and returns bf16 (CUDA autocast); modules the official run keeps
//! in f32 (time embeddings, modulation tables, the video head) are built from an f32
//! `VarBuilder` and therefore compute in f32 whatever the model dtype.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;
use wamachine_core::nn::{Linear, RmsNorm};

/// `mlp3(x) = L3(SiLU(L2(SiLU(L1(x)))))`, keys `.0`, `.2`, `.4` (spec §4; state/action
/// encoders and the VLM adapter).
#[derive(Clone, Debug)]
pub(crate) struct Mlp3 {
    l0: Linear,
    l2: Linear,
    l4: Linear,
}

impl Mlp3 {
    pub(crate) fn new(in_dim: usize, dim: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            l0: Linear::new(in_dim, dim, vb.pp("0"))?,
            l2: Linear::new(dim, dim, vb.pp("2"))?,
            l4: Linear::new(dim, dim, vb.pp("4"))?,
        })
    }
}

impl Module for Mlp3 {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let x = self.l0.forward(x)?.silu()?;
        let x = self.l2.forward(&x)?.silu()?;
        self.l4.forward(&x)
    }
}

/// Projection of the action or und expert into the video's head space (spec §5 step 2):
/// `wan_<x>_qkv` `[3, heads, D_e, head_dim]` (no bias), RMS norms of q and k over the flattened
/// `heads·head_dim`, `wan_<x>_o` `heads·head_dim → D_e` (no bias). No RoPE.
#[derive(Clone, Debug)]
pub(crate) struct HeadSpace {
    qkv: Tensor,
    norm_q: RmsNorm,
    norm_k: RmsNorm,
    pub(crate) o: Linear,
    heads: usize,
    head_dim: usize,
}

impl HeadSpace {
    /// `expert` is `action` or `und` (the key infix).
    pub(crate) fn new(
        expert: &str,
        dim: usize,
        heads: usize,
        head_dim: usize,
        eps: f64,
        vb: VarBuilder,
    ) -> Result<Self> {
        let inner = heads * head_dim;
        Ok(Self {
            qkv: vb.get((3, heads, dim, head_dim), &format!("wan_{expert}_qkv"))?,
            norm_q: RmsNorm::new(inner, eps, vb.pp(format!("wan_{expert}_norm_q")))?,
            norm_k: RmsNorm::new(inner, eps, vb.pp(format!("wan_{expert}_norm_k")))?,
            o: Linear::no_bias(inner, dim, vb.pp(format!("wan_{expert}_o")))?,
            heads,
            head_dim,
        })
    }

    /// `x` `[B, L, D_e]` → normalized q, k and v, each `[B, heads, L, head_dim]`:
    /// `Q[t, j, :] = Σ_c x[t, c]·P[0, j, c, :]` as one batched GEMM over the 3·heads slices.
    pub(crate) fn qkv(&self, x: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
        let (b, l, d) = x.dims3()?;
        let (h, hd) = (self.heads, self.head_dim);
        let w = self.qkv.reshape((3 * h, d, hd))?;
        let x = x.to_dtype(w.dtype())?.reshape((1, b * l, d))?.broadcast_as((3 * h, b * l, d))?;
        // [3·h, B·L, hd] → [3, B, L, h, hd]
        let y = x.matmul(&w)?.reshape((3, h, b, l, hd))?.permute((0, 2, 3, 1, 4))?;
        let normed = |i: usize, norm: &RmsNorm| -> Result<Tensor> {
            let t = y.get(i)?.reshape((b, l, h * hd))?;
            norm.forward(&t)?.reshape((b, l, h, hd))?.transpose(1, 2)?.contiguous()
        };
        let q = normed(0, &self.norm_q)?;
        let k = normed(1, &self.norm_k)?;
        let v = y.get(2)?.transpose(1, 2)?.contiguous()?;
        Ok((q, k, v))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use std::collections::HashMap;

    fn vb_of(tensors: Vec<(&str, Tensor)>) -> VarBuilder<'static> {
        let map: HashMap<String, Tensor> = tensors.into_iter().map(|(k, v)| (k.to_string(), v)).collect();
        VarBuilder::from_tensors(map, DType::F32, &Device::Cpu)
    }

    fn seq(n: usize, scale: f32, shape: &[usize]) -> Tensor {
        let v: Vec<f32> = (0..n).map(|i| ((i as f32 * 0.731 + 0.3) * scale).sin()).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    #[test]
    fn head_space_projection_is_the_per_head_einsum() {
        let (h, d, hd, l) = (2, 3, 4, 5);
        let p = seq(3 * h * d * hd, 1.0, &[3, h, d, hd]);
        let g = seq(h * hd, 0.5, &[h * hd]).affine(0.1, 1.0).unwrap();
        let o = seq(d * h * hd, 0.7, &[d, h * hd]);
        let vb = vb_of(vec![
            ("wan_und_qkv", p.clone()),
            ("wan_und_norm_q.weight", g.clone()),
            ("wan_und_norm_k.weight", g.clone()),
            ("wan_und_o.weight", o),
        ]);
        let eps = 1e-5;
        let proj = HeadSpace::new("und", d, h, hd, eps, vb).unwrap();
        let x = seq(l * d, 1.3, &[1, l, d]);
        let (q, _, v) = proj.qkv(&x).unwrap();
        assert_eq!(q.dims(), &[1, h, l, hd]);
        let p: Vec<f32> = p.flatten_all().unwrap().to_vec1().unwrap();
        let (x, g) = (x.squeeze(0).unwrap().to_vec2::<f32>().unwrap(), g.to_vec1::<f32>().unwrap());
        let at = |i: usize, j: usize, c: usize, e: usize| p[((i * h + j) * d + c) * hd + e];
        let (q, v) = (q.squeeze(0).unwrap().to_vec3::<f32>().unwrap(), v.squeeze(0).unwrap().to_vec3::<f32>().unwrap());
        for t in 0..l {
            // hand einsum, then RMS over the flattened heads·head_dim, then the weight
            let raw = |i: usize| -> Vec<f64> {
                (0..h * hd).map(|je| (0..d).map(|c| x[t][c] as f64 * at(i, je / hd, c, je % hd) as f64).sum()).collect()
            };
            let rq = raw(0);
            let rms = (rq.iter().map(|a| a * a).sum::<f64>() / (h * hd) as f64 + eps).sqrt();
            let rv = raw(2);
            for je in 0..h * hd {
                let want_q = rq[je] / rms * g[je] as f64;
                assert!((q[je / hd][t][je % hd] as f64 - want_q).abs() < 1e-5, "q t={t} {je}");
                assert!((v[je / hd][t][je % hd] as f64 - rv[je]).abs() < 1e-5, "v t={t} {je}");
            }
        }
    }

    #[test]
    fn mlp3_matches_hand_values() {
        let vb = vb_of(vec![
            ("0.weight", Tensor::new(&[[1f32, -1.], [0.5, 2.]], &Device::Cpu).unwrap()),
            ("0.bias", Tensor::new(&[0f32, 1.], &Device::Cpu).unwrap()),
            ("2.weight", Tensor::new(&[[1f32, 0.], [0., 1.]], &Device::Cpu).unwrap()),
            ("2.bias", Tensor::new(&[0f32, 0.], &Device::Cpu).unwrap()),
            ("4.weight", Tensor::new(&[[2f32, 0.], [1., 1.]], &Device::Cpu).unwrap()),
            ("4.bias", Tensor::new(&[1f32, 0.], &Device::Cpu).unwrap()),
        ]);
        let x = Tensor::new(&[[1f32, 2.]], &Device::Cpu).unwrap();
        let silu = |v: f64| v / (1.0 + (-v).exp());
        // L1: [1−2, 0.5+4+1] = [−1, 5.5]; SiLU; identity L2; SiLU; L3
        let a = [silu(silu(-1.0)), silu(silu(5.5))];
        let want = [2.0 * a[0] + 1.0, a[0] + a[1]];
        let got = Mlp3::new(2, 2, vb).unwrap().forward(&x).unwrap().to_vec2::<f32>().unwrap();
        for (g, w) in got[0].iter().zip(want) {
            assert!((*g as f64 - w).abs() < 1e-6);
        }
    }
}
