//! The per-expert embedding MLPs (spec §2): context `text_embedding.{0,2}`, time
//! `time_embedding.{0,2}` and the modulation projection `time_projection.1`.

use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::VarBuilder;
use wamachine_core::nn::{timestep_sinusoid, Activation, Linear, TimeRows};

use crate::STREAM_DTYPE;

/// `Linear₂(act(Linear₀(x)))` with checkpoint keys `0.*` and `2.*`.
#[derive(Clone, Debug)]
pub struct Mlp {
    fc0: Linear,
    fc2: Linear,
    act: Activation,
}

impl Mlp {
    pub fn new(in_dim: usize, dim: usize, act: Activation, vb: VarBuilder) -> Result<Self> {
        Ok(Self { fc0: Linear::new(in_dim, dim, vb.pp("0"))?, fc2: Linear::new(dim, dim, vb.pp("2"))?, act })
    }

    /// Output in the compute dtype.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&self.act.forward(&self.fc0.forward(x)?)?)
    }
}

/// Time embedding and modulation projection of one expert (spec §2 "Time MLP"):
/// `e = time_embedding(emb(t))`, `m = time_projection.1(SiLU(e))` reshaped to 6 chunks of D.
///
/// `(e, m)` depends on t alone: kept per timestep vector ([`TimeRows`]).
#[derive(Clone, Debug)]
pub struct TimeEmbedding {
    time_embedding: Mlp,
    time_projection: Linear,
    freq_dim: usize,
    dim: usize,
    rows: TimeRows<(Tensor, Tensor)>,
}

impl TimeEmbedding {
    /// `vb` is the expert's root (keys `time_embedding.*`, `time_projection.1.*`).
    pub fn new(freq_dim: usize, dim: usize, vb: &VarBuilder) -> Result<Self> {
        Ok(Self {
            time_embedding: Mlp::new(freq_dim, dim, Activation::Silu, vb.pp("time_embedding"))?,
            time_projection: Linear::new(dim, 6 * dim, vb.pp("time_projection").pp("1"))?,
            freq_dim,
            dim,
            rows: TimeRows::default(),
        })
    }

    /// `(e [n, D], m [n, 6, D])` in f32 for the timesteps `ts` (0..1000 scale). The sinusoid is
    /// evaluated in f64 and rounded to f32 as the official code does, then cast to the compute
    /// dtype for the MLP.
    pub fn forward(&self, ts: &[f64], device: &Device) -> Result<(Tensor, Tensor)> {
        self.rows.get_or_compute(ts, || self.compute(ts, device))
    }

    fn compute(&self, ts: &[f64], device: &Device) -> Result<(Tensor, Tensor)> {
        let t = Tensor::new(ts, device)?;
        let emb = timestep_sinusoid(&t, self.freq_dim / 2, 10000.0, DType::F64)?;
        let e = self.time_embedding.forward(&emb)?;
        let m = self.time_projection.forward(&e.silu()?)?;
        let m = m.to_dtype(STREAM_DTYPE)?.reshape((ts.len(), 6, self.dim))?;
        Ok((e.to_dtype(STREAM_DTYPE)?, m))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    #[test]
    fn time_embedding_matches_hand_computation() {
        // freq 2 (half 1: emb(t) = [cos t, sin t]), D = 1: every weight a scalar.
        let d = &Device::Cpu;
        let s = |v: &[f32], shape: &[usize]| Tensor::from_vec(v.to_vec(), shape, d).unwrap();
        let ws = HashMap::from([
            ("time_embedding.0.weight".to_string(), s(&[0.5, -1.0], &[1, 2])),
            ("time_embedding.0.bias".to_string(), s(&[0.25], &[1])),
            ("time_embedding.2.weight".to_string(), s(&[2.0], &[1, 1])),
            ("time_embedding.2.bias".to_string(), s(&[-0.1], &[1])),
            ("time_projection.1.weight".to_string(), s(&[1., 2., 3., 4., 5., 6.], &[6, 1])),
            ("time_projection.1.bias".to_string(), s(&[0.; 6], &[6])),
        ]);
        let vb = VarBuilder::from_tensors(ws, DType::F32, d);
        let te = TimeEmbedding::new(2, 1, &vb).unwrap();
        let (e, m) = te.forward(&[0.0, 2.0], d).unwrap();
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
        let (e2, m2) = te.forward(&[0.0, 2.0], d).unwrap();
        assert_eq!(e2.id(), e.id());
        assert_eq!(m2.to_vec3::<f32>().unwrap(), m.to_vec3::<f32>().unwrap());
    }
}
