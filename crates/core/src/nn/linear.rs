//! Linear layers `y = x·Wᵀ (+ b)` with candle-nn's semantics, and the fused bias (+ activation)
//! epilogue on CUDA.

use candle_core::{Module, Result, Tensor};

use super::Activation;
use crate::profile::{self, Op};

/// `x·Wᵀ + b` over the last dim, `W` `[out, in]`: exactly [`candle_nn::Linear::forward`] on the
/// CPU; on CUDA a bias-free GEMM followed by one fused bias-add kernel (candle's broadcast add
/// runs at a tenth of the memory bandwidth).
pub fn linear(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    linear_act(x, weight, bias, None)
}

/// `act(x·Wᵀ + b)`: [`linear`] then `act` on the CPU. On CUDA in bf16 with no activation or
/// GELU-tanh, one cuBLASLt matmul with bias and activation in its epilogue
/// ([`super::fused::Kernel::LtGemm`]); otherwise a GEMM and one fused bias + activation pass.
pub fn linear_act(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>, act: Option<Activation>) -> Result<Tensor> {
    let _p = profile::scope(Op::Linear, x);
    #[cfg(feature = "cuda")]
    if let Some(b) = bias {
        use super::fused::{self, Kernel};
        let dt = x.dtype();
        // both fused paths take a weight and bias in x's dtype, the bias one per output
        let fits = weight.dtype() == dt && b.dtype() == dt && weight.dims().first().is_some_and(|&n| b.dims() == [n]);
        let epilogue = match act {
            None => Some(super::lt_gemm::Epilogue::Bias),
            Some(Activation::GeluTanh) => Some(super::lt_gemm::Epilogue::GeluBias),
            Some(_) => None,
        };
        if let Some(epilogue) = epilogue {
            if fits && dt == candle_core::DType::BF16 && weight.rank() == 2 && fused::applies(Kernel::LtGemm, x) {
                let (x, w, b) = (x.contiguous()?, weight.contiguous()?, b.contiguous()?);
                if let Some(y) = super::lt_gemm::linear(&x, &w, &b, epilogue)? {
                    return Ok(y);
                }
            }
        }
        if fits && fused::kernel_dtype(dt) && fused::applies(Kernel::BiasAct, x) {
            let y = candle_nn::Linear::new(weight.clone(), None).forward(x)?;
            let code = act.map_or(0, Activation::code);
            return super::cuda_kernels::bias_act(&y.contiguous()?, &b.contiguous()?, code);
        }
    }
    let y = candle_nn::Linear::new(weight.clone(), bias.cloned()).forward(x)?;
    match act {
        Some(a) => a.forward(&y),
        None => Ok(y),
    }
}
