//! Blocks shared by the three Motus experts: the `mlp3x_silu` encoders, the GELU FFN, the
//! Wan-style time embedding and the projection of an expert into the joint-attention head space.
//!
//! Precision (spec §7.1): a [`Linear`] casts its input to its weight dtype, so with bf16 weights
//! every GEMM takes bf16 inputs and returns bf16 (CUDA autocast); modules the official run keeps
//! in f32 (time embeddings, modulation tables, the video head) are built from an f32
//! `VarBuilder` and therefore compute in f32 whatever the model dtype.

use candle_core::{DType, Module, Result, Tensor};
use candle_nn::VarBuilder;
use wamachine_core::nn::{timestep_sinusoid, Activation, Linear, RmsNorm, TimeRows};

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

/// `FFN(x) = W2·GELU_tanh(W1 x + b1) + b2`, keys `ffn.0`, `ffn.2` (spec §5 step 6).
#[derive(Clone, Debug)]
pub(crate) struct Ffn {
    l0: Linear,
    l2: Linear,
}

impl Ffn {
    pub(crate) fn new(dim: usize, ffn_dim: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self { l0: Linear::new(dim, ffn_dim, vb.pp("0"))?, l2: Linear::new(ffn_dim, dim, vb.pp("2"))? })
    }
}

impl Module for Ffn {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.l2.forward(&self.l0.forward_act(x, Activation::GeluTanh)?)
    }
}

/// One network call's time conditioning of an expert (spec §4.3): `e = Lin(SiLU(Lin(sin_emb(t))))`
/// `[1, D]` and `E = Lin(SiLU(e))` as `[1, 6, D]`, both f32. The official code broadcasts t over
/// every token; the rows are identical, so one row is exact.
#[derive(Clone, Debug)]
pub struct TimeCond {
    pub(crate) e: Tensor,
    pub(crate) proj: Tensor,
}

impl TimeCond {
    /// `e` `[1, D]` (the head/decoder modulation input).
    pub fn embedding(&self) -> &Tensor {
        &self.e
    }

    /// `E` `[1, 6, D]`: (shift1, scale1, gate1, shift2, scale2, gate2) before each block adds
    /// its own modulation table.
    pub fn projection(&self) -> &Tensor {
        &self.proj
    }
}

/// `time_embedding.{0,2}` and `time_projection.1` of the video model and the action expert,
/// kept in f32 (spec §7.1). A [`TimeCond`] depends on t alone: kept per t ([`TimeRows`]).
#[derive(Clone, Debug)]
pub(crate) struct TimeEmbedding {
    l0: Linear,
    l2: Linear,
    proj: Linear,
    freq_dim: usize,
    dim: usize,
    rows: TimeRows<TimeCond>,
}

impl TimeEmbedding {
    /// `vb` is the expert's root (holding `time_embedding` and `time_projection`).
    pub(crate) fn new(freq_dim: usize, dim: usize, vb: VarBuilder) -> Result<Self> {
        let vb = vb.to_dtype(DType::F32);
        Ok(Self {
            l0: Linear::new(freq_dim, dim, vb.pp("time_embedding.0"))?,
            l2: Linear::new(dim, dim, vb.pp("time_embedding.2"))?,
            proj: Linear::new(dim, 6 * dim, vb.pp("time_projection.1"))?,
            freq_dim,
            dim,
            rows: TimeRows::default(),
        })
    }

    /// `t` on the 0..1000 scale; sinusoid in f64 (spec §4.1), MLPs in f32.
    pub(crate) fn forward(&self, t: f64) -> Result<TimeCond> {
        self.rows.get_or_compute(&[t], || self.compute(t))
    }

    fn compute(&self, t: f64) -> Result<TimeCond> {
        let device = self.l0.device();
        let t = Tensor::new(&[t], device)?;
        let sin = timestep_sinusoid(&t, self.freq_dim / 2, 10000.0, DType::F64)?;
        let e = self.l2.forward(&self.l0.forward(&sin)?.silu()?)?;
        let proj = self.proj.forward(&e.silu()?)?.reshape((1, 6, self.dim))?;
        Ok(TimeCond { e, proj })
    }
}

/// The six modulation vectors `m^l = modulation^l + E` of a block, each `[1, 1, D]` (f32).
pub(crate) fn modulation6(table: &Tensor, time: &TimeCond) -> Result<Vec<Tensor>> {
    (table + time.projection())?.chunk(6, 1)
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

#[cfg(feature = "cuda")]
impl wamachine_core::graphs::GraphInput for TimeCond {
    fn tensors(&self) -> Vec<&Tensor> {
        vec![&self.e, &self.proj]
    }
    fn deep_copy(&self) -> Result<Self> {
        use wamachine_core::graphs::fresh;
        Ok(Self { e: fresh(&self.e)?, proj: fresh(&self.proj)? })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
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
    fn time_embedding_matches_hand_mlp() {
        let (freq, dim) = (4, 2);
        let w0 = seq(dim * freq, 1.0, &[dim, freq]);
        let w2 = seq(dim * dim, 0.6, &[dim, dim]);
        let wp = seq(6 * dim * dim, 0.9, &[6 * dim, dim]);
        let bias = |n: usize, s: f32| seq(n, s, &[n]).affine(0.1, 0.0).unwrap();
        let vb = vb_of(vec![
            ("time_embedding.0.weight", w0.clone()),
            ("time_embedding.0.bias", bias(dim, 0.2)),
            ("time_embedding.2.weight", w2.clone()),
            ("time_embedding.2.bias", bias(dim, 0.4)),
            ("time_projection.1.weight", wp.clone()),
            ("time_projection.1.bias", bias(6 * dim, 0.8)),
        ]);
        let te = TimeEmbedding::new(freq, dim, vb).unwrap();
        let t = 700.0f64;
        let out = te.forward(t).unwrap();
        assert_eq!(out.projection().dims(), &[1, 6, dim]);
        // hand: sin_emb = [cos(t·ω_k), sin(t·ω_k)], ω_k = 10000^(−k/2), k = 0, 1
        let (a0, a1) = (t, t * 10000f64.powf(-0.5));
        let sin_emb = [a0.cos(), a1.cos(), a0.sin(), a1.sin()];
        let lin = |w: &Tensor, b: &Tensor, x: &[f64]| -> Vec<f64> {
            let (w, b) = (w.to_vec2::<f32>().unwrap(), b.to_vec1::<f32>().unwrap());
            w.iter()
                .zip(&b)
                .map(|(row, bi)| row.iter().zip(x).map(|(a, c)| *a as f64 * c).sum::<f64>() + *bi as f64)
                .collect()
        };
        let silu = |x: Vec<f64>| -> Vec<f64> { x.into_iter().map(|v| v / (1.0 + (-v).exp())).collect() };
        let h = silu(lin(&w0, &bias(dim, 0.2), &sin_emb));
        let e = lin(&w2, &bias(dim, 0.4), &h);
        let p = lin(&wp, &bias(6 * dim, 0.8), &silu(e.clone()));
        let got_e = out.embedding().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let got_p = out.projection().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for (g, w) in got_e.iter().zip(&e).chain(got_p.iter().zip(&p)) {
            assert!((*g as f64 - w).abs() < 1e-5, "{g} vs {w}");
        }
    }

    #[test]
    fn mlp3_and_ffn_match_hand_values() {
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
        let got = Mlp3::new(2, 2, vb.clone()).unwrap().forward(&x).unwrap().to_vec2::<f32>().unwrap();
        for (g, w) in got[0].iter().zip(want) {
            assert!((*g as f64 - w).abs() < 1e-6);
        }
        // FFN with the GELU tanh approximation: layers `0` and `2`
        let gelu = |v: f64| 0.5 * v * (1.0 + ((2.0 / std::f64::consts::PI).sqrt() * (v + 0.044715 * v.powi(3))).tanh());
        let got = Ffn::new(2, 2, vb).unwrap().forward(&x).unwrap().to_vec2::<f32>().unwrap();
        let want = [gelu(-1.0), gelu(5.5)];
        for (g, w) in got[0].iter().zip(want) {
            assert!((*g as f64 - w).abs() < 1e-6);
        }
    }
}
