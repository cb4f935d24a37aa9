//! What a sampler's model output predicts, and how its latent mixes the clean sample with noise
//! — the conversions that methods acting on the clean estimate need (real-time chunking's
//! guidance, a warm start re-noised to a stage):
//!
//! - [`Prediction::X0`] (RES, Cosmos's σ space): `x = x0 + σ·ε`, the model output is x̂0;
//! - [`Prediction::FlowVelocity`] (flow Euler): `x = (1 − σ)·x0 + σ·ε`, the model output is
//!   the velocity `v = ε − x0`, so `x̂0 = x − σ·v`.
//!
//! [`Prediction::clean_fraction`] is τ of the rectified-flow path `x_τ = τ·x0 + (1 − τ)·ε` the
//! latent lies on after rescaling: `1/(1 + σ)` in σ space, `1 − σ` for flow latents.

use candle_core::Tensor;

use crate::error::Result;

/// The parameterization of a sampler (module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Prediction {
    /// The model predicts x0; the latent is `x0 + σ·ε`.
    X0,
    /// The model predicts the velocity `ε − x0`; the latent is `(1 − σ)·x0 + σ·ε`.
    FlowVelocity,
}

impl Prediction {
    /// The clean estimate x̂0 of a model output `out` at the latent `x` of noise level σ.
    pub fn denoised(&self, x: &Tensor, out: &Tensor, sigma: f64) -> Result<Tensor> {
        Ok(match self {
            Prediction::X0 => out.clone(),
            Prediction::FlowVelocity => (x.to_dtype(out.dtype())? - out.affine(sigma, 0.0)?)?,
        })
    }

    /// The model output whose clean estimate at `x` (level σ > 0) is `x0`: the inverse of
    /// [`Prediction::denoised`].
    pub fn output_for(&self, x: &Tensor, x0: &Tensor, sigma: f64) -> Result<Tensor> {
        Ok(match self {
            Prediction::X0 => x0.clone(),
            Prediction::FlowVelocity => (x.to_dtype(x0.dtype())? - x0)?.affine(1.0 / sigma, 0.0)?,
        })
    }

    /// The latent at noise level σ of a clean sample `x0` and standard-normal noise `eps`.
    pub fn noised(&self, x0: &Tensor, eps: &Tensor, sigma: f64) -> Result<Tensor> {
        let eps = eps.to_dtype(x0.dtype())?;
        Ok(match self {
            Prediction::X0 => (x0 + eps.affine(sigma, 0.0)?)?,
            Prediction::FlowVelocity => (x0.affine(1.0 - sigma, 0.0)? + eps.affine(sigma, 0.0)?)?,
        })
    }

    /// τ of the rectified-flow path at noise level σ (module docs).
    pub fn clean_fraction(&self, sigma: f64) -> f64 {
        match self {
            Prediction::X0 => 1.0 / (1.0 + sigma),
            Prediction::FlowVelocity => 1.0 - sigma,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn t(v: &[f32]) -> Tensor {
        Tensor::new(v, &Device::Cpu).unwrap()
    }

    fn values(x: &Tensor) -> Vec<f32> {
        x.to_vec1::<f32>().unwrap()
    }

    #[test]
    fn denoised_and_output_for_are_inverse() {
        let (x, out) = (t(&[1.0, -2.0]), t(&[0.5, 0.25]));
        // flow: x̂0 = x − σ·v = [1 − 0.2, −2 − 0.1]
        let x0 = Prediction::FlowVelocity.denoised(&x, &out, 0.4).unwrap();
        assert_eq!(values(&x0), vec![0.8, -2.1]);
        let back = Prediction::FlowVelocity.output_for(&x, &x0, 0.4).unwrap();
        assert!(values(&back).iter().zip([0.5, 0.25]).all(|(a, b)| (a - b).abs() < 1e-6));
        assert_eq!(values(&Prediction::X0.denoised(&x, &out, 7.0).unwrap()), vec![0.5, 0.25]);
        assert_eq!(values(&Prediction::X0.output_for(&x, &out, 7.0).unwrap()), vec![0.5, 0.25]);
    }

    #[test]
    fn noised_and_clean_fraction() {
        let (x0, eps) = (t(&[1.0, 0.0]), t(&[0.0, 2.0]));
        assert_eq!(values(&Prediction::X0.noised(&x0, &eps, 3.0).unwrap()), vec![1.0, 6.0]);
        assert_eq!(values(&Prediction::FlowVelocity.noised(&x0, &eps, 0.25).unwrap()), vec![0.75, 0.5]);
        assert_eq!(Prediction::X0.clean_fraction(4.0), 0.2);
        assert_eq!(Prediction::FlowVelocity.clean_fraction(0.3), 0.7);
    }
}
