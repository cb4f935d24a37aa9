//! Sinusoidal timestep features `[cos(t·ω_0..h), sin(t·ω_0..h)]` (cosines first).

use candle_core::{DType, Device, Result, Tensor};

use crate::nn::Memo;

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

/// Values that depend on the timesteps alone (a model's time-embedding rows: sinusoid, time
/// MLP, modulation projection), kept per timestep vector. A replan visits the same few schedule
/// times every time, so after the first replan a step's embedding launches no time-MLP
/// kernels. Holds at most [`TimeRows::KEPT`] vectors (then starts over); clones share the store.
#[derive(Clone, Debug)]
pub struct TimeRows<V> {
    rows: Memo<Vec<u64>, V>,
}

impl<V: Clone> Default for TimeRows<V> {
    fn default() -> Self {
        Self { rows: Memo::new(Self::KEPT) }
    }
}

impl<V: Clone> TimeRows<V> {
    /// A schedule has 10 to 50 times; stateful replans add no new ones.
    pub const KEPT: usize = 256;

    /// The kept value of `ts` (compared bit for bit), or `compute()` kept for the next call.
    pub fn get_or_compute(&self, ts: &[f64], compute: impl FnOnce() -> Result<V>) -> Result<V> {
        self.rows.get_or_build(ts.iter().map(|t| t.to_bits()).collect(), compute)
    }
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

    #[test]
    fn time_rows_compute_once_per_timestep_vector() {
        let rows = TimeRows::<Tensor>::default();
        let calls = std::cell::Cell::new(0);
        let get = |ts: &[f64]| {
            rows.get_or_compute(ts, || {
                calls.set(calls.get() + 1);
                Tensor::new(ts, &Device::Cpu)
            })
            .unwrap()
        };
        let a = get(&[999.0]);
        assert_eq!(get(&[999.0]).id(), a.id());
        assert_eq!(get(&[999.0, 1.0]).to_vec1::<f64>().unwrap(), vec![999.0, 1.0]);
        assert_eq!(calls.get(), 2);
        // -0.0 and 0.0 differ bitwise: no collision between distinct keys
        get(&[0.0]);
        get(&[-0.0]);
        assert_eq!(calls.get(), 4);
    }
}
