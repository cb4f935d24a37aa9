//! `t_embedder` + `t_embedding_norm`: per-frame timestep embedding (spec §3.1 step 4).

use candle_core::{DType, Module, Result, Tensor};
use candle_nn::VarBuilder;
use wamachine_core::nn::{sinusoid, timestep_frequencies, Linear};

use super::RmsNormF32;
use crate::config::Config;

/// Sinusoid base (spec §3.5).
const BASE: f64 = 10000.0;

/// `TimestepEmbedding` with AdaLN-LoRA at `t_embedder.1` (index 0 is the parameter-free
/// sinusoid module): `a = W_2·SiLU(W_1·s)`.
#[derive(Clone, Debug)]
pub(crate) struct TimestepEmbedder {
    linear_1: Linear,
    linear_2: Linear,
    /// `ω_i = 10000^(−i/(D/2))` (f32), kept on the device: no upload per forward.
    freqs: Tensor,
}

impl TimestepEmbedder {
    pub(crate) fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let d = cfg.model_channels;
        let vb = vb.pp("1");
        Ok(Self {
            linear_1: Linear::no_bias(d, d, vb.pp("linear_1"))?,
            linear_2: Linear::no_bias(d, 3 * d, vb.pp("linear_2"))?,
            freqs: timestep_frequencies(d / 2, BASE, DType::F32, vb.device())?,
        })
    }

    /// The AdaLN-LoRA term `[B, T, 3D]` of a sinusoid `[B, T, D]`.
    pub(crate) fn forward(&self, sinusoid: &Tensor) -> Result<Tensor> {
        self.linear_2.forward(&self.linear_1.forward(sinusoid)?.silu()?)
    }
}

/// The time embedding of one forward, shared by every block and the final layer
/// (`[B, T, ·]`, per latent frame, in the compute dtype).
#[derive(Clone, Debug)]
pub struct TimeEmbedding {
    /// `s = [cos(τ·ω) | sin(τ·ω)]`, `ω_i = 10000^(−i/(D/2))`.
    pub sinusoid: Tensor,
    /// `e = RMSNorm(s; g_t)`: the AdaLN conditioning vector.
    pub emb: Tensor,
    /// `SiLU(e)`, the input of every AdaLN modulation.
    pub emb_silu: Tensor,
    /// `a = W_2·SiLU(W_1·s)` `[B, T, 3D]`, added to every modulation.
    pub adaln_lora: Tensor,
}

/// `TimeEmbedding` of `timesteps` `[B, T]`. In a bf16 net the timesteps are rounded to bf16
/// before the sinusoid, which is computed in f32 and cast to bf16 (spec §3.6); the RMSNorm runs
/// in f32.
pub(crate) fn time_embedding(
    embedder: &TimestepEmbedder,
    norm: &RmsNormF32,
    timesteps: &Tensor,
    dim: usize,
    dtype: DType,
) -> Result<TimeEmbedding> {
    let tau = timesteps.to_dtype(dtype)?.to_dtype(DType::F32)?;
    if embedder.freqs.dim(0)? != dim / 2 {
        candle_core::bail!("time embedding of width {dim} with {} frequencies", embedder.freqs.dim(0)?);
    }
    let sinusoid = sinusoid(&tau, &embedder.freqs)?.to_dtype(dtype)?;
    let adaln_lora = embedder.forward(&sinusoid)?;
    let emb = norm.forward(&sinusoid)?;
    let emb_silu = emb.silu()?;
    Ok(TimeEmbedding { sinusoid, emb, emb_silu, adaln_lora })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use candle_nn::VarMap;
    use wamachine_core::nn::timestep_sinusoid;

    #[test]
    fn sinusoid_norm_and_lora() {
        let d = &Device::Cpu;
        let cfg = Config { model_channels: 4, num_heads: 1, ..Config::libero_2b() };
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, d);
        let emb = TimestepEmbedder::new(&cfg, vb.pp("t_embedder")).unwrap();
        let norm = RmsNormF32::new(4, vb.pp("t_embedding_norm")).unwrap();
        {
            let data = varmap.data().lock().unwrap();
            data["t_embedder.1.linear_1.weight"].set(&Tensor::eye(4, DType::F32, d).unwrap()).unwrap();
            let w2: Vec<f32> = (0..12).flat_map(|r| (0..4).map(move |c| if c == r % 4 { 2.0 } else { 0.0 })).collect();
            data["t_embedder.1.linear_2.weight"].set(&Tensor::from_vec(w2, (12, 4), d).unwrap()).unwrap();
            data["t_embedding_norm.weight"].set(&Tensor::new(&[1f32, 2., 1., 1.], d).unwrap()).unwrap();
        }
        let tau = Tensor::new(&[[0f32, 0.5]], d).unwrap();
        let te = time_embedding(&emb, &norm, &tau, 4, DType::F32).unwrap();
        // ω = [1, 10000^(-1/2)]; s = [cos τω0, cos τω1, sin τω0, sin τω1]
        let s = te.sinusoid.to_vec3::<f32>().unwrap();
        assert_eq!(s[0][0], vec![1., 1., 0., 0.]);
        let want = [0.5f64.cos(), 0.005f64.cos(), 0.5f64.sin(), 0.005f64.sin()];
        for (a, b) in s[0][1].iter().zip(want) {
            assert!((*a as f64 - b).abs() < 1e-7);
        }
        // e = s / rms(s) · g; at τ = 0: rms = sqrt(0.5)
        let e = te.emb.to_vec3::<f32>().unwrap();
        let r = (0.5f64 + 1e-6).sqrt();
        for (a, b) in e[0][0].iter().zip([1.0 / r, 2.0 / r, 0.0, 0.0]) {
            assert!((*a as f64 - b).abs() < 1e-6);
        }
        // a = W2·SiLU(s) = 2·SiLU(s) tiled three times
        let a = te.adaln_lora.to_vec3::<f32>().unwrap();
        let silu = |x: f64| x / (1.0 + (-x).exp());
        for (j, v) in a[0][1].iter().enumerate() {
            assert!((*v as f64 - 2.0 * silu(want[j % 4])).abs() < 1e-6);
        }
    }

    /// bf16 net: the sinusoid is the bf16 cast of the f32 sinusoid of the bf16-rounded timesteps.
    #[test]
    fn bf16_rounds_timesteps_first() {
        let d = &Device::Cpu;
        let cfg = Config { model_channels: 256, num_heads: 16, ..Config::libero_2b() };
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::BF16, d);
        let emb = TimestepEmbedder::new(&cfg, vb.pp("t_embedder")).unwrap();
        let norm = RmsNormF32::new(256, vb.pp("t_embedding_norm")).unwrap();
        let taus: Vec<f32> = (0..64).map(|i| 0.8 + 0.2 * i as f32 / 64.0 + 1e-4).collect();
        let tau = Tensor::from_vec(taus, (1, 64), d).unwrap();
        let got = time_embedding(&emb, &norm, &tau, 256, DType::BF16).unwrap().sinusoid;
        assert_eq!(got.dtype(), DType::BF16);
        let sinusoid = |t: &Tensor| {
            timestep_sinusoid(t, 128, BASE, DType::F32)
                .unwrap()
                .to_dtype(DType::BF16)
                .unwrap()
                .to_dtype(DType::F32)
                .unwrap()
        };
        let rounded = tau.to_dtype(DType::BF16).unwrap().to_dtype(DType::F32).unwrap();
        let diff =
            |a: &Tensor, b: &Tensor| (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        let got = got.to_dtype(DType::F32).unwrap();
        assert_eq!(diff(&got, &sinusoid(&rounded)), 0.0);
        assert!(diff(&got, &sinusoid(&tau)) > 0.0, "rounding the timesteps must matter for some τ");
    }
}
