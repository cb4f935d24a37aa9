//! Pointwise activations used by the DiTs.

use candle_core::{Module, Result, Tensor};

/// The nonlinearities of the three architectures.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activation {
    /// `0.5·x·(1 + erf(x/√2))` (Cosmos MLP).
    GeluErf,
    /// `0.5·x·(1 + tanh(√(2/π)(x + 0.044715x³)))` (Wan FFNs).
    GeluTanh,
    /// `x·σ(x)`.
    Silu,
}

impl Activation {
    /// The activation code of the fused kernels (`kernels/elementwise.cu`).
    #[cfg_attr(not(feature = "cuda"), allow(dead_code))]
    pub(crate) fn code(self) -> u32 {
        match self {
            Activation::GeluErf => 1,
            Activation::GeluTanh => 2,
            Activation::Silu => 3,
        }
    }
}

impl Module for Activation {
    /// candle's unary op on the CPU; one vectorized pass of the fused kernel on CUDA.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        #[cfg(feature = "cuda")]
        if super::fused::applies(super::fused::Kernel::BiasAct, x) && super::fused::kernel_dtype(x.dtype()) {
            if let Some(y) = super::cuda_kernels::act(x, self.code())? {
                return Ok(y);
            }
        }
        match self {
            Activation::GeluErf => x.gelu_erf(),
            Activation::GeluTanh => x.gelu(),
            Activation::Silu => x.silu(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn matches_closed_forms() {
        let x = Tensor::new(&[-1.5f64, 0.0, 0.7, 2.0], &Device::Cpu).unwrap();
        let xs = x.to_vec1::<f64>().unwrap();
        let erf = Activation::GeluErf.forward(&x).unwrap().to_vec1::<f64>().unwrap();
        let tanh = Activation::GeluTanh.forward(&x).unwrap().to_vec1::<f64>().unwrap();
        let silu = Activation::Silu.forward(&x).unwrap().to_vec1::<f64>().unwrap();
        // erf reference values: erf(-1.5/√2)=-0.866385597, erf(0.7/√2)=0.516072696, erf(2/√2)=0.954499736
        let erf_ref = [-0.866_385_597_f64, 0.0, 0.516_072_696, 0.954_499_736];
        for i in 0..4 {
            let x = xs[i];
            assert!((erf[i] - 0.5 * x * (1.0 + erf_ref[i])).abs() < 1e-8, "gelu_erf {x}");
            let t = ((2.0 / std::f64::consts::PI).sqrt() * (x + 0.044715 * x * x * x)).tanh();
            assert!((tanh[i] - 0.5 * x * (1.0 + t)).abs() < 1e-12, "gelu_tanh {x}");
            assert!((silu[i] - x / (1.0 + (-x).exp())).abs() < 1e-12, "silu {x}");
        }
    }
}
