//! Sinusoidal timestep features `[cos(t·ω_0..h), sin(t·ω_0..h)]` (cosines first).

use candle_core::{DType, Device, Result, Tensor};

/// `[cos(t·ω_i) | sin(t·ω_i)]` with `ω_i = base^(−i/half)`, i = 0..half, for every element of `t`
/// (output shape `t.shape() + [2·half]`, f32).
///
/// `precision` is the dtype the products and the trigonometry run in: Cosmos Policy uses F32
/// (timesteps t ∈ [0,1]); Wan-based models evaluate in F64 (t on the 0..1000 scale, where an f32
/// argument would cost ~1e-4 absolute) and cast the result.
pub fn timestep_sinusoid(t: &Tensor, half: usize, base: f64, precision: DType) -> Result<Tensor> {
    sinusoid(t, &timestep_frequencies(half, base, precision, t.device())?)
}

/// The frequencies `ω_i = base^(−i/half)` `[half]` (computed in f64, held in `precision`). On a
/// GPU building them is a host→device upload: a model calling the sinusoid every step keeps
/// them (Cosmos's 1024 frequencies exceed candle's small-upload cache).
pub fn timestep_frequencies(half: usize, base: f64, precision: DType, device: &Device) -> Result<Tensor> {
    let freqs: Vec<f64> = (0..half).map(|i| base.powf(-(i as f64) / half as f64)).collect();
    Tensor::new(freqs.as_slice(), device)?.to_dtype(precision)
}

/// [`timestep_sinusoid`] over kept [`timestep_frequencies`] (the products and the trigonometry
/// run in their dtype).
pub fn sinusoid(t: &Tensor, freqs: &Tensor) -> Result<Tensor> {
    let args = t.to_dtype(freqs.dtype())?.unsqueeze(candle_core::D::Minus1)?.broadcast_mul(freqs)?;
    Tensor::cat(&[args.cos()?, args.sin()?], candle_core::D::Minus1)?.to_dtype(DType::F32)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn cos_first_and_frequencies() {
        let t = Tensor::new(&[0f64, 500.0], &Device::Cpu).unwrap();
        let s = timestep_sinusoid(&t, 4, 10000.0, DType::F64).unwrap().to_vec2::<f32>().unwrap();
        assert_eq!(s[0], vec![1., 1., 1., 1., 0., 0., 0., 0.]);
        for i in 0..4 {
            let w = 10000f64.powf(-(i as f64) / 4.0);
            assert!((s[1][i] as f64 - (500.0 * w).cos()).abs() < 1e-7);
            assert!((s[1][4 + i] as f64 - (500.0 * w).sin()).abs() < 1e-7);
        }
    }
}
