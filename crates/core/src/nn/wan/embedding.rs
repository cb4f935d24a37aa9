//! The embeddings and the output head of a Wan DiT: `patch_embedding`, `text_embedding`,
//! `time_embedding` + `time_projection`, `head`.

use candle_core::{DType, Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::{grouped, modulation_rows, ungrouped};
use crate::nn::{layer_norm_modulate, patchify, timestep_sinusoid, Activation, Linear, Patch, TimeRows};

/// `Linear₂(act(Linear₀(x)))` with checkpoint keys `0.*` and `2.*` (`text_embedding` with
/// GELU-tanh, `time_embedding` with SiLU); the result in the compute dtype.
#[derive(Clone, Debug)]
pub struct Mlp {
    fc0: Linear,
    fc2: Linear,
    act: Activation,
}

impl Mlp {
    /// `in_dim → dim → dim`.
    pub fn new(in_dim: usize, dim: usize, act: Activation, vb: VarBuilder) -> Result<Self> {
        Ok(Self { fc0: Linear::new(in_dim, dim, vb.pp("0"))?, fc2: Linear::new(dim, dim, vb.pp("2"))?, act })
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&self.act.forward(&self.fc0.forward(x)?)?)
    }
}

/// The time conditioning of one call: `e = time_embedding(sin_emb(t))` `[n, D]` and
/// `m = time_projection.1(SiLU(e))` `[n, 6, D]`, both f32, one row per timestep.
#[derive(Clone, Debug)]
pub struct TimeCond {
    e: Tensor,
    m: Tensor,
}

impl TimeCond {
    /// `e` `[n, D]` (the head's modulation input).
    pub fn embedding(&self) -> &Tensor {
        &self.e
    }

    /// `m` `[n, 6, D]`: (shift₁, scale₁, gate₁, shift₂, scale₂, gate₂) before each block adds
    /// its own modulation table.
    pub fn projection(&self) -> &Tensor {
        &self.m
    }

    /// The n rows as one modulation group of each of n samples, `e [n, 1, D]`, `m [n, 1, 6, D]`
    /// (a batch trained at one timestep per sample; [`Head`] and [`super::Modulation`] read the
    /// per-sample forms).
    pub fn per_sample(&self) -> Result<Self> {
        Ok(Self { e: self.e.unsqueeze(1)?, m: self.m.unsqueeze(1)? })
    }
}

#[cfg(feature = "cuda")]
impl crate::graphs::GraphInput for TimeCond {
    fn tensors(&self) -> Vec<&Tensor> {
        vec![&self.e, &self.m]
    }
    fn deep_copy(&self) -> Result<Self> {
        use crate::graphs::fresh;
        Ok(Self { e: fresh(&self.e)?, m: fresh(&self.m)? })
    }
}

/// `time_embedding.{0,2}` (SiLU between) and `time_projection.1` (after a SiLU) of one expert:
/// `e = time_embedding(sin_emb(t))`, `m = time_projection.1(SiLU(e))` reshaped to 6 rows of D.
/// The sinusoid `[cos(t·ω) | sin(t·ω)]`, `ω_i = 10000^(−i/(F/2))`, is evaluated in f64 (t on the
/// 0..1000 scale) and rounded to f32, as the official code does; the MLPs run in the weight
/// dtype. A [`TimeCond`] depends on t alone: kept per timestep vector ([`TimeRows`]).
#[derive(Clone, Debug)]
pub struct TimeEmbedding {
    time_embedding: Mlp,
    time_projection: Linear,
    freq_dim: usize,
    dim: usize,
    rows: TimeRows<TimeCond>,
}

impl TimeEmbedding {
    /// `vb` is the expert's root (keys `time_embedding.*`, `time_projection.1.*`); `freq_dim`
    /// is the sinusoid's width F.
    pub fn new(freq_dim: usize, dim: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            time_embedding: Mlp::new(freq_dim, dim, Activation::Silu, vb.pp("time_embedding"))?,
            time_projection: Linear::new(dim, 6 * dim, vb.pp("time_projection").pp("1"))?,
            freq_dim,
            dim,
            rows: TimeRows::default(),
        })
    }

    /// The conditioning of the timesteps `ts` (0..1000 scale), one row each; kept per `ts`
    /// unless the weights are trainable (then every call sees their current values).
    pub fn forward(&self, ts: &[f64]) -> Result<TimeCond> {
        let compute = || self.forward_tensor(&Tensor::new(ts, self.time_projection.device())?);
        if self.time_projection.is_trainable() {
            return compute();
        }
        self.rows.get_or_compute(ts, compute)
    }

    /// The conditioning of the timesteps `t [B]` (f64, 0..1000 scale) already on the device
    /// (a training step's per-sample draws), never kept.
    pub fn forward_tensor(&self, t: &Tensor) -> Result<TimeCond> {
        let sin = timestep_sinusoid(&t.to_dtype(DType::F64)?, self.freq_dim / 2, 10000.0, DType::F64)?;
        let e = self.time_embedding.forward(&sin)?;
        let m =
            self.time_projection.forward(&e.silu()?)?.to_dtype(DType::F32)?.reshape((t.elem_count(), 6, self.dim))?;
        Ok(TimeCond { e: e.to_dtype(DType::F32)?, m })
    }
}

/// `patch_embedding`: Conv3d with kernel = stride = patch, applied as a GEMM on patches
/// flattened in (channel, kt, kh, kw) order.
#[derive(Clone, Debug)]
pub struct PatchEmbedding {
    proj: Linear,
    patch: Patch,
}

impl PatchEmbedding {
    /// `weight [D, C, pt, ph, pw]`, `bias [D]`.
    pub fn new(in_dim: usize, dim: usize, patch: Patch, vb: VarBuilder) -> Result<Self> {
        let weight =
            vb.get((dim, in_dim, patch.t, patch.h, patch.w), "weight")?.reshape((dim, in_dim * patch.volume()))?;
        let bias = vb.get(dim, "bias")?;
        Ok(Self { proj: Linear::from_weights(weight, Some(bias)), patch })
    }

    pub fn patch(&self) -> Patch {
        self.patch
    }

    /// `[B, C, T, H, W]` → tokens `[B, S, D]` (f32), frame-major, then row, then column.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let p = patchify(&x.to_dtype(self.proj.dtype())?, self.patch)?;
        let (b, f, h, w, n) = p.dims5()?;
        self.proj.forward(&p.reshape((b, f * h * w, n))?)?.to_dtype(DType::F32)
    }
}

/// The output head: `(s, c) = modulation + e`, `o = Linear(LN(h)·(1 + c) + s)` with `e` one
/// time-embedding row per group of consecutive tokens (per latent frame, or one for all).
#[derive(Clone, Debug)]
pub struct Head {
    /// `[2, D]` (row 0 shift, row 1 scale), f32.
    modulation: Tensor,
    linear: Linear,
    eps: f64,
}

impl Head {
    /// `modulation [1, 2, D]` (read in f32) and the linear D → `out_dim` under `linear`
    /// (`head`; Motus's action decoder: `action_head.0`).
    pub fn new(dim: usize, out_dim: usize, eps: f64, linear: &str, vb: VarBuilder) -> Result<Self> {
        let modulation = vb.to_dtype(DType::F32).get((1, 2, dim), "modulation")?.reshape((2, dim))?;
        Ok(Self { modulation, linear: Linear::new(dim, out_dim, vb.pp(linear))?, eps })
    }

    /// `h [B, S, D]` (normed in f32), `e [G, D]` (or `[B, G, D]`, per sample) → `[B, S, out_dim]`
    /// in the linear's dtype.
    pub fn forward(&self, h: &Tensor, e: &Tensor) -> Result<Tensor> {
        let m = modulation_rows(&self.modulation, &e.unsqueeze(e.rank() - 1)?)?;
        let h = grouped(&h.to_dtype(DType::F32)?, e.dim(e.rank() - 2)?)?;
        self.linear.forward(&ungrouped(&layer_norm_modulate(&h, &m[0], &m[1], self.eps)?)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use std::collections::HashMap;

    fn t(n: usize, shape: &[usize], salt: f64) -> Tensor {
        let v: Vec<f32> = (0..n).map(|i| ((i as f64 * 0.37 + salt).sin()) as f32).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    fn vb_of(tensors: Vec<(&str, Tensor)>) -> VarBuilder<'static> {
        let map: HashMap<String, Tensor> = tensors.into_iter().map(|(k, v)| (k.to_string(), v)).collect();
        VarBuilder::from_tensors(map, DType::F32, &Device::Cpu)
    }

    #[test]
    fn time_embedding_matches_hand_computation() {
        // freq 2 (half 1: emb(t) = [cos t, sin t]), D = 1: every weight a scalar.
        let d = &Device::Cpu;
        let s = |v: &[f32], shape: &[usize]| Tensor::from_vec(v.to_vec(), shape, d).unwrap();
        let vb = vb_of(vec![
            ("time_embedding.0.weight", s(&[0.5, -1.0], &[1, 2])),
            ("time_embedding.0.bias", s(&[0.25], &[1])),
            ("time_embedding.2.weight", s(&[2.0], &[1, 1])),
            ("time_embedding.2.bias", s(&[-0.1], &[1])),
            ("time_projection.1.weight", s(&[1., 2., 3., 4., 5., 6.], &[6, 1])),
            ("time_projection.1.bias", s(&[0.; 6], &[6])),
        ]);
        let te = TimeEmbedding::new(2, 1, vb).unwrap();
        let time = te.forward(&[0.0, 2.0]).unwrap();
        let (e, m) = (time.embedding(), time.projection());
        let silu = |x: f64| x / (1.0 + (-x).exp());
        for (row, t) in [0.0f64, 2.0].into_iter().enumerate() {
            let z = 0.5 * t.cos() - t.sin() + 0.25;
            let want_e = 2.0 * silu(z) - 0.1;
            let got_e = e.get(row).unwrap().to_vec1::<f32>().unwrap()[0] as f64;
            assert!((got_e - want_e).abs() < 1e-6, "e({t}) = {got_e}, want {want_e}");
            let got_m = m.get(row).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
            for (i, g) in got_m.iter().enumerate() {
                let want = (i + 1) as f64 * silu(want_e);
                assert!((*g as f64 - want).abs() < 1e-6, "m({t})[{i}]");
            }
        }
        assert_eq!(m.dims(), &[2, 6, 1]);
        // a second call returns the kept rows: the same storage, the same values
        let again = te.forward(&[0.0, 2.0]).unwrap();
        assert_eq!(again.embedding().id(), e.id());
        assert_eq!(again.projection().to_vec3::<f32>().unwrap(), m.to_vec3::<f32>().unwrap());
    }

    fn sines(n: usize, scale: f32, shape: &[usize]) -> Tensor {
        let v: Vec<f32> = (0..n).map(|i| ((i as f32 * 0.731 + 0.3) * scale).sin()).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    #[test]
    fn time_embedding_matches_a_hand_mlp_at_t_700() {
        let (freq, dim) = (4, 2);
        let w0 = sines(dim * freq, 1.0, &[dim, freq]);
        let w2 = sines(dim * dim, 0.6, &[dim, dim]);
        let wp = sines(6 * dim * dim, 0.9, &[6 * dim, dim]);
        let bias = |n: usize, s: f32| sines(n, s, &[n]).affine(0.1, 0.0).unwrap();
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
        let out = te.forward(&[t]).unwrap();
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
    fn patch_embedding_is_the_strided_conv() {
        // token (f, i, j) = W · vec(x[:, f, 2i:2i+2, 2j:2j+2]) + b, flattened (c, kt, kh, kw)
        let (w, b, x) = (t(3 * 8, &[3, 2, 1, 2, 2], 0.1), t(3, &[3], 0.2), t(2 * 2 * 4 * 6, &[1, 2, 2, 4, 6], 0.3));
        let vb = vb_of(vec![("weight", w.clone()), ("bias", b.clone())]);
        let pe = PatchEmbedding::new(2, 3, Patch { t: 1, h: 2, w: 2 }, vb).unwrap();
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
    fn head_uses_one_time_row_per_group() {
        // o = head(LN(h) ⊙ (1 + c) + s), (s, c) = modulation + e_group
        let (m, hw, hb) = (t(6, &[1, 2, 3], 0.5), t(8 * 3, &[8, 3], 0.6), t(8, &[8], 0.7));
        let vb = vb_of(vec![("modulation", m.clone()), ("head.weight", hw.clone()), ("head.bias", hb.clone())]);
        let head = Head::new(3, 8, 1e-6, "head", vb).unwrap();
        let (h, e) = (t(4 * 3, &[1, 4, 3], 0.8), t(2 * 3, &[2, 3], 0.9));
        let got = head.forward(&h, &e).unwrap().squeeze(0).unwrap().to_vec2::<f32>().unwrap();
        let v = |x: &Tensor| x.flatten_all().unwrap().to_dtype(DType::F64).unwrap().to_vec1::<f64>().unwrap();
        let (m, hw, hb, h, e) = (v(&m), v(&hw), v(&hb), v(&h), v(&e));
        for tok in 0..4 {
            let f = tok / 2; // 2 tokens per group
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
