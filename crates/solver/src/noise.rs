//! The runtime's own seeded Gaussian noise.
//!
//! The official codes draw noise from numpy's `RandomState` (Cosmos) or torch CPU generators
//! (Fast-WAM, Motus); a Rust runtime does not reproduce those streams — the goldens store their
//! noise and tests inject it. For live runs each (episode, replan) gets its own generator, so
//! native and stateful runs see the same noise whatever the prefixes draw (CONVENTIONS.md).

use candle_core::{Device, Shape, Tensor};
use rand_chacha::rand_core::SeedableRng;
use rand_chacha::ChaCha12Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::error::Result;

/// A seeded stream of standard-normal float32 values: ChaCha12 seeded with
/// `SeedableRng::seed_from_u64(seed)` (a portable, specified stream), sampled with
/// `rand_distr::StandardNormal` (ziggurat, value-stable within rand_distr 0.5). The same seed
/// and the same sequence of draws give the same tensors on every platform; successive draws
/// continue the stream (draw video noise first, then action noise, like Motus).
#[derive(Clone, Debug)]
pub struct SeededNoise {
    rng: ChaCha12Rng,
}

impl SeededNoise {
    pub fn new(seed: u64) -> Self {
        Self { rng: ChaCha12Rng::seed_from_u64(seed) }
    }

    /// ε ~ N(0, I) of `shape` as float32 on `device`, filled in row-major order.
    /// Fresh noise at a stage is `σ_b0·ε` (`eps.affine(sigma, 0.0)`).
    pub fn standard_normal(&mut self, shape: impl Into<Shape>, device: &Device) -> Result<Tensor> {
        let shape = shape.into();
        let values: Vec<f32> = (0..shape.elem_count()).map(|_| StandardNormal.sample(&mut self.rng)).collect();
        Ok(Tensor::from_vec(values, shape, device)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn draw(seed: u64, n: usize) -> Vec<f32> {
        SeededNoise::new(seed).standard_normal(n, &Device::Cpu).unwrap().to_vec1().unwrap()
    }

    #[test]
    fn deterministic_per_seed() {
        assert_eq!(draw(7, 64), draw(7, 64));
        assert_ne!(draw(7, 64), draw(8, 64));
        // successive draws continue one stream
        let mut noise = SeededNoise::new(7);
        let a = noise.standard_normal(32, &Device::Cpu).unwrap();
        let b = noise.standard_normal(32, &Device::Cpu).unwrap();
        let joined = Tensor::cat(&[a, b], 0).unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(joined, draw(7, 64));
    }

    #[test]
    fn roughly_standard_normal() {
        let x = SeededNoise::new(1).standard_normal((4, 1000), &Device::Cpu).unwrap();
        assert_eq!(x.dims(), &[4, 1000]);
        let v = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let mean = v.iter().sum::<f32>() / v.len() as f32;
        let var = v.iter().map(|a| (a - mean) * (a - mean)).sum::<f32>() / v.len() as f32;
        assert!(mean.abs() < 0.05 && (var - 1.0).abs() < 0.05, "{mean} {var}");
    }
}
